"""Export profiles: which texture files an engine wants, packed how, named how.

A profile (plugin kind ``export_profile``; ``export.profile`` / ``--export-profile``)
lists the map files of one texture set: for each file its output key, its name
part (``T_<id>_<name>.png``), where each channel comes from, and whether it is
colour (sRGB-encoded, PNG tagged sRGB) or data (linear, no colour chunk). It also
fixes the normal-map convention of the files. The GLB always follows glTF
(metallicRoughness, OpenGL normals), whatever the profile: profiles shape the map
files and the OBJ/MTL that refers to them. docs/export.md has the table of the
built-in profiles with the engine documentation each follows.

Channel sources (all ``[H, W]`` float in [0, 1], :func:`channel_sources`):

- ``base.r``, ``base.g``, ``base.b``: base colour, sRGB-encoded (linear in EXR files);
- ``roughness``, ``metallic``: linear; ``smoothness`` = 1 − roughness (Unity);
- ``occlusion``: 1.0 (castex computes no ambient occlusion: 1 = unoccluded);
- ``detail_mask``: 1.0 (HDRP: a detail map added later applies everywhere);
- ``normal.x``, ``normal.y``, ``normal.z``: ``(n + 1) / 2`` in the profile's convention
  (DirectX = green flipped, ``n.y → −n.y``);
- ``zero``: 0.0 (an unused channel).

A studio adds its own profile by registering an :class:`ExportProfile` (or a
function returning one) as ``export_profile.<name>`` (docs/plugins.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from ..errors import ConfigError
from ..textures import PBRMaps, linear_to_srgb
from .. import plugins

SOURCES = ("base.r", "base.g", "base.b", "roughness", "metallic", "smoothness", "occlusion", "detail_mask",
           "normal.x", "normal.y", "normal.z", "zero")
BASE = ("base.r", "base.g", "base.b")
NORMAL = ("normal.x", "normal.y", "normal.z")


@dataclass(frozen=True)
class MapFile:
    """One texture file of a set: ``key`` (export output key), ``name`` (``{map}`` in the texture template),
    ``channels`` (a source per channel, 1, 3 or 4 of them) and ``color`` (sRGB colour vs linear data)."""

    key: str
    name: str
    channels: tuple[str, ...]
    color: bool = False

    def __post_init__(self) -> None:
        bad = [c for c in self.channels if c not in SOURCES]
        if bad or len(self.channels) not in (1, 2, 3, 4):
            raise ValueError(f"map file {self.key}: channels {self.channels} (sources: {', '.join(SOURCES)})")
        if self.color and any(c not in BASE for c in self.channels[:3]):
            raise ValueError(f"map file {self.key}: only base colour channels may be tagged colour (sRGB)")


@dataclass(frozen=True)
class ExportProfile:
    """What one engine expects.

    ``mtl``: MTL key → file key for the OBJ's material (keys absent are not written; default base colour
    and normal, the two files every profile has).
    ``mtl_data_exr``: the MTL points at half-float EXR copies of the data maps (written
    whatever ``export.exr`` says): MTL has no colour-space key, and Blender's OBJ importer
    reads every PNG as sRGB but an EXR as Non-Color (checked with bpy, Blender 5.0).
    """

    name: str
    files: tuple[MapFile, ...]
    normal_convention: Literal["opengl", "directx"]
    description: str
    mtl: tuple[tuple[str, str], ...] = (("map_Kd", "albedo"), ("norm", "normal"))
    mtl_data_exr: bool = False

    def __post_init__(self) -> None:
        if self.normal_convention not in ("opengl", "directx"):
            raise ValueError(f"profile {self.name}: normal_convention must be opengl or directx")
        keys = [f.key for f in self.files]
        if len(set(keys)) != len(keys) or len({f.name for f in self.files}) != len(keys):
            raise ValueError(f"profile {self.name}: file keys and names must be unique")
        if not {"albedo", "normal"} <= set(keys):
            raise ValueError(f"profile {self.name}: needs an 'albedo' and a 'normal' file (the OBJ and report use them)")
        missing = [k for _, k in self.mtl if k not in keys]
        if missing:
            raise ValueError(f"profile {self.name}: mtl refers to unknown files {missing}")

    def file(self, key: str) -> MapFile | None:
        return next((f for f in self.files if f.key == key), None)


def channel_sources(maps: PBRMaps, normal_convention: str, *, linear_base: bool = False) -> dict[str, np.ndarray]:
    """Every channel source of :data:`SOURCES` for ``maps`` (``[H, W, C]``): ``{source: [H, W] float32}``.

    ``linear_base``: base colour linear (EXR files) instead of sRGB-encoded.
    """
    if normal_convention not in ("opengl", "directx"):
        raise ConfigError(f"unknown normal convention {normal_convention!r}", hint="use 'opengl' (glTF) or 'directx'")
    m = maps.detach().to("cpu", torch.float32)
    kd = m.kd.clamp(0.0, 1.0)
    base = kd if linear_base else linear_to_srgb(kd)
    rough = m.roughness.clamp(0.0, 1.0)[..., 0]
    n = m.normal / m.normal.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    if normal_convention == "directx":
        n = n * torch.tensor([1.0, -1.0, 1.0])
    enc = ((n + 1.0) * 0.5).clamp(0.0, 1.0)
    one = torch.ones_like(rough)
    out = {"base.r": base[..., 0], "base.g": base[..., 1], "base.b": base[..., 2], "roughness": rough,
           "metallic": m.metallic.clamp(0.0, 1.0)[..., 0], "smoothness": 1.0 - rough, "occlusion": one,
           "detail_mask": one, "normal.x": enc[..., 0], "normal.y": enc[..., 1], "normal.z": enc[..., 2],
           "zero": torch.zeros_like(rough)}
    return {k: v.numpy() for k, v in out.items()}


def pack(file: MapFile, sources: dict[str, np.ndarray]) -> np.ndarray:
    """``[H, W, C]`` float32 image of ``file`` from :func:`channel_sources`."""
    return np.stack([sources[c] for c in file.channels], axis=-1).astype(np.float32)


def exact_channels(maps: PBRMaps, normal_convention: str, bits: int) -> dict[str, np.ndarray]:
    """Channel sources held exactly as integers at ``bits``: the input file's own pixels of maps imported
    and never changed (:attr:`PBRMaps.encoded`), ``{source: [H, W] uint}``.

    Derived channels stay exact in integers: smoothness = max − roughness, a DirectX
    normal's green = max − green (each equals quantizing the float form of the same).
    """
    dtype = np.uint8 if bits == 8 else np.uint16
    top = np.iinfo(dtype).max
    out: dict[str, np.ndarray] = {}
    enc = {n: (p.cpu().numpy() if isinstance(p, torch.Tensor) else np.asarray(p)) for n, p in maps.encoded.items()}
    enc = {n: p for n, p in enc.items() if p.dtype == dtype}
    if "kd" in enc:
        out.update({"base.r": enc["kd"][..., 0], "base.g": enc["kd"][..., 1], "base.b": enc["kd"][..., 2]})
    if "roughness" in enc:
        out["roughness"] = enc["roughness"][..., 0]
        out["smoothness"] = (top - enc["roughness"][..., 0]).astype(dtype)
    if "metallic" in enc:
        out["metallic"] = enc["metallic"][..., 0]
    if "normal" in enc:
        n = enc["normal"]
        green = n[..., 1] if normal_convention == "opengl" else (top - n[..., 1]).astype(dtype)
        out.update({"normal.x": n[..., 0], "normal.y": green, "normal.z": n[..., 2]})
    return out


def quantize(image: np.ndarray, bits: Literal[8, 16]) -> np.ndarray:
    """``[H, W, C]`` float in [0, 1] -> uint8 / uint16 by rounding to the nearest level."""
    if bits not in (8, 16):
        raise ConfigError(f"bit depth must be 8 or 16, got {bits}")
    top = (1 << bits) - 1
    q = np.rint(np.clip(image, 0.0, 1.0) * top)
    return q.astype(np.uint8 if bits == 8 else np.uint16)


def file_pixels(file: MapFile, sources: dict[str, np.ndarray], maps: PBRMaps, normal_convention: str,
                bits: int) -> np.ndarray:
    """``[H, W, C]`` uint8/uint16 pixels of ``file``: :func:`pack` quantized, with every channel that
    :func:`exact_channels` holds taken from the input file's pixels instead (bit-identical)."""
    q = quantize(pack(file, sources), bits)
    exact = exact_channels(maps, normal_convention, bits)
    for i, c in enumerate(file.channels):
        if c in exact:
            q[..., i] = exact[c]
    return q


