"""The environment light at render time: :class:`EnvLight` (prefiltered specular chain, irradiance,
DFG table), its lookups, reading HDR/EXR files, the built-in studio light, and its on-disk and
machine-cache form. The split-sum precomputation (GGX prefiltering, irradiance, DFG) and the
lat-long convention live in :mod:`castex.render.splitsum`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..cache import cached
from ..errors import InputError, ConfigError
from ..io import save_torch_atomic, sha256_file
from .splitsum import (
    compute_irradiance,
    dfg_table,
    latlong_dirs,
    latlong_pyramid,
    mip_roughness,
    pad_latlong,
    lobe_halfwidth,
    prefilter_specular,
    prefilter_specular_exact,
    roughness_to_level,
    sample_padded,
)

FORMAT_VERSION = 3  # 3: level roughness list in meta (tail levels), exact quadrature


# --- the light -----------------------------------------------------------------------------
@dataclass
class EnvLight:
    """A prefiltered environment light (see module docstring).

    specular: levels ``[h_k, w_k, 3]`` (roughness :func:`mip_roughness`); irradiance
    ``[h, w, 3]`` (already divided by π); dfg ``[S, S, 2]``; ``scale`` multiplies all
    radiance at lookup; ``meta`` records where it came from.
    """

    specular: list[torch.Tensor]
    irradiance: torch.Tensor
    dfg: torch.Tensor
    scale: float = 1.0
    meta: dict[str, Any] = field(default_factory=dict)
    _padded: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def _pad(self, key: str, img: torch.Tensor) -> torch.Tensor:
        if key not in self._padded:
            self._padded[key] = pad_latlong(img)
        return self._padded[key]

    # --- construction ----------------------------------------------------------
    @classmethod
    def from_latlong(cls, image: torch.Tensor | np.ndarray, scale: float = 1.0, *, base_height: int = 128,
                     num_levels: int = 9, tail_levels: int = 4, samples: int | None = None,
                     device: torch.device | str = "cpu", meta: dict[str, Any] | None = None) -> "EnvLight":
        """Prefilter a linear lat-long radiance image ``[H, W, 3]`` (W = 2H).

        Levels: :func:`mip_roughness` (``num_levels``, ``tail_levels`` of them above roughness 0.5).
        Level k is ``base_height >> k`` tall, but never coarser than a quarter of its lobe's
        halfwidth per texel (up to ``base_height``): bilinear lookups of a coarser level blur the
        lobe again. Each level is the exact quadrature of the source
        (:func:`prefilter_specular_exact`) where that is possible, else filtered importance
        sampling (mirror-like levels, whose lobes are narrower than a source texel or two).
        An explicit ``samples`` uses filtered importance sampling for every level (quick tests).
        """
        img = torch.as_tensor(np.asarray(image, dtype=np.float32)).to(torch.float32)
        if img.ndim != 3 or img.shape[2] < 3 or img.shape[1] < 2:
            raise ValueError(f"lat-long image must be [H, W, 3], got {tuple(img.shape)}")
        img = img[..., :3].clamp_min(0.0)
        img = torch.nan_to_num(img, nan=0.0, posinf=0.0)
        chain = latlong_pyramid(img)
        rough = mip_roughness(num_levels, min(tail_levels, num_levels - 1))
        specular = []
        for k, r in enumerate(rough):
            need = 1 << max(0, math.ceil(math.log2(math.pi / (lobe_halfwidth(r) / 4))))
            hk = max(base_height >> k, min(need, base_height), 16)
            level = None if samples else prefilter_specular_exact(chain, r, (hk, 2 * hk))
            if level is None:
                # sharp levels are large and need few filtered samples; rough ones are small and get many
                n_samples = samples or int(min(1024, max(64, 2 ** 21 // (2 * hk * hk))))
                level = prefilter_specular(chain, r, (hk, 2 * hk), samples=n_samples)
            specular.append(level)
        irradiance = compute_irradiance(img)
        light = cls(specular, irradiance, dfg_table(), float(scale),
                    {"source_shape": list(img.shape), "spec_roughness": rough, **(meta or {})})
        return light.to(device)

    @classmethod
    def from_file(cls, path: str | Path, scale: float = 1.0, device: torch.device | str = "cpu",
                  cache: bool = True, clip_8bit: bool = False, **kwargs: Any) -> "EnvLight":
        """Read an HDR/EXR lat-long map with OpenImageIO and prefilter it.

        ``clip_8bit``: read it as the public CasTex loader does (:func:`clip_to_8bit`) before the
        prefilter and before ``scale`` (``render.envmap_clip_8bit``); part of the cache key.

        With ``cache`` the prefiltered light is kept under the cache folder
        (:func:`castex.io.cache_root`, ``$CASTEX_CACHE`` or ``~/.cache/castex``), keyed by the file's content and
        the prefilter settings, so the same map is prefiltered once per machine.
        """
        path = Path(path)
        image = read_envmap(path)  # validates the file even when cached
        if clip_8bit:
            image = clip_to_8bit(image)
        compute = lambda: cls.from_latlong(image, 1.0, meta={"source": str(path)}, **kwargs)  # noqa: E731
        if not cache:
            return compute().with_scale(scale).to(device)
        params = {"envmap_sha256": sha256_file(path), "settings": sorted((k, repr(v)) for k, v in kwargs.items())}
        if clip_8bit:  # only when on: keys of lights cached before the setting existed stay valid
            params["clip_8bit"] = True
        light = cached("lights", params, (__name__,), suffix=".pt", compute=compute, save=lambda v, p: v.save(p),
                       load=cls.load)
        return light.with_scale(scale).to(device)

    @classmethod
    def default(cls, scale: float = 1.0, device: torch.device | str = "cpu", base_height: int = 128) -> "EnvLight":
        """A built-in procedural studio light (no file needed), cached on disk; ``base_height`` as in
        :meth:`from_latlong` (the procedural image is drawn at least that tall)."""
        return _default_light(base_height).with_scale(scale).to(device)

    @classmethod
    def uniform(cls, radiance: float = 1.0, device: torch.device | str = "cpu") -> "EnvLight":
        """A constant sky of ``radiance`` (the white-furnace light)."""
        return cls.from_latlong(torch.full((16, 32, 3), float(radiance)), 1.0, base_height=16, samples=64,
                                device=device, meta={"source": f"uniform {radiance}"})

    def with_scale(self, scale: float) -> "EnvLight":
        return EnvLight(self.specular, self.irradiance, self.dfg, float(scale), dict(self.meta))

    def to(self, device: torch.device | str) -> "EnvLight":
        return EnvLight([s.to(device) for s in self.specular], self.irradiance.to(device), self.dfg.to(device),
                        self.scale, dict(self.meta))

    @property
    def device(self) -> torch.device:
        return self.irradiance.device

    # --- on-disk form ------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        return save_torch_atomic(path, {"version": FORMAT_VERSION, "specular": [s.cpu() for s in self.specular],
                                        "irradiance": self.irradiance.cpu(), "dfg": self.dfg.cpu(),
                                        "scale": self.scale, "meta": self.meta})

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str = "cpu") -> "EnvLight":
        path = Path(path)
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)
            if data.get("version") != FORMAT_VERSION:
                raise ValueError(f"format version {data.get('version')} != {FORMAT_VERSION}")
            light = cls(list(data["specular"]), data["irradiance"], data["dfg"], float(data["scale"]),
                        dict(data["meta"]))
        except Exception as exc:
            raise InputError(f"not a castex light file ({exc})", path=path,
                             hint="rerun prepare_light (delete the light/ folder of the run)") from exc
        return light.to(device)

    # --- lookups (differentiable w.r.t. directions and roughness) --------------------
    def diffuse(self, n: torch.Tensor) -> torch.Tensor:
        """Irradiance/π ``[P, 3]`` around unit normals ``[P, 3]`` (world, already rotated)."""
        return sample_padded(self._pad("irr", self.irradiance), n) * self.scale

    def specular_radiance(self, r: torch.Tensor, roughness: torch.Tensor) -> torch.Tensor:
        """Prefiltered radiance ``[P, 3]`` in reflected directions ``r [P, 3]`` at ``roughness [P]``."""
        n_levels = len(self.specular)
        level = roughness_to_level(roughness, self.meta.get("spec_roughness") or n_levels)
        l0 = torch.floor(level).detach().long().clamp(0, n_levels - 2)
        frac = (level - l0.to(level.dtype)).unsqueeze(-1)
        out = torch.zeros((r.shape[0], 3), dtype=r.dtype, device=r.device)
        for k in range(n_levels - 1):
            sel = torch.nonzero(l0 == k).squeeze(1)
            if sel.numel() == 0:
                continue
            lo = sample_padded(self._pad(f"spec{k}", self.specular[k]), r[sel])
            hi = sample_padded(self._pad(f"spec{k + 1}", self.specular[k + 1]), r[sel])
            f = frac[sel]
            out = out.index_put((sel,), (1 - f) * lo + f * hi)
        return out * self.scale

    def radiance(self, d: torch.Tensor) -> torch.Tensor:
        """The sharpest level (roughness 0.08) in directions ``d [P, 3]`` — for checks and backgrounds."""
        return sample_padded(self._pad("spec0", self.specular[0]), d) * self.scale


from ..data import BUILTIN_ENVMAPS, ENVMAP_DIR, resolve_envmap  # noqa: E402,F401  (named training lights: castex.data)
from ..images import read_image, rgb, to_unit

PAPER_ENVMAP = "kloofendal_28d_misty_puresky_2k.hdr"  # the paper's training light (CC0, Poly Haven; not shipped)


def read_envmap(path: str | Path) -> np.ndarray:
    """``[H, W, 3]`` float32 linear radiance from an HDR/EXR (any format :func:`castex.images.read_image`
    reads, with its pixel budget; integer files are scaled to [0, 1])."""
    path = Path(path)
    if not path.is_file():
        raise InputError("environment map not found", path=path, hint="pass an existing .hdr or .exr file")
    img = np.ascontiguousarray(rgb(to_unit(read_image(path))))
    h, w = img.shape[:2]
    if abs(w - 2 * h) > 1:
        raise InputError(f"environment map is {w}×{h}, not a 2:1 lat-long image", path=path,
                         hint="convert cube maps or other layouts to equirectangular (2:1) first")
    if not np.isfinite(img).all():
        img = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
    return img


def clip_to_8bit(image: np.ndarray) -> np.ndarray:
    """``[H, W, 3]`` radiance as the public CasTex code reads an HDRI: clipped to [0, 1] and quantised
    to 8 bit, ``round(255·clip(x, 0, 1)) / 255`` (its ``imageio.imread`` returns uint8 under the pinned
    environment: a 50.0 sun comes back as 1.0; issue #23). Bug-compatible by choice
    (``render.envmap_clip_8bit``): the paper's training light has no highlight above 1 before ×scale."""
    return (np.rint(np.clip(np.asarray(image, dtype=np.float32), 0.0, 1.0) * 255.0) / 255.0).astype(np.float32)


def procedural_studio(h: int = 128) -> torch.Tensor:
    """``[h, 2h, 3]`` a soft studio: warm key light upper front-right, cool fill left, sky/floor gradient."""
    d = latlong_dirs(h, 2 * h)
    y = d[..., 1]
    sky = torch.tensor([0.55, 0.6, 0.7], dtype=torch.float64)
    horizon = torch.tensor([0.8, 0.8, 0.8], dtype=torch.float64)
    ground = torch.tensor([0.25, 0.22, 0.2], dtype=torch.float64)
    t_up = y.clamp_min(0)[..., None]
    t_dn = (-y).clamp_min(0)[..., None]
    img = horizon * (1 - t_up - t_dn) + sky * t_up + ground * t_dn

    def lobe(az_deg, el_deg, width_deg, colour):
        a, e = math.radians(az_deg), math.radians(el_deg)
        c = torch.tensor([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)], dtype=torch.float64)
        cosang = (d * c).sum(-1)
        k = 1.0 / (1 - math.cos(math.radians(width_deg)))
        return torch.exp((cosang - 1) * k)[..., None] * torch.tensor(colour, dtype=torch.float64)

    img = img + lobe(40, 45, 15, [6.0, 5.6, 5.0]) + lobe(-70, 20, 25, [1.2, 1.3, 1.5]) + lobe(180, 30, 20, [2.0, 2.0, 2.0])
    return img.to(torch.float32)


@lru_cache(maxsize=2)
def _default_light(base_height: int = 128) -> EnvLight:
    params = {"builtin": "studio"} if base_height == 128 else {"builtin": "studio", "base_height": base_height}
    return cached("lights", params, (__name__,), suffix=".pt",
                  compute=lambda: EnvLight.from_latlong(procedural_studio(max(128, base_height)), 1.0,
                                                        base_height=base_height,
                                                        meta={"source": "castex built-in studio"}),
                  save=lambda v, p: v.save(p), load=EnvLight.load)
