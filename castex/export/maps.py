"""Texture maps as image files: encoding, quantization, resampling and writing.

Conventions (DESIGN §5), stated once for every file castex writes; which files a
texture set gets, how they are packed and named is the export profile's
(:mod:`castex.export.profiles`, default ``gltf``):

- base colour: sRGB-encoded (IEC 61966-2-1), 8-bit PNG always (the glTF spec and
  every engine expect 8-bit sRGB base colour), tagged sRGB;
- roughness, metallic and every packed data map (ORM, MetallicSmoothness, MaskMap):
  linear, 8- or 16-bit PNG (``export.bit_depth``), no colour chunk;
- normal: tangent-space unit vector encoded ``(n + 1) / 2``, OpenGL/glTF
  convention (+Y up in the map) unless the profile says DirectX, which flips the
  green channel (``g' = 1 - g``, i.e. ``n.y -> -n.y``); 8- or 16-bit;
- EXR (optional, half float): the same values unquantized, except base colour,
  which is *linear* there (EXR is a linear format by convention);
- maps imported from an input file and not trained (``castex refine`` from an
  asset) are written as the input file's own integers where the bit depth
  matches (:func:`castex.export.profiles.file_pixels`): bit-identical, never
  decoded and re-encoded.

Arrays are channels-last ``[H, W, C]``, row 0 = top of the image (texel row
``(1 - v) * H``), exactly as :class:`castex.textures.PBRMaps` stores them.
Image files are written with OpenImageIO (8/16-bit PNG and EXR through one API);
PNG colour chunks: sRGB for base colour, none for data maps (a gAMA 1.0 chunk would
make browsers "correct" linear data).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import torch

from ..errors import ConfigError
from ..images import read_image, write_image  # noqa: F401  (castex's one image reader/writer)
from ..textures import PBRMaps
from .profiles import channel_sources, file_pixels, gltf_profile, pack, quantize

SIZE_NAMES = {"1k": 1024, "2k": 2048, "4k": 4096}


# ----------------------------------------------------------------- encoding
def encode_maps(maps: PBRMaps, normal_convention: Literal["opengl", "directx"] = "opengl") -> dict[str, np.ndarray]:
    """The glTF profile's files as float images, each ``[H, W, C]`` float32 in [0, 1].

    albedo ``[H, W, 3]`` sRGB; roughness, metallic ``[H, W, 1]`` linear;
    normal ``[H, W, 3]`` ``(n + 1) / 2`` (G flipped for DirectX); orm ``[H, W, 3]``.
    """
    sources = channel_sources(maps, normal_convention)
    return {f.key: pack(f, sources) for f in gltf_profile().files}


def decode_normal(encoded: np.ndarray, normal_convention: Literal["opengl", "directx"] = "opengl") -> np.ndarray:
    """Inverse of the normal encoding: ``[H, W, 3]`` in [0, 1] (or uint) -> unit vectors."""
    x = encoded.astype(np.float64)
    if encoded.dtype.kind == "u":
        x = x / np.iinfo(encoded.dtype).max
    n = x * 2.0 - 1.0
    if normal_convention == "directx":
        n[..., 1] *= -1.0
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


# ----------------------------------------------------------------- resampling
def parse_size(size: int | str | None) -> int | None:
    """``1024`` / ``"2k"`` / ``"4K"`` / None -> texels per side (None keeps the maps' size)."""
    if size is None:
        return None
    if isinstance(size, str):
        key = size.strip().lower()
        if key in SIZE_NAMES:
            return SIZE_NAMES[key]
        if key.isdigit():
            return int(key)
        raise ConfigError(f"texture size {size!r} is not 1k, 2k, 4k or a number of texels")
    return int(size)


def resample_maps(maps: PBRMaps, size: int) -> PBRMaps:
    """Resize every map to ``[size, size]``: area-average when shrinking, bilinear when growing.

    Normals are renormalized afterwards (an average of unit vectors is shorter).
    kd is resampled in linear space, where averaging is physically meaningful.
    """
    h, w = maps.size
    if (h, w) == (size, size):
        return maps.clone()
    mode = "area" if size < min(h, w) else "bilinear"

    def rs(t: torch.Tensor) -> torch.Tensor:
        x = t.detach().to("cpu", torch.float32).permute(2, 0, 1)[None]
        kw = {} if mode == "area" else {"align_corners": False}
        return torch.nn.functional.interpolate(x, size=(size, size), mode=mode, **kw)[0].permute(1, 2, 0).contiguous()

    n = rs(maps.normal)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    return PBRMaps(rs(maps.kd), rs(maps.roughness), rs(maps.metallic), n)


# ----------------------------------------------------------------- files
def write_texture_set(maps: PBRMaps, profile, folder: str | Path, file_name, *,
                      bit_depth: Literal[8, 16] = 8, exr: bool = False) -> dict[str, Path]:
    """Write one texture set's files of ``profile`` (:class:`~castex.export.profiles.ExportProfile`) into ``folder``.

    ``maps`` ``[S, S, C]`` (gutter-padded); ``file_name(map_file) -> str`` gives each file's
    name without extension. Colour files are 8-bit, data files ``bit_depth``; with ``exr``
    every file also as half-float EXR (base colour linear), and data files as EXR too when
    the profile's MTL uses them (``mtl_data_exr``). Returns ``{key: path}`` (``<key>_exr``
    for the EXRs).
    """
    folder = Path(folder)
    sources = channel_sources(maps, profile.normal_convention)
    linear = None
    out: dict[str, Path] = {}
    for f in profile.files:
        name = file_name(f)
        out[f.key] = write_image(folder / f"{name}.png", file_pixels(f, sources, maps, profile.normal_convention,
                                                                     8 if f.color else bit_depth), color=f.color)
        if exr or (profile.mtl_data_exr and not f.color):
            if linear is None:
                linear = channel_sources(maps, profile.normal_convention, linear_base=True)
            out[f"{f.key}_exr"] = write_image(folder / f"{name}.exr", pack(f, linear), color=f.color)
    return out


# ----------------------------------------------------------------- exporter plugin
def write_context_maps(ctx) -> dict[str, Path]:
    """Every texture set of an :class:`~castex.export.context.ExportContext` under ``ctx.out_dir/textures``.

    Keys: the profile's file keys (``albedo``, ``orm``, ``normal``, ...), with several
    material slots ``<key>_<slot index>`` (:meth:`castex.names.AssetNames.key`).
    """
    out: dict[str, Path] = {}
    for slot, maps in enumerate(ctx.sets):
        files = write_texture_set(maps, ctx.profile, Path(ctx.out_dir) / "textures",
                                  lambda f, slot=slot: ctx.names.texture(slot, f.name),
                                  bit_depth=ctx.cfg.bit_depth, exr=ctx.cfg.exr)
        for key, path in files.items():
            base, exr = (key[:-4], "_exr") if key.endswith("_exr") else (key, "")
            out[ctx.names.key(base, slot) + exr] = path
    return out


def export_maps(ctx) -> dict[str, Path]:
    """Exporter ``maps``: the export profile's texture files under ``textures/`` (+ .exr)."""
    return ctx.map_files()
