"""The guidance interface: what a guidance plugin takes and returns.

A guidance plugin turns a batch of rendered views into a scalar SDS loss whose
gradient with respect to the renders is ``w(t)·(x − x̂0)/B`` in the model's
[−1, 1] space (DESIGN §4). Images arrive sRGB-encoded in [0, 1]
(``castex.render.encoding.to_guidance``); mapping to [−1, 1] and resizing to
the model's resolution happen inside guidance (:func:`to_model_space`).

Plugins are registered under kind ``guidance`` and built by a factory::

    plugins.get("guidance", cfg.name)(cfg: GuidanceConfig, stage: int, device, **kwargs) -> Guidance
"""

from __future__ import annotations

import io
import os
import shutil
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch
import torch.nn.functional as F

from ..cache import tree_intact, write_tree_manifest
from ..errors import InputError
from ..io import write_bytes_atomic
from ..io import cache_root  # noqa: F401  (re-exported)
from .prompts import view_variant_names

EMBEDDINGS_FORMAT = 1


def to_model_space(images: torch.Tensor, resolution: int) -> torch.Tensor:
    """``[B, 3, H, W]`` in [0, 1] → ``[B, 3, R, R]`` in [−1, 1], differentiably.

    Downsizing uses antialiased bilinear filtering so a supersampled render is
    box-like filtered rather than aliased; same-size input is passed through.
    """
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"guidance expects images [B, 3, H, W], got {tuple(images.shape)}")
    x = images.float()
    if x.shape[-2:] != (resolution, resolution):
        x = F.interpolate(x, size=(resolution, resolution), mode="bilinear", antialias=True, align_corners=False)
    return x * 2.0 - 1.0


@dataclass
class PromptEmbeddings:
    """T5 embeddings of a prompt's view variants and of the negative prompt.

    ``cond`` maps a view variant (``front``, ``side``, ``back``, ``top``,
    ``bottom``; or ``""`` when view prompts are off) to ``[L, D]``; ``uncond`` is
    the negative prompt's ``[L, D]``. ``front_deg``/``overhead_deg`` are the
    thresholds :meth:`select` uses (see :func:`castex.guidance.prompts.view_variant_names`).
    """

    prompt: str
    model_id: str
    cond: dict[str, torch.Tensor]
    uncond: torch.Tensor
    texts: dict[str, str] = field(default_factory=dict)  # variant -> the exact text encoded
    negative_prompt: str = ""
    front_deg: float = 45.0
    overhead_deg: float = 45.0

    def select(self, azimuth_deg: torch.Tensor, elevation_deg: torch.Tensor) -> torch.Tensor:
        """Per-view conditional embeddings ``[B, L, D]`` for azimuths/elevations ``[B]``."""
        if set(self.cond) == {""}:
            names = [""] * int(torch.as_tensor(azimuth_deg).numel())
        else:
            names = view_variant_names(azimuth_deg, elevation_deg, self.front_deg, self.overhead_deg)
        return torch.stack([self.cond[n] for n in names])

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "PromptEmbeddings":
        conv = lambda t: t.to(device=device, dtype=dtype)  # noqa: E731
        return PromptEmbeddings(self.prompt, self.model_id, {k: conv(v) for k, v in self.cond.items()},
                                conv(self.uncond), dict(self.texts), self.negative_prompt,
                                self.front_deg, self.overhead_deg)

    def save(self, path: str | Path) -> Path:
        """Write atomically as a ``torch.save`` dict of plain types and CPU tensors.

        Serialised through a buffer: ``torch.save(path)`` names the archive after the
        (random) temporary file, which would make identical embeddings hash differently.
        """
        payload = {
            "format": EMBEDDINGS_FORMAT,
            "prompt": self.prompt,
            "model_id": self.model_id,
            "cond": {k: v.detach().cpu().clone() for k, v in self.cond.items()},  # clone: own storage
            "uncond": self.uncond.detach().cpu().clone(),
            "texts": dict(self.texts),
            "negative_prompt": self.negative_prompt,
            "front_deg": float(self.front_deg),
            "overhead_deg": float(self.overhead_deg),
        }
        buf = io.BytesIO()
        torch.save(payload, buf)
        return write_bytes_atomic(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str | None = "cpu") -> "PromptEmbeddings":
        path = Path(path)
        if not path.is_file():
            raise InputError("prompt embeddings file not found", path=path,
                             hint="run the encode_prompt stage first (it writes prompt/embeddings.pt)")
        try:
            d = torch.load(path, map_location=device, weights_only=True)
        except Exception as exc:  # corrupt/truncated file
            raise InputError(f"not a readable embeddings file ({type(exc).__name__}: {exc})", path=path,
                             hint="delete it and rerun encode_prompt") from exc
        if not isinstance(d, dict) or d.get("format") != EMBEDDINGS_FORMAT:
            raise InputError("not a castex prompt-embeddings file (unknown format)", path=path,
                             hint="delete it and rerun encode_prompt")
        return cls(d["prompt"], d["model_id"], dict(d["cond"]), d["uncond"], dict(d.get("texts", {})),
                   d.get("negative_prompt", ""), float(d.get("front_deg", 45.0)), float(d.get("overhead_deg", 45.0)))


