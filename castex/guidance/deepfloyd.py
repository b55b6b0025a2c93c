"""DeepFloyd IF stage I / stage II guidance through diffusers.

Weights come from a Hugging Face repository (``DeepFloyd/IF-I-{M,L,XL}-v1.0``,
``DeepFloyd/IF-II-{M,L}-v1.0``; gated: accept the licence first) or from a
local folder laid out like one (``model_path``). :func:`resolve_model_dir`
finds the folder — local path, then the local HF cache, then (unless offline)
a short download attempt — and turns every hub failure into a
:class:`~castex.errors.ModelError` that says what to do. The loaders below are
the only code that builds the UNet, schedulers and T5 encoder; the tiny test
models (:mod:`castex.guidance.tiny`) go through them too.

Stage I call (DESIGN §4): x_t and CFG batch ``[2B, 3, 64, 64]`` → UNet → first 3
of its 6 output channels are ε (the other 3 are the learned variance, dropped).
Stage II: the condition (renders of the frozen stage-I maps) is
nearest-downsampled to 64², nearest-upsampled to the model resolution, noised
to level 0.5·T with the repository's ``image_noising_scheduler``, concatenated
with x_t (6 channels) and the level is passed as ``class_labels`` — as
``IFSuperResolutionPipeline`` does.
"""

from __future__ import annotations

import abc
import functools
import logging
import os
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import torch
import torch.nn.functional as F

from ..config import GuidanceConfig
from ..device import resolve_device
from ..errors import ConfigError, ModelError
from .base import FROM_PRETRAINED_LOCK, PromptEmbeddings
from .sds import SDSGuidance, cfg_combine, randn
from .tiny import TINY_MODEL_IDS, ensure_tiny_model, is_tiny_model_id
from .resident import RESIDENT, folder_identity

log = logging.getLogger(__name__)

STAGE_COMPONENTS = {1: ("unet", "scheduler"), 2: ("unet", "scheduler", "image_noising_scheduler")}
TEXT_COMPONENTS = ("text_encoder", "tokenizer")
_CONFIG_FILES = {"unet": "config.json", "text_encoder": "config.json", "scheduler": "scheduler_config.json",
                 "image_noising_scheduler": "scheduler_config.json",
                 # Stable Diffusion repositories (castex.guidance.stable_diffusion) share this resolver
                 "vae": "config.json", "low_res_scheduler": "scheduler_config.json"}
_WEIGHTED = ("unet", "text_encoder", "vae")
_WEIGHT_SUFFIXES = (".safetensors", ".bin")
HUB_TIMEOUT_S = 5.0


# --------------------------------------------------------------------------- model folders

def _hint(model_id: str, setting: str) -> str:
    if not model_id.startswith("DeepFloyd/"):
        return (f"download it (`hf download {model_id} --local-dir DIR`; read its licence at "
                f"https://huggingface.co/{model_id} first) and pass --set {setting}=DIR; for a gated repository "
                f"accept the licence while logged in, then log in here with `hf auth login` (or `huggingface-cli login`)")
    return (f"the DeepFloyd IF weights are gated: accept the licence at https://huggingface.co/{model_id} "
            f"while logged in, then log in on this machine with `hf auth login` (or `huggingface-cli login`); "
            f"or download the repository yourself and pass --set {setting}=DIR")


def missing_parts(folder: Path, components: tuple[str, ...]) -> list[str]:
    """Which of ``components`` ``folder`` lacks (config or weights), as readable strings."""
    missing = []
    for comp in components:
        sub = folder / comp
        if comp == "tokenizer":
            if not sub.is_dir() or not any(sub.iterdir()):
                missing.append("tokenizer/")
            continue
        if not (sub / _CONFIG_FILES[comp]).is_file():
            missing.append(f"{comp}/{_CONFIG_FILES[comp]}")
        if comp in _WEIGHTED and sub.is_dir() and not any(
                p.name.endswith(_WEIGHT_SUFFIXES) for p in sub.iterdir()):
            missing.append(f"{comp}/ weights (*.safetensors)")
    return missing