# ----------------------------------------------------------------- built-ins
_OBJ_PBR = (("map_Kd", "albedo"), ("map_Pr", "roughness"), ("map_Pm", "metallic"), ("norm", "normal"))
_BASE_COLOR = MapFile("albedo", "BaseColor", BASE, color=True)
_ROUGHNESS = MapFile("roughness", "Roughness", ("roughness",))
_METALLIC = MapFile("metallic", "Metallic", ("metallic",))
_ORM = MapFile("orm", "ORM", ("occlusion", "roughness", "metallic"))
_NORMAL = MapFile("normal", "Normal", NORMAL)


def gltf_profile() -> ExportProfile:
    """glTF 2.0 metallic-roughness: BaseColor (sRGB), ORM (R occlusion 1, G roughness, B metallic), OpenGL Normal."""
    return ExportProfile("gltf", (_BASE_COLOR, _ORM, _NORMAL, _ROUGHNESS, _METALLIC), "opengl",
                         gltf_profile.__doc__, _OBJ_PBR)


def unreal_profile() -> ExportProfile:
    """Unreal Engine: BaseColor (sRGB), ORM packed (sRGB off on import), DirectX Normal (green flipped)."""
    return ExportProfile("unreal", (_BASE_COLOR, _ORM, _NORMAL), "directx", unreal_profile.__doc__)


