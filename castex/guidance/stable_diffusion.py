"""Stable Diffusion latent SDS (stage I) and the SD ×4 upscaler (stage II) through diffusers.

Weights (commercially usable; see each model card's licence): stage I
``stabilityai/stable-diffusion-2-1-base`` (any SD 1.x/2.x-layout repository or
local folder works: ``unet/``, ``vae/``, ``scheduler/``, ``text_encoder/``,
``tokenizer/``), stage II ``stabilityai/stable-diffusion-x4-upscaler``
(``unet/``, ``vae/``, ``scheduler/``, ``low_res_scheduler/``). Folders are found
by :func:`castex.guidance.deepfloyd.resolve_model_dir` (local folder → tiny
built-ins → HF cache → a short download attempt; every failure a one-line
:class:`~castex.errors.ModelError`).

One step (latent SDS): render ``[B, 3, R, R]`` → [−1, 1] → VAE encoder (in the
gradient path; the posterior mean × ``scaling_factor``) → latents z
``[B, 4, R/f, R/f]`` (f = 8 for SD, 4 for the upscaler) → z_t → UNet with CFG
→ ε̂ (v-predicting models converted: ε̂ = √ᾱ·v̂ + √(1−ᾱ)·z_t) → x0-form loss in
latent space, 0.5·w·‖z − sg(ẑ0)‖²/B, with ẑ0 *not* clamped (latents have no
fixed range). Why x0 form: it is the one SDS core every castex guidance shares
(:class:`castex.guidance.sds.SDSGuidance`), and without the clamp it is the ε
form exactly: w·(z − ẑ0) = w·√(1−ᾱ)/√ᾱ·(ε̂ − ε), so castex's weighting
w = √((1−ᾱ)ᾱ) gives (1−ᾱ)·(ε̂ − ε) — threestudio's ``weighting_strategy: sds``.

Stage II (the CasTex cascade with the upscaler): the condition (renders of the
*frozen* stage-I maps, same cameras and light) is nearest-downsampled to
``condition_resolution`` and nearest-resized to the latent size (128² for a
512² render), noised to ``noise_level`` with the repository's own
``low_res_scheduler``, concatenated with z_t (4 + 3 = 7 channels), and the level
is passed as ``class_labels`` — as ``StableDiffusionUpscalePipeline`` does.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..config import GuidanceConfig
from ..device import resolve_device
from ..errors import ConfigError, ModelError
from .deepfloyd import (CFGUNetGuidance, _quiet, serialized, load_scheduler, load_unet, noise_condition,
                        resolve_dtype, resolve_model_dir, upscale_condition, weight_variant)
from .resident import RESIDENT, folder_identity

log = logging.getLogger(__name__)

SD_COMPONENTS = {1: ("unet", "vae", "scheduler"), 2: ("unet", "vae", "scheduler", "low_res_scheduler")}
DEFAULT_MODEL_IDS = {1: "stabilityai/stable-diffusion-2-1-base", 2: "stabilityai/stable-diffusion-x4-upscaler"}
DEFAULT_MAX_NOISE_LEVEL = 350  # StableDiffusionUpscalePipeline's default (x4-upscaling.yaml low_scale_config)
PREDICTION_TYPES = ("epsilon", "v_prediction")


# --------------------------------------------------------------------------- text encoder (CLIP)

def is_clip_text_encoder(folder: Path) -> bool:
    """Whether ``folder/text_encoder`` holds a CLIP text model (SD) rather than T5 (IF)."""
    try:
        config = json.loads((Path(folder) / "text_encoder" / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return config.get("model_type") == "clip_text_model" or "CLIPTextModel" in (config.get("architectures") or [])


@serialized
def load_clip_text_encoder(folder: Path, device: torch.device, dtype: torch.dtype):
    """(CLIPTokenizer, CLIPTextModel) from ``folder/tokenizer`` and ``folder/text_encoder``, frozen, on ``device``."""
    from transformers import CLIPTextModel, CLIPTokenizer

    _quiet()
    try:
        tokenizer = CLIPTokenizer.from_pretrained(folder, subfolder="tokenizer")
        encoder = CLIPTextModel.from_pretrained(folder, subfolder="text_encoder",
                                                variant=weight_variant(Path(folder) / "text_encoder"), dtype=dtype)
    except (OSError, ValueError, RuntimeError) as exc:
        raise ModelError(f"cannot load the CLIP text encoder: {exc}", path=Path(folder) / "text_encoder") from None
    return tokenizer, encoder.eval().requires_grad_(False).to(device)


@torch.no_grad()
def encode_texts_clip(tokenizer, text_encoder, texts: list[str]) -> torch.Tensor:
    """CLIP last hidden states ``[N, 77, D]`` (fp32, CPU), tokenized like ``StableDiffusionPipeline.encode_prompt``:
    padded to ``tokenizer.model_max_length``, truncated, attention mask only where the encoder asks for one.
    (SD 2's text encoder already ends at OpenCLIP's penultimate layer, so ``last_hidden_state`` is what its
    UNet was trained on.)"""
    batch = tokenizer(texts, padding="max_length", max_length=tokenizer.model_max_length, truncation=True,
                      return_tensors="pt")
    device = next(text_encoder.parameters()).device
    mask = batch.attention_mask.to(device) if getattr(text_encoder.config, "use_attention_mask", False) else None
    return text_encoder(batch.input_ids.to(device), attention_mask=mask)[0].float().cpu()


# --------------------------------------------------------------------------- models

@dataclass
class SDModel:
    """A loaded SD stage: UNet, VAE, schedulers (stage II adds the low-res image scheduler)."""

    model_id: str
    folder: Path
    stage: int
    unet: Any
    vae: Any
    scheduler: Any
    low_res_scheduler: Any | None
    max_noise_level: int
    device: torch.device
    dtype: torch.dtype

    @property
    def vae_scale_factor(self) -> int:
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    @property
    def prediction_type(self) -> str:
        return str(self.scheduler.config.get("prediction_type", "epsilon"))


@serialized
def load_vae(folder: Path, device: torch.device, dtype: torch.dtype, *, slicing: bool = False, tiling: bool = False):
    """``AutoencoderKL.from_pretrained(folder/vae)`` in ``dtype``, frozen (gradients still flow through it)."""
    from diffusers import AutoencoderKL

    _quiet()
    try:
        vae = AutoencoderKL.from_pretrained(folder, subfolder="vae", variant=weight_variant(folder / "vae"),
                                            torch_dtype=dtype)
    except (OSError, ValueError, RuntimeError) as exc:
        raise ModelError(f"cannot load the VAE: {exc}", path=folder / "vae") from None
    vae.eval().requires_grad_(False)
    if slicing:
        vae.enable_slicing()  # encode one view at a time: lower peak memory, same result
    if tiling:
        vae.enable_tiling()  # encode large renders in overlapping tiles (blended; not bit-identical)
    return vae.to(device)


def _max_noise_level(folder: Path) -> int:
    try:
        index = json.loads((folder / "model_index.json").read_text())
    except (OSError, ValueError):
        return DEFAULT_MAX_NOISE_LEVEL
    return int(index.get("max_noise_level", DEFAULT_MAX_NOISE_LEVEL))


def load_sd_model(model_id: str, model_path: str | None, stage: int, device: torch.device | str = "auto",
                  dtype: str = "auto", *, cpu_offload: bool = False, vae_slicing: bool = False,
                  vae_tiling: bool = False, vae_dtype: str = "auto") -> SDModel:
    """Resolve and load an SD stage-I (text-to-image) or ×4-upscaler (stage II) repository.

    Kept resident in this process (:mod:`castex.guidance.resident`), like IF: the
    next asset on the same worker gets the loaded model back.
    """
    if stage not in SD_COMPONENTS:
        raise ConfigError(f"guidance stage must be 1 or 2, got {stage!r}")
    device = resolve_device(device)
    setting = f"stage_{stage}.guidance.model_path"
    folder = resolve_model_dir(model_id, model_path, components=SD_COMPONENTS[stage], setting=setting)
    torch_dtype = resolve_dtype(dtype, device)
    vae_torch_dtype = torch.float32 if vae_dtype == "fp32" else torch_dtype
    key = ("stable-diffusion", stage, model_id, folder_identity(folder), str(torch_dtype), str(device), cpu_offload,
           vae_slicing, vae_tiling, str(vae_torch_dtype))
    return RESIDENT.get(key, str(device), lambda: _load_sd_model(
        model_id, folder, stage, device, torch_dtype, setting, cpu_offload=cpu_offload, vae_slicing=vae_slicing,
        vae_tiling=vae_tiling, vae_dtype=vae_torch_dtype)).model


def _load_sd_model(model_id: str, folder: Path, stage: int, device: torch.device, torch_dtype: torch.dtype,
                   setting: str, *, cpu_offload: bool, vae_slicing: bool, vae_tiling: bool,
                   vae_dtype: torch.dtype | None = None) -> SDModel:
    # the UNet needs no gradient and may be streamed from RAM; the VAE encoder is in the gradient path
    unet = load_unet(folder, device, torch_dtype, cpu_offload=cpu_offload)
    vae = load_vae(folder, device, vae_dtype or torch_dtype, slicing=vae_slicing, tiling=vae_tiling)
    latent = int(vae.config.latent_channels)
    want_in = latent if stage == 1 else latent + 3
    c = unet.config
    if c.in_channels != want_in or c.out_channels != latent:
        kind = ("a text-to-image" if c.in_channels == latent else "an upscaler" if c.in_channels == latent + 3
                else "an unknown")
        raise ModelError(f"{model_id} has {kind} UNet (in {c.in_channels}, out {c.out_channels} channels) but stage "
                         f"{stage} needs in {want_in}, out {latent}", path=folder,
                         hint=f"stage I uses an SD 1.x/2.x text-to-image repository (e.g. {DEFAULT_MODEL_IDS[1]}), "
                              f"stage II {DEFAULT_MODEL_IDS[2]} ({setting})")
    if stage == 2 and c.num_class_embeds is None and c.class_embed_type is None:
        raise ModelError(f"{model_id}: an upscaler UNet needs a class embedding for the noise level", path=folder)
    scheduler = load_scheduler(folder, "scheduler")
    prediction = scheduler.config.get("prediction_type", "epsilon")
    if prediction not in PREDICTION_TYPES:
        raise ModelError(f"{model_id}: scheduler prediction_type {prediction!r} is not supported",
                         path=folder / "scheduler", hint=f"supported: {', '.join(PREDICTION_TYPES)}")
    low_res = load_scheduler(folder, "low_res_scheduler") if stage == 2 else None
    return SDModel(model_id, folder, stage, unet, vae, scheduler, low_res, _max_noise_level(folder), device,
                   torch_dtype)


def eps_from_output(out: torch.Tensor, x_t: torch.Tensor, alpha_bar: float, prediction_type: str) -> torch.Tensor:
    """ε̂ from a UNet output: itself for ε-prediction; ε̂ = √ᾱ·v̂ + √(1−ᾱ)·x_t for v-prediction."""
    if prediction_type == "epsilon":
        return out
    if prediction_type == "v_prediction":
        return alpha_bar ** 0.5 * out + (1.0 - alpha_bar) ** 0.5 * x_t
    raise ValueError(f"unknown prediction_type {prediction_type!r}")


# --------------------------------------------------------------------------- guidance

class StableDiffusionGuidance(CFGUNetGuidance):
    """Latent SDS with an SD text-to-image UNet (stage 1, ``stable-diffusion``) or the ×4 upscaler
    (stage 2, ``sd-x4-upscaler``). ``resolution`` is the render size the VAE encodes (512 for the
    real models); the latents are ``resolution / vae_scale_factor`` square."""

    name = "stable-diffusion"
    text_hint = ("encode the prompt with the CLIP text encoder of an SD 2.x repository "
                 "(guidance.text_encoder_id, e.g. stabilityai/stable-diffusion-2-1-base)")
    clamp_x0 = False

    def __init__(self, cfg: GuidanceConfig, stage: int, device: torch.device | str = "auto", *,
                 resolution: int | None = None, condition_resolution: int | None = None, noise_level: float = 0.35,
                 condition_downsample: str = "nearest", model: SDModel | None = None, **_: Any):
        self.stage = int(stage)
        self.condition_downsample = condition_downsample
        self.model = model or load_sd_model(cfg.model_id, cfg.model_path, self.stage, device, cfg.dtype,
                                            cpu_offload=cfg.cpu_offload, vae_slicing=cfg.vae_slicing,
                                            vae_tiling=cfg.vae_tiling, vae_dtype=cfg.vae_dtype)
        self.device = self.model.device
        self.resolution = int(resolution or 512)
        f = self.model.vae_scale_factor
        if self.resolution % f:
            raise ConfigError(f"stage_{self.stage}.resolution {self.resolution} is not a multiple of the VAE's "
                              f"downsampling factor {f}", hint=f"use e.g. {f * max(self.resolution // f, 1)}")
        self.latent_size = self.resolution // f
        self.condition_resolution = int(condition_resolution or self.latent_size)
        self.alphas_cumprod = self.model.scheduler.alphas_cumprod.to(torch.float64).cpu()
        self.cfg_scale = float(cfg.cfg_scale)
        self.weighting = cfg.weighting
        self.t_max = tuple(cfg.t_max)
        self.t_min = tuple(cfg.t_min)
        self.text_dim = int(self.model.unet.config.cross_attention_dim)
        self.noise_level = 0
        if self.stage == 2:
            n = int(self.model.low_res_scheduler.config.num_train_timesteps)
            self.noise_level = int(round(float(noise_level) * n))
            if not 0 <= self.noise_level <= self.model.max_noise_level:
                raise ConfigError(f"stage_2.noise_level {noise_level} maps to {self.noise_level}, outside the "
                                  f"upscaler's range [0, {self.model.max_noise_level}]",
                                  hint=f"use at most {self.model.max_noise_level / n:g}")

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, 3, R, R]`` in [−1, 1] → latents ``[B, 4, R/f, R/f]`` (fp32), differentiably through the encoder."""
        vae = self.model.vae
        z = vae.encode(x.to(vae.dtype)).latent_dist.mean * float(vae.config.scaling_factor)
        return z.float() if z.dtype in (torch.float16, torch.bfloat16) else z  # (float64 stays, for gradcheck)

    def prepare_condition(self, condition: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """The upscaler's low-res image ``[B, 3, r, r]`` (r = latent size): ``condition_downsample`` (nearest or
        area) down to ``condition_resolution``, nearest to r, [−1, 1], noised to ``noise_level`` by ``low_res_scheduler``."""
        c = upscale_condition(condition.to(self.device), self.condition_resolution, self.latent_size,
                              self.condition_downsample)
        return noise_condition(c, self.model.low_res_scheduler, self.noise_level, generator)

    def model_eps(self, out: torch.Tensor, x_t: torch.Tensor, t: int) -> torch.Tensor:
        """ε̂ ``[2B, 4, r, r]`` from the UNet output (v-prediction converted with ᾱ_t)."""
        return eps_from_output(out.float(), x_t.float(), float(self.alphas_cumprod[int(t)]), self.model.prediction_type)


def make_stable_diffusion_guidance(cfg: GuidanceConfig, stage: int, device: torch.device | str = "auto",
                                   **kwargs: Any) -> StableDiffusionGuidance:
    """Plugin factory ``guidance.stable-diffusion`` (stage I: SD 1.x/2.x latent SDS)."""
    if int(stage) != 1:
        raise ConfigError("guidance stable-diffusion is a stage-I model",
                          hint="use stage_2.guidance.name=sd-x4-upscaler for the cascaded stage II")
    return StableDiffusionGuidance(cfg, 1, device, **kwargs)


def make_sd_x4_guidance(cfg: GuidanceConfig, stage: int, device: torch.device | str = "auto",
                        **kwargs: Any) -> StableDiffusionGuidance:
    """Plugin factory ``guidance.sd-x4-upscaler`` (stage II: conditioned on the frozen stage-I renders)."""
    if int(stage) != 2:
        raise ConfigError("guidance sd-x4-upscaler is a stage-II model (it needs the frozen stage-I renders)",
                          hint="use stage_1.guidance.name=stable-diffusion for stage I")
    return StableDiffusionGuidance(cfg, 2, device, **kwargs)