def _patterns(components: tuple[str, ...], fp16: bool) -> list[str]:
    pats = ["model_index.json"]
    for comp in components:
        if comp in _WEIGHTED:
            pats.append(f"{comp}/config.json")
            if fp16:
                pats.append(f"{comp}/*fp16*")
            else:
                pats += [f"{comp}/*.safetensors", f"{comp}/*.safetensors.index.json"]
        else:
            pats.append(f"{comp}/*")
    return pats


def _hub_reachable(timeout: float = HUB_TIMEOUT_S) -> str | None:
    """None if the hub endpoint accepts a TCP connection within ``timeout``, else the reason."""
    from huggingface_hub import constants

    url = urlparse(constants.ENDPOINT)
    host, port = url.hostname or "huggingface.co", url.port or (443 if url.scheme == "https" else 80)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        return f"{host}:{port} unreachable ({exc})"


def _offline() -> bool:
    from huggingface_hub import constants

    env = os.environ.get("HF_HUB_OFFLINE", "").strip().lower()
    return bool(constants.HF_HUB_OFFLINE) or env in ("1", "true", "yes", "on")


def cached_model_dir(model_id: str, components: tuple[str, ...], *, cache_dir: str | os.PathLike | None = None,
                     setting: str = "stage_1.guidance.model_path") -> Path | None:
    """The snapshot of ``model_id`` in the local Hugging Face cache holding ``components``, or None.

    Never touches the network (``local_files_only``); ``cache_dir`` None is the hub's
    default (``HF_HUB_CACHE`` / ``HF_HOME``). ``castex doctor`` asks the same question.
    """
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HFValidationError

    try:
        for fp16 in (True, False):
            try:
                folder = Path(snapshot_download(model_id, allow_patterns=_patterns(components, fp16),
                                                local_files_only=True, cache_dir=cache_dir))
            except (OSError, ValueError):
                continue
            if not missing_parts(folder, components):
                return folder
    except HFValidationError as exc:
        raise ModelError(f"{model_id!r} is not a valid model id or folder ({exc})",
                         hint=f"use a Hugging Face id such as DeepFloyd/IF-I-XL-v1.0, or --set {setting}=DIR") from None
    return None


def resolve_model_dir(model_id: str, model_path: str | os.PathLike | None = None, *,
                      components: tuple[str, ...] = STAGE_COMPONENTS[1],
                      setting: str = "stage_1.guidance.model_path") -> Path:
    """The local folder holding ``components`` of ``model_id``; never a hub stack trace.

    Order: ``model_path`` (must exist and hold the components) → the tiny
    built-in models (``castex/tiny-if-*``) → a local folder named by
    ``model_id`` → the local Hugging Face cache → unless ``HF_HUB_OFFLINE``, a
    download after a 5-second reachability probe (fp16 weights preferred).
    """
    if model_path is not None:
        folder = Path(model_path).expanduser()
        if not folder.is_dir():
            raise ModelError("model folder does not exist", path=folder,
                             hint=f"pass a folder laid out like the Hugging Face repository {model_id} "
                                  f"(unet/, scheduler/, ...) to --set {setting}=DIR")
        missing = missing_parts(folder, components)
        if missing:
            raise ModelError(f"model folder is incomplete: missing {', '.join(missing)}", path=folder,
                             hint=f"it must be laid out like the Hugging Face repository {model_id} "
                                  f"(e.g. `hf download {model_id} --local-dir DIR`)")
        return folder
    if is_tiny_model_id(model_id):
        return ensure_tiny_model(model_id)
    if Path(model_id).expanduser().is_dir():
        return resolve_model_dir(model_id, Path(model_id), components=components, setting=setting)

    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import GatedRepoError, RepositoryNotFoundError

    folder = cached_model_dir(model_id, components, setting=setting)
    if folder is not None:
        return folder

    if _offline():
        raise ModelError(f"model {model_id} is not in the local Hugging Face cache and the hub is offline (HF_HUB_OFFLINE)",
                         hint=_hint(model_id, setting) + "; or unset HF_HUB_OFFLINE to download it")
    reason = _hub_reachable()
    if reason is not None:
        raise ModelError(f"model {model_id} is not in the local Hugging Face cache and the hub cannot be reached: {reason}",
                         hint=_hint(model_id, setting))
    try:
        folder = Path(snapshot_download(model_id, allow_patterns=_patterns(components, True), etag_timeout=10))
        if missing_parts(folder, components):  # no fp16 variant in this repository
            folder = Path(snapshot_download(model_id, allow_patterns=_patterns(components, False), etag_timeout=10))
    except GatedRepoError:
        raise ModelError(f"model {model_id} is gated and this Hugging Face account has not been granted access",
                         hint=_hint(model_id, setting)) from None
    except RepositoryNotFoundError:
        raise ModelError(f"model {model_id} was not found on the Hugging Face hub (or it is gated and you are not logged in)",
                         hint=_hint(model_id, setting)) from None
    except Exception as exc:  # network errors come as several httpx / hub / OS types
        raise ModelError(f"could not download model {model_id}: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}",
                         hint=_hint(model_id, setting)) from None
    missing = missing_parts(folder, components)
    if missing:
        raise ModelError(f"model {model_id} lacks {', '.join(missing)}: is it a repository of the kind this stage needs?",
                         hint=_hint(model_id, setting))
    return folder