@dataclass
class GuidanceOutput:
    """What one guidance call returns.

    ``loss``: scalar; its gradient w.r.t. the model-space images is ``w(t)(x − x̂0)/B``.
    ``diagnostics``: floats for logging (t, alpha_bar, w, CFG norms, ...).
    ``x0``: the detached denoised estimate ``[B, 3, R, R]`` in [−1, 1] (for previews and tests);
    for latent models the estimate of the latents ``[B, 4, r, r]`` (not clamped).
    """

    loss: torch.Tensor
    diagnostics: dict[str, float]
    x0: torch.Tensor | None = None


@runtime_checkable
class Guidance(Protocol):
    resolution: int  # the square size images are resized to (64 stage I, 256 stage II)

    def __call__(
        self,
        images: torch.Tensor,
        embeddings: PromptEmbeddings,
        azimuth_deg: torch.Tensor,
        elevation_deg: torch.Tensor,
        progress: float,
        *,
        condition: torch.Tensor | None = None,
        views: Any = None,
        generator: torch.Generator | None = None,
    ) -> GuidanceOutput: ...


# --------------------------------------------------------------------------- shared by the loaders and the tiny models
# Loading is not thread-safe: transformers and diffusers build a model under a process-wide
# "empty weights on the meta device" patch (accelerate's init_empty_weights), and their lazy
# modules can be seen half-imported by a second thread. Both were seen here in a 2-thread library
# run ("Unsupported device type 'meta'", "cannot import name 'T5EncoderModel'"). Every loader is
# therefore @serialized: imports and from_pretrained under one process-wide lock (loads are rare:
# models stay resident, castex.guidance.resident).
FROM_PRETRAINED_LOCK = threading.RLock()
SEED = 1234  # the tiny models' weights


# A small built-in corpus for the tokenizer: prompt-like words and the view suffixes.
_CORPUS = """
a cow a horse a dog a cat a rubber duck a teapot a wooden chair a leather armchair a stone statue a bronze bust
a ceramic vase painted blue a red sports car a vintage motorcycle a treasure chest a medieval helmet a robot
a fox a rabbit a turtle an owl a dragon a knight a castle a lamp a shoe a sneaker a backpack a guitar a drum
made of wood metal gold silver rust moss marble brick fabric plastic glass leather fur scales feathers
old new shiny matte dirty clean weathered painted carved polished cracked striped spotted checkered
red orange yellow green blue purple pink brown black white gray grey beige cyan magenta
front view side view back view overhead view bottom view, a photo of, highly detailed, realistic, 3d render
spot blub bob the with and of in on at from by for to
"""


def tiny_corpus() -> list[str]:
    lines = [ln.strip() for ln in _CORPUS.strip().splitlines() if ln.strip()]
    words = " ".join(lines).split()
    # Repeat with a few shifted phrasings so Unigram sees frequent sub-words.
    return lines * 4 + [" ".join(words[i:i + 6]) for i in range(0, len(words), 3)]


def _round_to_fp16(model: torch.nn.Module) -> torch.nn.Module:
    """Make every weight exactly representable in fp16 (so the fp16 files reload exactly)."""
    with torch.no_grad():
        for t in list(model.parameters()) + list(model.buffers()):
            if t.is_floating_point():
                t.copy_(t.half().float())
    return model


def build_once(target: Path, build: Any) -> Path:
    """Run ``build(tmp_folder)`` once and rename the folder to ``target`` (which gets ``model_index.json``).

    Built into a temporary sibling and renamed into place, under a file lock, so
    concurrent first uses and crashes never leave a half-written folder.
    """
    from filelock import FileLock

    if tree_intact(target):  # every file as written: a planted or edited file means a rebuild
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    from diffusers.utils import logging as dlog

    dlog.set_verbosity_error()  # "modules to keep in float32" chatter while casting for the fp16 files
    # threads of this process: the model lock (building models is not thread-safe); other processes: the file lock
    with FROM_PRETRAINED_LOCK, FileLock(str(target) + ".lock"):
        if tree_intact(target):
            return target
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
        try:
            build(tmp)
            write_tree_manifest(tmp)
            if target.exists():  # a stale, incomplete folder
                shutil.rmtree(target)
            os.replace(tmp, target)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return target
