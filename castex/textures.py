"""Explicit PBR texture maps: the parameters both optimization stages train.

Layout: channels-last tensors in UV space, row 0 at the *top* of the image (texel
row = (1 - v) · H, see :mod:`castex.mesh`). All values are linear in [0, 1]
except ``normal`` which is a unit tangent-space vector (glTF/OpenGL: +Y up in
the map). ``kd`` is linear albedo; files store it sRGB-encoded (export stage).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from .io import save_torch_atomic
from .images import resize, rgb

MAP_NAMES = ("kd", "roughness", "metallic", "normal")


# The sRGB transfer curves live here, below castex.render (whose package imports this module).
def linear_to_srgb(x: torch.Tensor) -> torch.Tensor:
    """sRGB transfer curve (x >= 0 expected; differentiable, gradient finite at 0)."""
    x = x.clamp_min(0.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(0.0031308) ** (1.0 / 2.4) - 0.055)


def srgb_to_linear(x: torch.Tensor) -> torch.Tensor:
    """Inverse sRGB transfer curve."""
    x = x.clamp_min(0.0)
    return torch.where(x <= 0.04045, x / 12.92, ((x.clamp_min(0.04045) + 0.055) / 1.055) ** 2.4)


@dataclass
class PBRMaps:
    """kd ``[H, W, 3]``, roughness ``[H, W, 1]``, metallic ``[H, W, 1]``, normal ``[H, W, 3]``.

    ``encoded``: for maps imported from an image file and never changed since, the
    file's own pixels in export encoding (``{name: [H, W, C]}`` uint8/uint16 tensor:
    kd sRGB, roughness/metallic linear, normal ``(n + 1) / 2`` OpenGL). The export
    writes these instead of re-encoding the float map, so an untrained map leaves
    castex bit-identical (a float decode → encode is not exact for normals, which
    are renormalized). Whoever changes a map's tensor drops its entry
    (:meth:`without_encoded`); resampling and optimization return maps without them.
    """

    kd: torch.Tensor
    roughness: torch.Tensor
    metallic: torch.Tensor
    normal: torch.Tensor
    encoded: dict[str, torch.Tensor] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        h, w = self.kd.shape[:2]
        for name, ch in (("kd", 3), ("roughness", 1), ("metallic", 1), ("normal", 3)):
            t = getattr(self, name)
            if t.ndim != 3 or t.shape[2] != ch or tuple(t.shape[:2]) != (h, w):
                raise ValueError(f"{name} must be [{h}, {w}, {ch}], got {tuple(t.shape)}")
        for name, px in self.encoded.items():
            ref = getattr(self, name, None) if name in MAP_NAMES else None
            if ref is None or tuple(px.shape) != tuple(ref.shape) or px.dtype not in (torch.uint8, torch.uint16):
                raise ValueError(f"encoded {name!r} must be uint8/uint16 shaped like the map, got "
                                 f"{tuple(px.shape)} {px.dtype}")

    @property
    def size(self) -> tuple[int, int]:
        return int(self.kd.shape[0]), int(self.kd.shape[1])

    @classmethod
    def constant(
        cls,
        size: int | tuple[int, int],
        kd: float = 0.5,
        roughness: float = 0.5,
        metallic: float = 0.5,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> "PBRMaps":
        """DESIGN §4 init: kd 0.5 gray, normal (0, 0, 1), metallic 0.5, roughness 0.5."""
        h, w = (size, size) if isinstance(size, int) else size
        full = lambda c, v: torch.full((h, w, c), float(v), device=device, dtype=dtype)  # noqa: E731
        normal = torch.zeros((h, w, 3), device=device, dtype=dtype)
        normal[..., 2] = 1.0
        return cls(full(3, kd), full(1, roughness), full(1, metallic), normal)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {n: getattr(self, n) for n in MAP_NAMES}

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "PBRMaps":
        # a dtype change alters the values: the file pixels no longer describe them
        keep = self.encoded if dtype in (None, torch.float32) and all(t.dtype == torch.float32 for t in self.tensors().values()) else {}
        return PBRMaps(**{n: t.to(device=device, dtype=dtype) for n, t in self.tensors().items()}, encoded=dict(keep))

    def detach(self) -> "PBRMaps":
        return PBRMaps(**{n: t.detach() for n, t in self.tensors().items()}, encoded=dict(self.encoded))

    def clone(self) -> "PBRMaps":
        return PBRMaps(**{n: t.detach().clone() for n, t in self.tensors().items()}, encoded=dict(self.encoded))

    def without_encoded(self, names: tuple[str, ...] | list[str] | None = None) -> "PBRMaps":
        """The same tensors with the ``encoded`` entries of ``names`` (all when None) dropped."""
        drop = set(MAP_NAMES if names is None else names)
        return PBRMaps(**self.tensors(), encoded={n: p for n, p in self.encoded.items() if n not in drop})

    @torch.no_grad()
    def project_(self, names: tuple[str, ...] | list[str] | None = None,
                 normal_order: str = "clamp-normalize") -> "PBRMaps":
        """In-place constraint step after each optimizer step (DESIGN §4), on ``names`` (all when None).

        Normals (``normal_order``, OptimConfig.normal_projection): ``clamp-normalize`` clamps n.xy
        to ±0.5 and n.z to [0.5, 1], then renormalizes (so the stored vector is unit and tilted at
        most ~45°); ``normalize-clamp`` (the public code) normalizes, then clamps (not unit: the
        renderer normalizes when shading). The rest to [0, 1]. Only the trained maps are projected:
        a frozen map imported from an asset stays exactly as imported (its normals may tilt more than 45°).
        """
        if normal_order not in ("clamp-normalize", "normalize-clamp"):
            raise ValueError(f"unknown normal_order {normal_order!r}")
        names = MAP_NAMES if names is None else tuple(names)
        for n in ("kd", "roughness", "metallic"):
            if n in names:
                getattr(self, n).clamp_(0.0, 1.0)
        if "normal" in names:
            def unit() -> None:  # in row blocks: a whole-map norm is 2 × 64 MiB of temporaries at 4096² (issue #23)
                n = self.normal
                rows = max(1, (1 << 20) // max(1, n.shape[1]))
                for r0 in range(0, n.shape[0], rows):
                    blk = n[r0:r0 + rows]
                    blk.div_(blk.norm(dim=-1, keepdim=True).clamp_min_(1e-8))
            if normal_order == "normalize-clamp":
                unit()
            self.normal[..., :2].clamp_(-0.5, 0.5)
            self.normal[..., 2:].clamp_(0.5, 1.0)
            if normal_order == "clamp-normalize":
                unit()
        return self

    # --- on-disk form (float32, exact; file pixels as ``encoded.<name>``) ---
    def save(self, path: str | Path) -> Path:
        data = {n: t.detach().cpu().contiguous().clone() for n, t in self.tensors().items()}
        data.update({f"encoded.{n}": p.detach().cpu().contiguous().clone() for n, p in self.encoded.items()})
        return save_torch_atomic(path, data)

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str = "cpu") -> "PBRMaps":
        data = torch.load(Path(path), map_location=device, weights_only=True)
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict[str, torch.Tensor]) -> "PBRMaps":
        """From the tensors of :meth:`save` (``kd`` ... ``normal``, optional ``encoded.<name>``)."""
        encoded = {k[len("encoded."):]: v for k, v in data.items() if k.startswith("encoded.")}
        return cls(**{n: data[n] for n in MAP_NAMES}, encoded=encoded)


def _pixels(image):
    """``[H, W, C]`` numpy pixels from an array or a PIL image (callers outside castex still pass PIL)."""
    import numpy as np

    if hasattr(image, "convert") and not isinstance(image, np.ndarray):
        image = np.asarray(image.convert("RGBA" if "A" in image.getbands() else "RGB"))
    image = np.asarray(image)
    return image[..., None] if image.ndim == 2 else image


def kd_from_srgb(image, size: int | tuple[int, int] | None = None, *, linear: bool = False) -> torch.Tensor:
    """Linear albedo ``[H, W, 3]`` from image pixels ``[H, W, C]`` (uint8 / uint16 / float, or a PIL image).

    The one image → albedo conversion (import_diffuse, refine from a textured
    asset, reference targets). Integer pixels are sRGB-encoded (IEC 61966-2-1)
    and decoded with float64 math, so 16-bit files keep their precision; float
    pixels (EXR, float TIFF) are *linear* when ``linear`` (EXR's convention) and
    sRGB-encoded values otherwise. Grey is repeated to RGB, alpha dropped. When
    ``size`` (an int is square) differs from the image's, the linear albedo is
    resized with OpenImageIO in float (:func:`castex.images.resize`).
    """
    import numpy as np

    px = rgb(_pixels(image))
    unit = _unit(px)
    if linear and px.dtype.kind == "f":
        lin = np.clip(unit, 0.0, None)
    else:
        lin = srgb_to_linear(torch.from_numpy(unit)).numpy()
    if size is not None:
        hw = (size, size) if isinstance(size, int) else tuple(size)
        if lin.shape[:2] != hw:
            lin = np.clip(resize(lin.astype(np.float32), hw), 0.0, None)
    return torch.from_numpy(np.ascontiguousarray(lin, dtype=np.float32))


def _unit(px):
    """Integer pixels → float64 in [0, 1]; float pixels as they are."""
    import numpy as np

    return px.astype(np.float64) / np.iinfo(px.dtype).max if px.dtype.kind == "u" else px.astype(np.float64)


def maps_from_images(
    base_color=None, metallic_roughness=None, normal=None, *, kd: float = 0.5, roughness: float = 0.5,
    metallic: float = 0.5, size: int | tuple[int, int] | None = None, roughness_image=None, metallic_image=None,
) -> tuple["PBRMaps", list[str]]:
    """PBRMaps from a material's images (``[H, W, C]`` pixels as :func:`castex.images.read_image` returns them).

    ``base_color``: sRGB (float: linear); ``metallic_roughness``: glTF packing, G
    roughness, B metallic (``roughness_image`` / ``metallic_image``: single maps,
    channel 0, instead); ``normal``: tangent space, OpenGL (+Y up), ``(n + 1) / 2``.
    Missing maps take the constants ``kd`` / ``roughness`` / ``metallic`` / flat
    normal (DESIGN §4 when the caller passes ``cfg.texture.init_*``).

    Size: ``size`` if given, else the base colour's (else the largest image's). A
    map taken at its own size from an 8/16-bit file keeps that file's pixels in
    :attr:`PBRMaps.encoded` (so the export can write them back bit-identical); a
    resized or float map does not. Returns the maps and the names of the missing ones.
    """
    import numpy as np

    channels: dict[str, np.ndarray | None] = {"roughness": None, "metallic": None}
    if metallic_roughness is not None:
        mr = rgb(_pixels(metallic_roughness))
        channels = {"roughness": mr[..., 1:2], "metallic": mr[..., 2:3]}
    for name, single in (("roughness", roughness_image), ("metallic", metallic_image)):
        if single is not None:
            channels[name] = _pixels(single)[..., :1]
    arrays = {"kd": None if base_color is None else _pixels(base_color),
              "normal": None if normal is None else _pixels(normal), **channels}
    present = {n: a for n, a in arrays.items() if a is not None}
    if size is not None:
        hw = (size, size) if isinstance(size, int) else tuple(size)
    elif arrays["kd"] is not None:
        hw = tuple(arrays["kd"].shape[:2])
    elif present:
        hw = max((tuple(a.shape[:2]) for a in present.values()), key=lambda s: s[0] * s[1])
    else:
        raise ValueError("no images to build maps from")
    maps = PBRMaps.constant(hw, kd=kd, roughness=roughness, metallic=metallic)
    encoded: dict[str, torch.Tensor] = {}

    def keep(name: str, px: np.ndarray) -> None:  # the file's pixels, when the map is exactly their decode
        if px.dtype in (np.uint8, np.uint16) and tuple(px.shape[:2]) == hw:
            encoded[name] = torch.from_numpy(np.ascontiguousarray(px))

    if arrays["kd"] is not None:
        maps.kd.copy_(kd_from_srgb(arrays["kd"], hw, linear=True))
        keep("kd", rgb(arrays["kd"]))
    for name in ("roughness", "metallic"):
        px = arrays[name]
        if px is not None:
            value = _unit(px).astype(np.float32)
            if value.shape[:2] != hw:
                value = np.clip(resize(value, hw), 0.0, 1.0)
            getattr(maps, name).copy_(torch.from_numpy(np.ascontiguousarray(value)))
            keep(name, px)
    if arrays["normal"] is not None:
        px = rgb(arrays["normal"])
        n = _unit(px).astype(np.float32) * 2.0 - 1.0  # OpenGL tangent space, (n + 1) / 2 in the file
        if n.shape[:2] != hw:
            n = resize(n, hw)
        t = torch.from_numpy(np.ascontiguousarray(n))
        # unit for the renderer; the file's pixels (kept below) are what the export writes back
        maps.normal.copy_(t / t.norm(dim=-1, keepdim=True).clamp_min(1e-8))
        keep("normal", px)
    maps.encoded = encoded
    PBRMaps.__post_init__(maps)
    missing = [n for n in MAP_NAMES if arrays[n] is None]
    return maps, missing