# --------------------------------------------------------------------------- loaders



def resolve_dtype(name: str, device: torch.device) -> torch.dtype:
    """``auto`` → fp16 on CUDA, fp32 on CPU (DESIGN §6)."""
    if name == "auto":
        return torch.float16 if device.type == "cuda" else torch.float32
    return {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}[name]


def weight_variant(folder: Path) -> str | None:
    """``"fp16"`` when the component folder holds fp16-variant weights (as the IF repositories do)."""
    names = [p.name for p in folder.iterdir()] if folder.is_dir() else []
    return "fp16" if any(".fp16." in n or ".fp16-" in n for n in names if n.endswith(_WEIGHT_SUFFIXES)) else None


def serialized(fn):
    """Run ``fn`` (a model/tokenizer/scheduler loader) under :data:`FROM_PRETRAINED_LOCK`."""
    @functools.wraps(fn)
    def locked(*args, **kwargs):
        with FROM_PRETRAINED_LOCK:
            return fn(*args, **kwargs)

    return locked


def _quiet():
    import diffusers
    import transformers

    diffusers.logging.set_verbosity_error()
    transformers.logging.set_verbosity_error()
    # their "Loading weights"/"Loading pipeline components" bars: castex's own bars say what is happening
    diffusers.logging.disable_progress_bar()
    transformers.logging.disable_progress_bar()


@serialized
def load_unet(folder: Path, device: torch.device, dtype: torch.dtype, *, cpu_offload: bool = False):
    """``UNet2DConditionModel.from_pretrained(folder/unet)`` in ``dtype``, eval, frozen, on ``device``."""
    from diffusers import UNet2DConditionModel

    _quiet()
    try:
        unet = UNet2DConditionModel.from_pretrained(folder, subfolder="unet", variant=weight_variant(folder / "unet"),
                                                    torch_dtype=dtype)
    except (OSError, ValueError, RuntimeError) as exc:
        raise ModelError(f"cannot load the UNet: {exc}", path=folder / "unet") from None
    unet.eval().requires_grad_(False)
    if device.type == "cuda":
        unet.to(memory_format=torch.channels_last)
        if cpu_offload:
            from accelerate import cpu_offload as _offload

            _offload(unet, execution_device=device)  # weights stay in RAM, streamed per layer
            return unet
    return unet.to(device)


@serialized
def load_scheduler(folder: Path, subfolder: str = "scheduler"):
    from diffusers import DDPMScheduler

    try:
        return DDPMScheduler.from_pretrained(folder, subfolder=subfolder)
    except (OSError, ValueError) as exc:
        raise ModelError(f"cannot load the {subfolder}: {exc}", path=folder / subfolder) from None


@serialized
def load_tokenizer(folder: Path):
    """``AutoTokenizer`` from ``folder/tokenizer`` (IF: SentencePiece ``spiece.model``, T5Tokenizer)."""
    from transformers import AutoTokenizer

    try:
        return AutoTokenizer.from_pretrained(folder, subfolder="tokenizer")
    except (OSError, ValueError, ImportError) as exc:
        raise ModelError(f"cannot load the tokenizer: {exc}", path=folder / "tokenizer",
                         hint="reading IF's SentencePiece tokenizer needs `pip install sentencepiece protobuf`") from None