def unity_urp_profile() -> ExportProfile:
    """Unity URP Lit: BaseMap (sRGB), MetallicSmoothness (R metallic, G occlusion 1, A smoothness), OpenGL Normal."""
    ms = MapFile("metallic_smoothness", "MetallicSmoothness", ("metallic", "occlusion", "zero", "smoothness"))
    return ExportProfile("unity-urp", (MapFile("albedo", "BaseMap", BASE, color=True), ms, _NORMAL), "opengl",
                         unity_urp_profile.__doc__)


def unity_hdrp_profile() -> ExportProfile:
    """Unity HDRP Lit: BaseMap (sRGB), MaskMap (R metallic, G AO 1, B detail mask 1, A smoothness), OpenGL Normal."""
    mask = MapFile("mask", "MaskMap", ("metallic", "occlusion", "detail_mask", "smoothness"))
    return ExportProfile("unity-hdrp", (MapFile("albedo", "BaseMap", BASE, color=True), mask, _NORMAL), "opengl",
                         unity_hdrp_profile.__doc__)


def blender_profile() -> ExportProfile:
    """Blender: separate BaseColor (sRGB), Roughness, Metallic, Normal (OpenGL); the MTL uses EXR data maps (Non-Color)."""
    return ExportProfile("blender", (_BASE_COLOR, _ROUGHNESS, _METALLIC, _NORMAL), "opengl",
                         blender_profile.__doc__, _OBJ_PBR, mtl_data_exr=True)


def get_profile(name: str) -> ExportProfile:
    """The :class:`ExportProfile` registered as ``name`` (an instance, or a function returning one)."""
    obj = plugins.get("export_profile", name)
    profile = obj if isinstance(obj, ExportProfile) else obj()
    if not isinstance(profile, ExportProfile):
        raise ConfigError(f"export profile plugin {name!r} gave {type(profile).__name__}, not an ExportProfile",
                          hint="a profile plugin is an ExportProfile or a function returning one (castex.export.profiles)")
    return profile


__all__ = ["ExportProfile", "MapFile", "SOURCES", "channel_sources", "pack", "get_profile"]
