"""Reference-free quality metrics of a textured asset (issue #22): pure functions, numpy/torch in, numbers out.

Conventions: maps are channels-last ``[H, W, C]`` with row 0 at the top; UVs follow
OBJ (origin bottom-left, v up), so UV ``(u, v)`` lands on texel ``x = u·W − 0.5``,
``y = (1 − v)·H − 0.5`` (:mod:`castex.render.texture_sampling`). Albedo arguments
named ``*_srgb`` are sRGB-encoded in [0, 1]; ``*_linear`` linear. The mesh is in the
normalized frame the pipeline trains in (largest extent ``mesh.target_extent``).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..camera import Cameras
from ..mesh import MeshData
from ..mesh.unwrap import _uv_coverage_pairs
from ..render.texture_sampling import make_taps
from ..mesh.process import weld_by_position
from ..render.backend_embree import EmbreeRasterizer
from ..render.shading import rotate_y

# sRGB luminance weights (Rec. 709 primaries, applied to linear values)
LUMA = np.array([0.2126, 0.7152, 0.0722])


def srgb_encode(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def uv_texel_faces(uvs: np.ndarray, faces: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Texels whose centre lies in a UV triangle: (flat texel index ``[N]``, face id ``[N]``), one face per texel.

    Uses the unwrap stage's UV rasterizer (:func:`castex.mesh.unwrap._uv_coverage_pairs`, a square grid), at
    the larger side for a non-square map and then mapped to the map's own rows/columns.
    """
    h, w = hw
    size = max(h, w)
    best = np.full(size * size, -1, dtype=np.int64)
    for flat, fid in _uv_coverage_pairs(uvs, faces, size):
        np.maximum.at(best, flat, fid)
    flat = np.nonzero(best >= 0)[0]
    fid = best[flat]
    if (h, w) != (size, size):
        r, c = flat // size, flat % size
        flat = (r * h // size) * w + c * w // size
        flat, keep = np.unique(flat, return_index=True)
        fid = fid[keep]
    return flat, fid


def barycentric_2d(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentrics ``[..., 3]`` of points ``p [..., 2]`` in triangles ``tri [..., 3, 2]`` (outside: weights
    outside [0, 1])."""
    v0, v1, v2 = tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :], p - tri[..., 0, :]
    d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
    d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) < 1e-30, 1e-30, den)
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1 - b1 - b2, b1, b2], -1)


def texel_barycentrics(uvs: np.ndarray, faces: np.ndarray, flat: np.ndarray, fid: np.ndarray,
                       hw: tuple[int, int]) -> np.ndarray:
    """Barycentrics ``[N, 3]`` of texel centres ``flat`` in the UV triangles ``fid``."""
    h, w = hw
    r, c = flat // w, flat % w
    return barycentric_2d(np.stack([(c + 0.5) / w, 1.0 - (r + 0.5) / h], -1), uvs[faces[fid]])


# --- unseen texels ---------------------------------------------------------------------------------
@torch.no_grad()
def sampling_weight(renderer, cameras: Cameras, resolution: int, face_materials: np.ndarray | None,
                    sizes: list[tuple[int, int]], batch: int = 8) -> list[np.ndarray]:
    """Per material, ``[H, W]`` float: the total weight with which the views' pixels sample each texel.

    Uses the renderer's own rasterization and its mipmapped trilinear taps
    (:func:`castex.render.texture_sampling.make_taps`), so "sampled" means what
    training samples: a tap of weight ``w`` at mip level ``l`` spreads ``w / 4^l`` over
    each of the ``2^l × 2^l`` level-0 texels it averages (the share of the gradient each gets).
    """
    fm = None if face_materials is None else torch.as_tensor(face_materials, dtype=torch.long)
    grids: list[dict[int, np.ndarray]] = [dict() for _ in sizes]  # per material: level -> summed weights
    for start in range(0, len(cameras), batch):
        cam = cameras[start:start + batch]
        gb = renderer.rasterize(cam, resolution, 1)
        g = renderer._geometry(gb, cam)
        tri = gb.tri_id.reshape(-1)[g["idx"]].cpu()
        for m, hw in enumerate(sizes):
            sel = torch.arange(len(tri)) if fm is None else torch.nonzero(fm[tri] == m).squeeze(1)
            if sel.numel() == 0:
                continue
            sub = {"uv_dx": g["uv_dx"][sel], "uv_dy": g["uv_dy"][sel]}
            taps = make_taps(g["uv"][sel], renderer.mip_levels(sub, hw), hw)
            for level, _rows, index, weight in taps.levels:
                hl, wl = hw
                for _ in range(level):
                    hl, wl = max(1, (hl + 1) // 2), max(1, (wl + 1) // 2)
                acc = np.bincount(index.reshape(-1).cpu().numpy(), weights=weight.reshape(-1).double().cpu().numpy(),
                                  minlength=hl * wl)
                grids[m][level] = grids[m].get(level, 0) + acc
    out = []
    for m, (h, w) in enumerate(sizes):
        total = np.zeros((h, w))
        rows, cols = np.arange(h), np.arange(w)
        for level, acc in grids[m].items():
            hl, wl = h, w
            for _ in range(level):
                hl, wl = max(1, (hl + 1) // 2), max(1, (wl + 1) // 2)
            grid = acc.reshape(hl, wl) / 4.0 ** level
            total += grid[np.minimum(rows >> level, hl - 1)[:, None], np.minimum(cols >> level, wl - 1)[None, :]]
        out.append(total)
    return out


def seen_from_weight(weight: np.ndarray, covered: np.ndarray, relative: float) -> np.ndarray:
    """``[H, W]`` bool: texels whose sampling weight is at least ``relative`` × the median weight of the
    covered texels that are sampled at all. Strictly non-zero would count every texel: the top of the
    mip chain (1 texel) averages all of them, so one grazing pixel reaches the whole map."""
    sampled = weight[covered & (weight > 0)]
    if not len(sampled):
        return np.zeros_like(covered)
    return weight >= relative * float(np.median(sampled))


# --- seams ------------------------------------------------------------------------------------------
def uv_cut_edges(mesh: MeshData, tol: float = 1e-6) -> np.ndarray:
    """UV-cut edges: ``[E, 2, 2]`` (side, endpoint) original vertex ids + ``[E, 2]`` face ids, as one
    ``[E, 6]`` int array ``(a0, b0, a1, b1, f0, f1)``: an edge of the welded mesh shared by two faces of
    the same material whose endpoints carry different UVs in the two faces (a0/a1 are the same corner)."""
    _, welded = weld_by_position(mesh.positions, mesh.faces)
    f = mesh.faces
    corners = [(0, 1), (1, 2), (2, 0)]
    wa = np.concatenate([welded[:, i] for i, _ in corners])
    wb = np.concatenate([welded[:, j] for _, j in corners])
    oa = np.concatenate([f[:, i] for i, _ in corners])
    ob = np.concatenate([f[:, j] for _, j in corners])
    face = np.tile(np.arange(len(f)), 3)
    swap = wa > wb
    lo, hi = np.where(swap, wb, wa), np.where(swap, wa, wb)
    oa, ob = np.where(swap, ob, oa), np.where(swap, oa, ob)  # oa is now the corner at `lo`
    order = np.lexsort((hi, lo))
    lo, hi, oa, ob, face = lo[order], hi[order], oa[order], ob[order], face[order]
    same_next = (lo[:-1] == lo[1:]) & (hi[:-1] == hi[1:])
    first = np.nonzero(same_next)[0]
    # only manifold pairs: the edge must not also match the one before or after the pair
    ok = np.ones(len(first), dtype=bool)
    ok &= ~np.isin(first - 1, first)
    ok &= ~np.isin(first + 1, first)
    first = first[ok]
    a0, b0, a1, b1 = oa[first], ob[first], oa[first + 1], ob[first + 1]
    f0, f1 = face[first], face[first + 1]
    uv = mesh.uvs
    cut = (np.abs(uv[a0] - uv[a1]).max(-1) > tol) | (np.abs(uv[b0] - uv[b1]).max(-1) > tol)
    if mesh.face_materials is not None:
        cut &= mesh.face_materials[f0] == mesh.face_materials[f1]
    return np.stack([a0, b0, a1, b1, f0, f1], -1)[cut]


def bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``img [H, W, C]`` at ``uv [N, 2]`` (clamp to edge) → ``[N, C]``."""
    h, w = img.shape[:2]
    x = np.clip(uv[:, 0] * w - 0.5, 0, w - 1)
    y = np.clip((1.0 - uv[:, 1]) * h - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((img[y0, x0] * (1 - fx) + img[y0, x1] * fx) * (1 - fy) + (img[y1, x0] * (1 - fx) + img[y1, x1] * fx) * fy)


def seam_samples(mesh: MeshData, edges: np.ndarray, hw: tuple[int, int], points: int = 8,
                 inset_texels: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matched UV points on both sides of each cut edge: ``uv [E, K, 2, 2]`` (edge, point, side, uv),
    the barycentric weights ``[E, K, 2, 3]`` of each side's face, moved ``inset_texels`` into the face
    (so a lookup reads the island, not the gutter), and ``t [K]`` along the edge."""
    h, w = hw
    t = (np.arange(points) + 0.5) / points
    uv = mesh.uvs
    out_uv = np.zeros((len(edges), points, 2, 2))
    out_b = np.zeros((len(edges), points, 2, 3))
    texel = np.array([1.0 / w, 1.0 / h])
    for side in range(2):
        a, b, face = edges[:, 2 * side], edges[:, 2 * side + 1], edges[:, 4 + side]
        p = uv[a][:, None] + t[None, :, None] * (uv[b] - uv[a])[:, None]  # [E, K, 2]
        tri = mesh.faces[face]
        centroid = uv[tri].mean(1)  # [E, 2]
        d = (centroid[:, None] - p) / texel
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        p = p + d / np.maximum(n, 1e-12) * np.minimum(n, inset_texels) * texel
        out_uv[:, :, side] = p
        out_b[:, :, side] = barycentric_2d(p, np.broadcast_to(uv[tri][:, None], (*p.shape[:2], 3, 2)))
    return out_uv, out_b, t


def ciede2000(srgb_a: np.ndarray, srgb_b: np.ndarray) -> np.ndarray:
    """CIEDE2000 ΔE between sRGB colours ``[..., 3]`` in [0, 1] (scikit-image, D65)."""
    from skimage.color import deltaE_ciede2000, rgb2lab

    return deltaE_ciede2000(rgb2lab(np.clip(srgb_a, 0, 1)), rgb2lab(np.clip(srgb_b, 0, 1)))


# --- baked lighting ---------------------------------------------------------------------------------
def ambient_occlusion(positions: np.ndarray, faces: np.ndarray, points: np.ndarray, normals: np.ndarray,
                      rays: int = 16, seed: int = 0, offset: float = 1e-3) -> np.ndarray:
    """``[N]`` unoccluded fraction of ``rays`` cosine-weighted hemisphere rays (Embree via embreex)."""
    scene = EmbreeRasterizer(positions, faces).scene
    rng = np.random.default_rng(seed)
    n = normals / np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    t2 = np.cross(n, t1)
    free = np.zeros(len(points))
    extent = float(np.ptp(positions, axis=0).max()) or 1.0
    origin = (points + n * offset * extent).astype(np.float32)
    for _ in range(rays):
        u1, u2 = rng.random(len(points)), rng.random(len(points))
        r, phi = np.sqrt(u1), 2 * math.pi * u2
        d = t1 * (r * np.cos(phi))[:, None] + t2 * (r * np.sin(phi))[:, None] + n * np.sqrt(1 - u1)[:, None]
        res = scene.run(np.ascontiguousarray(origin), np.ascontiguousarray(d.astype(np.float32)), output=1)
        free += res["primID"] < 0
    return free / rays


def irradiance(light, normals: np.ndarray, rotations: int = 1) -> np.ndarray:
    """``[N]`` luminance of the prefiltered diffuse irradiance/π at unit ``normals [N, 3]``
    (:meth:`castex.render.light.EnvLight.diffuse`), averaged over ``rotations`` turns of the
    light about +Y (training with ``render.rotate_light`` turns it uniformly)."""
    n = torch.as_tensor(normals, dtype=torch.float32)
    total = torch.zeros(len(n))
    for k in range(rotations):
        ang = torch.tensor(2 * math.pi * k / rotations)
        d = rotate_y(n, torch.cos(ang), torch.sin(ang)) if rotations > 1 else n
        total += light.diffuse(d).cpu() @ torch.as_tensor(LUMA, dtype=torch.float32)
    return (total / rotations).numpy().astype(np.float64)


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation; 0 when either side is constant (nothing to correlate)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    sa, sb = a.std(), b.std()
    if len(a) < 3 or sa < 1e-9 or sb < 1e-9:
        return 0.0
    return float(((a - a.mean()) * (b - b.mean())).mean() / (sa * sb))


# --- effective resolution -----------------------------------------------------------------------------
def detail_residual(img: np.ndarray) -> float:
    """Share of ``img [H, W]``'s variance above half-Nyquist: ``‖x − up(down₂(x))‖² / ‖x − x̄‖²``
    (2×2 box down, bilinear up); 0 for a constant map."""
    import torch.nn.functional as F

    x = torch.as_tensor(img, dtype=torch.float64)[None, None]
    var = float(((x - x.mean()) ** 2).mean())
    if var < 1e-12:
        return 0.0
    down = F.avg_pool2d(x, 2, ceil_mode=True)
    up = F.interpolate(down, size=x.shape[-2:], mode="bilinear", align_corners=False)
    return float(((x - up) ** 2).mean()) / var


def effective_resolution(img: np.ndarray, threshold: float, floor: int = 8) -> tuple[int, list[dict]]:
    """The size at which ``img [H, W]``'s detail saturates: halve while less than ``threshold`` of the
    variance lies above half-Nyquist; → (size, [{size, residual}] per octave tried)."""
    import torch.nn.functional as F

    x = np.asarray(img, dtype=np.float64)
    trail = []
    while True:
        size = int(min(x.shape))
        r = detail_residual(x)
        trail.append({"size": size, "residual": round(r, 6)})
        if r >= threshold or size // 2 < floor:
            return size, trail
        t = torch.as_tensor(x)[None, None]
        x = F.avg_pool2d(t, 2, ceil_mode=True)[0, 0].numpy()
