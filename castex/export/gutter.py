"""UV gutter padding: grow every UV island outward so mipmaps do not bleed background.

An engine's mip chain averages texels across island borders; texels outside every
island hold whatever the optimizer never touched (background). Copying each
island's border outward by ``gutter`` texels (each outside texel takes the value of
the *nearest* inside texel, Euclidean distance in texel units) keeps the colour of
a seam in the first mips. Inside texels are never written, so they stay bit-identical.

The nearest-inside-texel search is scipy's exact Euclidean distance transform
(``distance_transform_edt(..., return_indices=True)``), not a hand-written loop.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage

from ..textures import PBRMaps
from ..mesh.unwrap import rasterize_uv


def default_gutter(size: int) -> int:
    """Padding in texels for a ``size``² map: 2 at ≤512, then size/256 (4 at 1K, 8 at 2K, 16 at 4K)."""
    return max(2, int(size) // 256)


def island_mask(uvs: np.ndarray, faces: np.ndarray, size: int) -> np.ndarray:
    """``[size, size]`` bool, True on texels whose centre lies inside a UV triangle.

    uvs ``[V, 2]`` (OBJ convention, v up), faces ``[F, 3]``; row 0 = top (v = 1).
    Uses :func:`castex.mesh.unwrap.rasterize_uv`, the same rasterization the UV checks use.
    """
    return np.asarray(rasterize_uv(uvs, faces, size)) >= 0


def nearest_inside(mask: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """For a ``[H, W]`` island mask: (``fill`` ``[H, W]`` bool, ``src`` ``[2, H, W]`` int).

    ``fill`` marks outside texels within ``radius`` texels of an island; ``src``
    holds, per texel, the row/column of its nearest inside texel.
    """
    if not mask.any():
        return np.zeros_like(mask, dtype=bool), np.indices(mask.shape)
    dist, src = ndimage.distance_transform_edt(~mask, return_indices=True)
    fill = (~mask) & (dist <= float(radius))
    return fill, src


def dilate(image: np.ndarray, mask: np.ndarray, radius: float) -> np.ndarray:
    """``[H, W, C]`` image with outside texels within ``radius`` set to their nearest inside texel.

    Inside texels (``mask`` True) are returned unchanged, bit for bit; texels farther
    than ``radius`` from every island are left as they were.
    """
    fill, src = nearest_inside(mask, radius)
    out = image.copy()
    out[fill] = image[src[0][fill], src[1][fill]]
    return out


def pad_maps(maps: PBRMaps, mask: np.ndarray, radius: float) -> PBRMaps:
    """Gutter-pad every map of ``maps`` (all ``[H, W, C]``) with one shared nearest-texel lookup.

    Maps carrying their source file's pixels (:attr:`PBRMaps.encoded`: imported and
    untrained) are left exactly as they are, pixels included: the source already
    has its own gutter, and bit-identity is the promise for those maps.
    """
    h, w = maps.size
    if mask.shape != (h, w):
        raise ValueError(f"island mask is {mask.shape}, maps are {(h, w)}")
    fill, src = nearest_inside(mask, radius)
    rows, cols = src[0][fill], src[1][fill]
    out = {}
    for name, t in maps.detach().to("cpu").tensors().items():
        if name in maps.encoded:
            out[name] = t.clone()
            continue
        a = t.numpy().copy()
        a[fill] = a[rows, cols]
        out[name] = torch.from_numpy(a)
    return PBRMaps(**out, encoded=dict(maps.encoded))