@serialized
def load_text_encoder(folder: Path, device: torch.device, dtype: torch.dtype, *, eight_bit: bool | None = None):
    """(tokenizer, T5EncoderModel) from ``folder/tokenizer`` and ``folder/text_encoder``.

    On CUDA, T5 is loaded in 8 bit when bitsandbytes is installed (optional
    dependency; ``eight_bit=None`` means "when available"), else in ``dtype``.
    """
    import importlib.util

    from transformers import T5EncoderModel

    _quiet()
    if eight_bit is None:
        eight_bit = device.type == "cuda" and importlib.util.find_spec("bitsandbytes") is not None
    kwargs: dict[str, Any] = {"variant": weight_variant(folder / "text_encoder"), "dtype": dtype}
    if eight_bit:
        from transformers import BitsAndBytesConfig

        kwargs.update(quantization_config=BitsAndBytesConfig(load_in_8bit=True), device_map={"": device.index or 0})
    try:
        tokenizer = load_tokenizer(folder)
        encoder = T5EncoderModel.from_pretrained(folder, subfolder="text_encoder", **kwargs)
    except (OSError, ValueError, RuntimeError) as exc:
        raise ModelError(f"cannot load the T5 text encoder: {exc}", path=folder / "text_encoder") from None
    encoder.eval().requires_grad_(False)
    if not eight_bit:
        encoder.to(device)
    return tokenizer, encoder


@dataclass
class IFStage:
    """A loaded IF stage: UNet and its schedulers."""

    model_id: str
    folder: Path
    stage: int
    unet: Any
    scheduler: Any
    image_noising_scheduler: Any | None
    device: torch.device
    dtype: torch.dtype


def load_if_stage(model_id: str, model_path: str | None, stage: int, device: torch.device | str = "auto",
                  dtype: str = "auto", *, cpu_offload: bool = False) -> IFStage:
    """Resolve and load the UNet + schedulers of IF stage ``stage`` (1 or 2).

    Kept resident in this process (:mod:`castex.guidance.resident`): the next asset
    on the same worker gets the loaded model back instead of reading it again.
    """
    if stage not in STAGE_COMPONENTS:
        raise ConfigError(f"guidance stage must be 1 or 2, got {stage!r}")
    device = resolve_device(device)
    setting = f"stage_{stage}.guidance.model_path"
    folder = resolve_model_dir(model_id, model_path, components=STAGE_COMPONENTS[stage], setting=setting)
    torch_dtype = resolve_dtype(dtype, device)
    key = ("deepfloyd-if", stage, model_id, folder_identity(folder), str(torch_dtype), str(device), cpu_offload)
    return RESIDENT.get(key, str(device), lambda: _load_if_stage(model_id, folder, stage, device, torch_dtype,
                                                                  cpu_offload)).model


def _load_if_stage(model_id: str, folder: Path, stage: int, device: torch.device, torch_dtype: torch.dtype,
                   cpu_offload: bool) -> IFStage:
    setting = f"stage_{stage}.guidance.model_path"
    unet = load_unet(folder, device, torch_dtype, cpu_offload=cpu_offload)
    want_in = 3 if stage == 1 else 6
    if unet.config.in_channels != want_in or unet.config.out_channels != 6:
        kind = "a stage-I" if unet.config.in_channels == 3 else "a super-resolution" if unet.config.in_channels == 6 else "an unknown"
        raise ModelError(f"{model_id} is {kind} UNet (in {unet.config.in_channels}, out {unet.config.out_channels} "
                         f"channels) but stage {stage} needs in {want_in}, out 6",
                         path=folder, hint=f"stage I uses DeepFloyd/IF-I-*-v1.0, stage II DeepFloyd/IF-II-*-v1.0 ({setting})")
    if stage == 2 and unet.config.class_embed_type is None:
        raise ModelError(f"{model_id}: a stage-II UNet needs a class embedding for the noise level", path=folder)
    noising = load_scheduler(folder, "image_noising_scheduler") if stage == 2 else None
    return IFStage(model_id, folder, stage, unet, load_scheduler(folder, "scheduler"), noising, device, torch_dtype)


# --------------------------------------------------------------------------- stage II condition

def upscale_condition(condition: torch.Tensor, condition_resolution: int, resolution: int,
                      downsample: str = "nearest") -> torch.Tensor:
    """``[B, 3, h, w]`` in [0, 1] → ``[B, 3, R, R]`` in [−1, 1]: ``downsample`` (nearest, as the public
    code; or area: the box average, antialiased) to the condition resolution (64²: what stage I saw),
    nearest back up to the model resolution."""
    if downsample not in ("nearest", "area"):
        raise ValueError(f"unknown condition downsample {downsample!r}")
    c = F.interpolate(condition.float(), size=(condition_resolution, condition_resolution), mode=downsample)
    c = F.interpolate(c, size=(resolution, resolution), mode="nearest")
    return c * 2.0 - 1.0


def noise_condition(c: torch.Tensor, noising_scheduler: Any, level: int,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """Noise the upscaled condition to ``level`` with the model's own image-noising scheduler."""
    noise = randn(tuple(c.shape), generator, c.device)
    levels = torch.full((c.shape[0],), int(level), dtype=torch.long, device=c.device)
    return noising_scheduler.add_noise(c, noise, levels)


# --------------------------------------------------------------------------- guidance

class CFGUNetGuidance(SDSGuidance):
    """SDS with a text-conditioned diffusers UNet and classifier-free guidance (IF and Stable Diffusion).

    Subclasses set ``model`` (``.unet``, ``.dtype``, ``.model_id``), ``stage``, ``text_dim``,
    ``noise_level`` and ``text_hint``, and implement :meth:`prepare_condition` (stage II) and
    :meth:`model_eps` (the UNet output → ε̂).
    """

    name = "guidance"
    text_hint = "encode the prompt with the text encoder of the model's repository (guidance.text_encoder_id)"

    @abc.abstractmethod
    def prepare_condition(self, condition: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Stage II: the frozen-maps render → the UNet's conditioning input (noised at the noise level)."""

    @abc.abstractmethod
    def model_eps(self, out: torch.Tensor, x_t: torch.Tensor, t: int) -> torch.Tensor:
        """The UNet's raw output at ``x_t``, ``t`` → ε̂."""

    def predict_eps(self, x_t: torch.Tensor, t: int, embeddings: PromptEmbeddings | None, azimuth_deg: torch.Tensor,
                    elevation_deg: torch.Tensor, *, condition: torch.Tensor | None, views: Any,
                    generator: torch.Generator | None) -> tuple[torch.Tensor, dict[str, float]]:
        if embeddings is None:
            raise ConfigError(f"{self.name} guidance needs prompt embeddings (run encode_prompt)")
        B = x_t.shape[0]
        dtype = self.model.dtype
        cond = embeddings.select(azimuth_deg.cpu(), elevation_deg.cpu())
        if cond.shape[-1] != self.text_dim:
            raise ModelError(f"prompt embeddings have width {cond.shape[-1]} (text encoder {embeddings.model_id}) "
                             f"but {self.model.model_id} expects {self.text_dim}", hint=self.text_hint)
        uncond = embeddings.uncond.unsqueeze(0).expand(B, *embeddings.uncond.shape)
        text = torch.cat([uncond, cond]).to(self.device, dtype)
        model_in = x_t
        kwargs: dict[str, Any] = {}
        if self.stage == 2:
            if condition is None:
                raise ConfigError("stage-II guidance needs `condition` (renders of the frozen stage-I maps)")
            model_in = torch.cat([x_t, self.prepare_condition(condition, generator)], dim=1)
            kwargs["class_labels"] = torch.full((2 * B,), self.noise_level, dtype=torch.long, device=self.device)
        model_in = torch.cat([model_in, model_in]).to(dtype)
        if self.device.type == "cuda":
            model_in = model_in.contiguous(memory_format=torch.channels_last)
        timesteps = torch.full((2 * B,), int(t), dtype=torch.long, device=self.device)
        out = self.model.unet(model_in, timesteps, encoder_hidden_states=text, return_dict=False, **kwargs)[0]
        eps_uncond, eps_cond = self.model_eps(out, torch.cat([x_t, x_t]), t).chunk(2)
        eps = cfg_combine(eps_uncond, eps_cond, self.cfg_scale)
        diag = {
            "cfg_delta_rms": float((eps_cond - eps_uncond).pow(2).mean().sqrt()),
            "eps_cond_rms": float(eps_cond.pow(2).mean().sqrt()),
            "eps_uncond_rms": float(eps_uncond.pow(2).mean().sqrt()),
        }
        if self.stage == 2:
            diag["noise_level"] = float(self.noise_level)
        return eps, diag


class DeepFloydGuidance(CFGUNetGuidance):
    """SDS guidance with an IF stage-I or stage-II UNet (``guidance.deepfloyd-if``)."""

    name = "deepfloyd-if"
    text_hint = "encode the prompt with the T5 encoder of the IF repository (guidance.text_encoder_id)"

    def __init__(self, cfg: GuidanceConfig, stage: int, device: torch.device | str = "auto", *,
                 resolution: int | None = None, condition_resolution: int = 64, noise_level: float = 0.5,
                 condition_downsample: str = "nearest", model: IFStage | None = None, model_id: str | None = None,
                 **_: Any):
        self.stage = int(stage)
        self.condition_downsample = condition_downsample
        self.model = model or load_if_stage(model_id or cfg.model_id, None if model_id else cfg.model_path,
                                            self.stage, device, cfg.dtype, cpu_offload=cfg.cpu_offload)
        self.device = self.model.device
        self.resolution = int(resolution or (64 if self.stage == 1 else 256))
        self.condition_resolution = int(condition_resolution)
        self.alphas_cumprod = self.model.scheduler.alphas_cumprod.to(torch.float64).cpu()
        self.noise_level = int(round(float(noise_level) * self.num_train_timesteps))
        if self.stage == 2:
            n = int(self.model.image_noising_scheduler.config.num_train_timesteps)
            if not 0 <= self.noise_level < n:
                raise ConfigError(f"stage-II noise level {noise_level} maps to {self.noise_level}, outside [0, {n})")
        self.cfg_scale = float(cfg.cfg_scale)
        self.weighting = cfg.weighting
        self.t_max = tuple(cfg.t_max)
        self.t_min = tuple(cfg.t_min)
        cfg_dim = self.model.unet.config.encoder_hid_dim or self.model.unet.config.cross_attention_dim
        self.text_dim = int(cfg_dim)

    def prepare_condition(self, condition: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Stage-II model input for the condition: ``[B, 3, R, R]`` upscaled and noised, model space."""
        c = upscale_condition(condition.to(self.device), self.condition_resolution, self.resolution,
                              self.condition_downsample)
        return noise_condition(c, self.model.image_noising_scheduler, self.noise_level, generator)

    def model_eps(self, out: torch.Tensor, x_t: torch.Tensor, t: int) -> torch.Tensor:
        """ε̂ from the UNet output ``[2B, 6, R, R]``: channels 3:6 are the learned variance, dropped."""
        return out.float()[:, :3]


def make_deepfloyd_guidance(cfg: GuidanceConfig, stage: int, device: torch.device | str = "auto",
                            **kwargs: Any) -> DeepFloydGuidance:
    """Plugin factory ``guidance.deepfloyd-if``."""
    return DeepFloydGuidance(cfg, stage, device, **kwargs)


def tiny_model_id(stage: int) -> str:
    return "castex/tiny-if-I" if int(stage) == 1 else "castex/tiny-if-II"


def make_tiny_guidance(cfg: GuidanceConfig, stage: int, device: torch.device | str = "cpu",
                       **kwargs: Any) -> DeepFloydGuidance:
    """Plugin factory ``guidance.tiny``: the IF code path with the tiny random models (no weights)."""
    model_id = cfg.model_id if cfg.model_id in TINY_MODEL_IDS else tiny_model_id(stage)
    return DeepFloydGuidance(cfg, stage, device, model_id=model_id, **kwargs)
