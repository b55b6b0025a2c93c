"""Split-sum precomputation for image-based lighting (the math; :mod:`castex.render.light` holds the light).

- **Lat-long convention** (same as Mitsuba 3's ``envmap``, pinned by a test against
  it): a world direction ``d`` (+Y up) maps to ``u = atan2(d.x, −d.z) / 2π`` (wrapped
  to [0, 1)) and ``v = acos(d.y) / π``; image row 0 (v = 0) is straight up, the
  image centre (u = 0.5) looks toward +Z.
- **Specular**: a GGX-prefiltered mip chain (Karis' split sum, N = V = R), roughness
  0.08 … 0.5 spread linearly over all levels but the last and 1.0 at the last
  (the mapping nvdiffrec and CasTex use); built by filtered importance sampling
  (Křivánek & Colbert, GPU Gems 3 ch. 20) over a box-filtered pyramid of the source.
- **Diffuse**: the cosine-weighted irradiance divided by π, so a Lambert surface of
  albedo ``kd`` reflects ``kd · irradiance(n)``; by dense quadrature.
- **DFG**: the split-sum table ``(A, B)`` with ``∫ f cos = F0·A + B`` for GGX,
  separable Smith (exact GGX Λ) and Schlick's Fresnel, by numerical integration
  (Hammersley-stratified GGX importance sampling) written here; kept in the machine cache.

The public implementations of this prefiltering are CUDA kernels; this is our
own vectorized torch version so the CPU path is complete.
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from ..cache import cached
from ..io import save_torch_atomic

MIN_ROUGHNESS = 0.08
MAX_ROUGHNESS = 0.5
DFG_SIZE = 128
DFG_SAMPLES = 1024
PREFILTER_WEIGHT = "n_dot_l"  # or "smith_g1": see lobe_weight


# --- directions <-> lat-long ------------------------------------------------------------
def dir_to_uv(d: torch.Tensor) -> torch.Tensor:
    """Unit directions ``[..., 3]`` → lat-long ``uv [..., 2]`` (u wraps, v = 0 up)."""
    x, y, z = d.unbind(-1)
    # nudge away from the pole so atan2's gradient stays finite
    x = torch.where((x.abs() + z.abs()) < 1e-9, x + 1e-9, x)
    u = torch.atan2(x, -z) * (0.5 / math.pi)
    u = torch.remainder(u, 1.0)
    v = torch.acos(y.clamp(-1 + 1e-7, 1 - 1e-7)) / math.pi
    return torch.stack([u, v], -1)


def uv_to_dir(uv: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`dir_to_uv`: ``[..., 2]`` → unit ``[..., 3]``."""
    phi = uv[..., 0] * 2 * math.pi
    theta = uv[..., 1] * math.pi
    s = torch.sin(theta)
    return torch.stack([s * torch.sin(phi), torch.cos(theta), -s * torch.cos(phi)], -1)


def latlong_dirs(h: int, w: int, dtype=torch.float64, device="cpu") -> torch.Tensor:
    """``[h, w, 3]`` directions of texel centres of an ``h × w`` lat-long image."""
    v = (torch.arange(h, dtype=dtype, device=device) + 0.5) / h
    u = (torch.arange(w, dtype=dtype, device=device) + 0.5) / w
    uv = torch.stack(torch.meshgrid(u, v, indexing="xy"), -1)  # [h, w, 2]
    return uv_to_dir(uv)


def latlong_solid_angles(h: int, w: int, dtype=torch.float64, device="cpu") -> torch.Tensor:
    """``[h, 1]`` exact solid angle of each texel row (they sum to 4π over the image)."""
    edges = torch.arange(h + 1, dtype=dtype, device=device) * (math.pi / h)
    return ((torch.cos(edges[:-1]) - torch.cos(edges[1:])) * (2 * math.pi / w))[:, None]


def pad_latlong(img: torch.Tensor) -> torch.Tensor:
    """``[h, w, C]`` → ``[1, C, h, w + 2]``: one column of circular padding each side, for lookups."""
    padded = torch.cat([img[:, -1:], img, img[:, :1]], dim=1)
    return padded.permute(2, 0, 1).unsqueeze(0).contiguous()


def sample_padded(padded: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup in a :func:`pad_latlong` image at directions ``d [P, 3]`` → ``[P, C]``."""
    w = padded.shape[-1] - 2
    uv = dir_to_uv(d)
    gx = ((uv[:, 0] * w + 1.0) / (w + 2)) * 2 - 1  # texel coord u·w − 0.5, +1 for the pad, +0.5 centre
    gy = uv[:, 1] * 2 - 1
    grid = torch.stack([gx, gy], -1).view(1, 1, -1, 2)
    out = F.grid_sample(padded.to(d.dtype), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, 0].transpose(0, 1)


def sample_latlong(img: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of a lat-long image ``[h, w, C]`` in directions ``d [P, 3]`` → ``[P, C]``.

    Wraps in longitude, clamps at the poles; differentiable w.r.t. ``d`` (and ``img``).
    """
    return sample_padded(pad_latlong(img), d)


# --- GGX / Smith / Schlick --------------------------------------------------------------
def ggx_d(n_dot_h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """GGX (Trowbridge-Reitz) normal distribution, α = roughness²."""
    a2 = alpha * alpha
    denom = n_dot_h * n_dot_h * (a2 - 1) + 1
    return a2 / (math.pi * denom * denom)


def smith_g1(n_dot_x: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Exact Smith masking for GGX: 2 / (1 + sqrt(1 + α² tan²θ))."""
    c2 = (n_dot_x * n_dot_x).clamp_min(1e-12)
    tan2 = (1 - c2) / c2
    return 2.0 / (1.0 + torch.sqrt(1.0 + alpha * alpha * tan2))


def hammersley(n: int, dtype=torch.float64) -> torch.Tensor:
    """``[n, 2]`` Hammersley points (i/n, radical inverse base 2 of i)."""
    i = np.arange(n, dtype=np.uint64)
    bits = i.copy()
    bits = ((bits << np.uint64(16)) | (bits >> np.uint64(16))) & np.uint64(0xFFFFFFFF)
    bits = ((bits & np.uint64(0x55555555)) << np.uint64(1)) | ((bits & np.uint64(0xAAAAAAAA)) >> np.uint64(1))
    bits = ((bits & np.uint64(0x33333333)) << np.uint64(2)) | ((bits & np.uint64(0xCCCCCCCC)) >> np.uint64(2))
    bits = ((bits & np.uint64(0x0F0F0F0F)) << np.uint64(4)) | ((bits & np.uint64(0xF0F0F0F0)) >> np.uint64(4))
    bits = ((bits & np.uint64(0x00FF00FF)) << np.uint64(8)) | ((bits & np.uint64(0xFF00FF00)) >> np.uint64(8))
    radical = bits.astype(np.float64) / 4294967296.0
    return torch.tensor(np.stack([(i.astype(np.float64) + 0.5) / n, radical], -1), dtype=dtype)


def ggx_sample_h(xi: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Half vectors ``[..., 3]`` (local frame, z = normal) with pdf D(h)·cosθh."""
    a2 = alpha * alpha
    cos2 = (1 - xi[..., 0]) / (1 + (a2 - 1) * xi[..., 0])
    cos_t = torch.sqrt(cos2.clamp(0, 1))
    sin_t = torch.sqrt((1 - cos2).clamp(0, 1))
    phi = 2 * math.pi * xi[..., 1]
    return torch.stack([sin_t * torch.cos(phi), sin_t * torch.sin(phi), cos_t], -1)


def compute_dfg_table(size: int = DFG_SIZE, samples: int = DFG_SAMPLES) -> torch.Tensor:
    """``[size, size, 2]`` (A, B) over (row: roughness, column: n·v) on the grid i/(size − 1).

    Grid points include the ends (roughness 1 and n·v 1 are common), so lookups use
    ``align_corners=True``; n·v = 0 is evaluated at 1e-3 (the estimator divides by it).

    Estimator per entry (GGX importance sampling of h, l = reflect(−v, h)):
    f·cos/pdf = G(v, l)·(v·h) / ((n·h)(n·v)); A weights it by 1 − Fc, B by Fc,
    Fc = (1 − v·h)^5.
    """
    t = torch.linspace(0.0, 1.0, size, dtype=torch.float64)
    rough, nv = torch.meshgrid(t, t.clamp_min(1e-3), indexing="ij")  # [S, S]
    alpha = (rough * rough).clamp_min(1e-4)[..., None]
    xi = hammersley(samples)  # [N, 2]
    out = torch.zeros((size, size, 2), dtype=torch.float64)
    for r in range(size):  # one roughness row at a time keeps memory at [S, N]
        a = alpha[r]  # [S, 1]
        cv = nv[r][:, None]  # [S, 1]
        v = torch.stack([torch.sqrt(1 - cv * cv), torch.zeros_like(cv), cv], -1)  # [S, 1, 3]
        h = ggx_sample_h(xi[None], a)  # [S, N, 3]
        vh = (v * h).sum(-1)
        l_z = 2 * vh * h[..., 2] - cv
        valid = (l_z > 0) & (vh > 0)
        g = smith_g1(cv, a) * smith_g1(l_z.clamp_min(1e-9), a)
        w = torch.where(valid, g * vh / (h[..., 2].clamp_min(1e-9) * cv), torch.zeros_like(vh))
        fc = (1 - vh.clamp(0, 1)) ** 5
        out[r, :, 0] = ((1 - fc) * w).mean(-1)
        out[r, :, 1] = (fc * w).mean(-1)
    return out.to(torch.float32)


def _load_dfg(size: int) -> Callable[[Path], torch.Tensor]:
    def load(path: Path) -> torch.Tensor:
        table = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(table, torch.Tensor) or tuple(table.shape) != (size, size, 2):
            raise ValueError(f"not a {size}x{size}x2 DFG table")
        return table

    return load


@lru_cache(maxsize=4)
def dfg_table(size: int = DFG_SIZE, samples: int = DFG_SAMPLES) -> torch.Tensor:
    """The DFG table (see :func:`compute_dfg_table`), cached in memory and in the machine cache
    (:mod:`castex.cache`: keyed by size, samples and this module's code version)."""
    return cached("dfg", {"size": size, "samples": samples}, (__name__,), suffix=".pt",
                  compute=lambda: compute_dfg_table(size, samples),
                  save=lambda t, p: save_torch_atomic(p, t), load=_load_dfg(size))


def lookup_dfg(table: torch.Tensor, n_dot_v: torch.Tensor, roughness: torch.Tensor) -> torch.Tensor:
    """Bilinear DFG lookup: ``[P]``, ``[P]`` → ``[P, 2]`` (A, B); differentiable in both arguments."""
    nchw = table.permute(2, 0, 1).unsqueeze(0).to(n_dot_v.dtype)
    grid = torch.stack([n_dot_v * 2 - 1, roughness * 2 - 1], -1).view(1, 1, -1, 2)
    out = F.grid_sample(nchw, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out[0, :, 0].transpose(0, 1)


# --- prefiltering --------------------------------------------------------------------------
def _frame(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Orthonormal tangents ``[P, 3]`` ×2 around unit normals ``[P, 3]`` (Frisvad / Duff et al.)."""
    sign = torch.where(n[:, 2] >= 0, 1.0, -1.0).to(n.dtype)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = torch.stack([1 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], -1)
    bt = torch.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], -1)
    return t, bt


def latlong_pyramid(img: torch.Tensor) -> list[torch.Tensor]:
    """Box-filtered pyramid of a lat-long image ``[h, w, C]`` down to 2 × 4."""
    chain = [img]
    while chain[-1].shape[0] > 2:
        cur = chain[-1].permute(2, 0, 1).unsqueeze(0)
        chain.append(F.avg_pool2d(cur, 2, ceil_mode=True)[0].permute(1, 2, 0))
    return chain


def prefilter_specular(src_chain: list[torch.Tensor], roughness: float, out_hw: tuple[int, int],
                       samples: int = 256, max_elems: int = 1 << 20) -> torch.Tensor:
    """GGX-prefiltered lat-long ``[h, w, 3]`` at ``roughness`` (N = V = R, weights n·l).

    Filtered importance sampling: each GGX sample fetches the source pyramid at the
    level whose texel solid angle matches the sample's (1 / (N·pdf)). The same
    sample pattern serves every output texel, so a sample's level depends on the
    sample only: samples are batched by level, directions by chunk.
    """
    h, w = out_hw
    dirs = latlong_dirs(h, w).reshape(-1, 3).to(torch.float32)  # fp32: 2x faster, error << 1e-4
    alpha = torch.tensor(max(roughness, 1e-3) ** 2, dtype=torch.float64)
    hl = ggx_sample_h(hammersley(samples), alpha)  # [S, 3] local, z = normal
    n_dot_h = hl[:, 2]
    n_dot_l = 2 * n_dot_h ** 2 - 1  # l = 2(n·h)h − n, so n·l = 2(n·h)² − 1
    pdf_l = ggx_d(n_dot_h, alpha) / 4.0  # since v = n: pdf_l = D·(n·h) / (4 v·h) = D / 4
    h0, w0 = src_chain[0].shape[:2]
    texel_sa = 4 * math.pi / (h0 * w0)
    lods = (0.5 * torch.log2((1.0 / (samples * pdf_l)) / texel_sa) + 1.0).clamp(0.0, len(src_chain) - 1.0)
    keep = n_dot_l > 0
    hl, n_dot_l, lods = hl[keep].to(torch.float32), n_dot_l[keep].to(torch.float32), lods[keep]
    padded = [pad_latlong(c.to(torch.float32)) for c in src_chain]
    l0 = torch.floor(lods).long().clamp_max(len(src_chain) - 1)
    frac = (lods - l0).to(torch.float32)
    out = torch.zeros((dirs.shape[0], 3), dtype=torch.float32)
    for level in torch.unique(l0).tolist():
        sel = torch.nonzero(l0 == level).squeeze(1)
        hs, wl, fr = hl[sel], n_dot_l[sel], frac[sel]
        chunk = max(1, max_elems // len(sel))
        for start in range(0, dirs.shape[0], chunk):
            n = dirs[start:start + chunk]
            t, b = _frame(n)
            hv = hs[None, :, 0:1] * t[:, None] + hs[None, :, 1:2] * b[:, None] + hs[None, :, 2:3] * n[:, None]
            l_dir = (2 * hs[None, :, 2:3] * hv - n[:, None]).reshape(-1, 3)  # [n·s, 3]
            val = sample_padded(padded[level], l_dir).view(n.shape[0], len(sel), 3)
            if level + 1 < len(padded):
                val_hi = sample_padded(padded[level + 1], l_dir).view(n.shape[0], len(sel), 3)
                val = val + fr[None, :, None] * (val_hi - val)
            out[start:start + chunk] += (val * wl[None, :, None]).sum(1)
    return (out / n_dot_l.sum()).view(h, w, 3)


def lobe_weight(n_dot_l: torch.Tensor, alpha: float | torch.Tensor) -> torch.Tensor:
    """The prefilter's weight of a light direction besides D(h) (pdf D/4 when v = n): Smith's
    G1(n·l), zero below the horizon. At normal incidence (v = n) the GGX integrand is
    D·G1(v)·G1(l)/4 with G1(v) = 1, so this weight makes the split sum exact there
    (Karis' n·l is not: it under-weights grazing light, rough metal read too dark, issue #23)."""
    if PREFILTER_WEIGHT == "n_dot_l":
        return n_dot_l.clamp_min(0.0)
    alpha = torch.as_tensor(alpha, dtype=n_dot_l.dtype)
    return torch.where(n_dot_l > 0, smith_g1(n_dot_l.clamp_min(1e-6), alpha), torch.zeros_like(n_dot_l))


def lobe_halfwidth(roughness: float) -> float:
    """Angle (radians) from the lobe axis to where the N = V = R GGX lobe falls to half its peak:
    D(h) halves at tan²θh = α²(√2 − 1), and l = reflect(−n, h) turns by 2θh."""
    alpha = max(roughness, 1e-3) ** 2
    return 2.0 * math.atan(alpha * math.sqrt(math.sqrt(2.0) - 1.0))


def prefilter_specular_exact(src_chain: list[torch.Tensor], roughness: float, out_hw: tuple[int, int],
                             texels_per_halfwidth: float = 8.0, row_chunk: int = 8,
                             max_elems: int = 1 << 26) -> torch.Tensor | None:
    """GGX-prefiltered lat-long ``[h, w, 3]`` at ``roughness``: the exact quadrature
    ``Σ L(l) D(h) max(n·l, 0) dω / Σ D(h) max(n·l, 0) dω`` over *every* texel of a source level,
    no sampling (issue #23: importance sampling missed the studio HDRI's small, very bright lamps).

    The kernel depends on n·l only, and on a lat-long grid n·l for output row i and source
    row i' depends only on the longitude difference, so each (i, i') pair is a circular
    cross-correlation along longitude: done with real FFTs, summed over i' in frequency space.
    The source level is the coarsest whose texel is ≤ halfwidth / ``texels_per_halfwidth``
    (midpoint rule on the box-filtered level). Returns None when the level's width is not a
    multiple of the output's, when even the full-resolution source has fewer than 2 texels per
    halfwidth (mirror-like lobes) or when ``h · hs · ws`` exceeds ``max_elems``: then use
    :func:`prefilter_specular`.
    """
    h, w = out_hw
    alpha = max(roughness, 1e-3) ** 2
    target = lobe_halfwidth(roughness) / texels_per_halfwidth
    src = src_chain[0]
    for level in src_chain:
        if math.pi / level.shape[0] <= target and level.shape[1] >= w:
            src = level
    hs, ws = src.shape[:2]
    if ws % w or ws < w or math.pi / hs > target * texels_per_halfwidth / 2 or h * hs * ws > max_elems:
        return None  # no level is fine enough for the midpoint rule (sharp lobes), or too costly
    m = ws // w
    f32 = torch.float32  # angles in fp64, the sums in fp32: 2x faster, error ~1e-6 of the peak
    src_hat = torch.fft.rfft(src.to(f32).permute(0, 2, 1), dim=-1)  # [hs, 3, ws/2+1]
    theta_s = (torch.arange(hs, dtype=torch.float64) + 0.5) * (math.pi / hs)
    sa = latlong_solid_angles(hs, ws)[:, 0].to(f32)  # [hs]
    # longitude offset of kernel index k: source centre j' = k + j·m minus output centre j
    dphi = (torch.arange(ws, dtype=torch.float64) + 0.5 - m / 2.0) * (2 * math.pi / ws)  # [ws]
    theta_o = (torch.arange(h, dtype=torch.float64) + 0.5) * (math.pi / h)
    out = torch.empty((h, w, 3), dtype=f32)
    a2 = alpha * alpha
    for start in range(0, h, row_chunk):
        to = theta_o[start:start + row_chunk]  # [r]
        nl = (torch.cos(to)[:, None, None] * torch.cos(theta_s)[None, :, None]
              + torch.sin(to)[:, None, None] * torch.sin(theta_s)[None, :, None] * torch.cos(dphi)[None, None]).to(f32)
        nh2 = (0.5 * (1.0 + nl)).clamp_min(0.0)  # (n·h)² for h = (n + l)/|n + l|
        den = nh2 * (a2 - 1.0) + 1.0
        kern = (a2 / (math.pi * den * den)) * lobe_weight(nl, alpha) * sa[None, :, None]  # [r, hs, ws]
        norm = kern.sum((1, 2))  # [r]
        k_hat = torch.fft.rfft(kern, dim=-1)  # [r, hs, ws/2+1]
        spec = torch.einsum("rif,icf->rcf", k_hat.conj(), src_hat)  # [r, 3, ws/2+1]
        corr = torch.fft.irfft(spec, n=ws, dim=-1)[..., ::m]  # [r, 3, w]: c[j·m] = Σ K[k] L[k + j·m]
        out[start:start + row_chunk] = (corr / norm[:, None, None]).permute(0, 2, 1)
    return out.to(torch.float32)


def compute_irradiance(src: torch.Tensor, out_hw: tuple[int, int] = (32, 64), src_h: int = 64,
                       chunk: int = 512) -> torch.Tensor:
    """``[h, w, 3]`` irradiance / π: (1/π) ∫ L(l) max(n·l, 0) dl by dense quadrature.

    The source is box-filtered to ``src_h × 2·src_h`` first (the cosine lobe is
    broad); the weights are normalised by their own sum so a constant sky is
    reproduced exactly (the quadrature's only error is then its smoothing).
    """
    chain = latlong_pyramid(src.to(torch.float64))
    level = next((c for c in chain if c.shape[0] <= src_h), chain[-1])
    hs, ws = level.shape[:2]
    ldirs = latlong_dirs(hs, ws).reshape(-1, 3)
    sa = latlong_solid_angles(hs, ws).expand(hs, ws).reshape(-1)
    radiance = level.reshape(-1, 3)
    h, w = out_hw
    ndirs = latlong_dirs(h, w).reshape(-1, 3)
    out = torch.zeros((ndirs.shape[0], 3), dtype=torch.float64)
    for start in range(0, ndirs.shape[0], chunk):
        cos = (ndirs[start:start + chunk] @ ldirs.T).clamp_min(0.0) * sa  # [n, L]
        out[start:start + chunk] = (cos @ radiance) / cos.sum(-1, keepdim=True)
    return out.view(h, w, 3).to(torch.float32)


def mip_roughness(num_levels: int, tail_levels: int = 1) -> list[float]:
    """Roughness of each specular level: 0.08 … 0.5 linearly over the first ``num_levels − tail_levels``,
    then ``tail_levels`` more spread linearly up to 1.0 (``tail_levels = 1``: nvdiffrec's and CasTex's
    mapping, one level at 1.0; more tail levels keep rough lookups from blending 0.5 with 1.0,
    which made rough metal 4.5 % too dark under the studio HDRI, issue #23)."""
    n = num_levels - tail_levels
    head = [MIN_ROUGHNESS + (MAX_ROUGHNESS - MIN_ROUGHNESS) * i / max(n - 1, 1) for i in range(n)]
    return head + [MAX_ROUGHNESS + (1.0 - MAX_ROUGHNESS) * (i + 1) / tail_levels for i in range(tail_levels)]


def roughness_to_level(roughness: torch.Tensor, levels: int | list[float]) -> torch.Tensor:
    """Continuous mip level for a roughness: piecewise-linear inverse of the level roughness list
    (``levels``; an int means :func:`mip_roughness` of that many levels)."""
    rough = mip_roughness(levels) if isinstance(levels, int) else list(levels)
    r = roughness.clamp(rough[0], rough[-1])
    level = torch.zeros_like(r)
    for k in range(len(rough) - 1):  # a few levels: a where-chain stays differentiable in roughness
        seg = (r - rough[k]) / (rough[k + 1] - rough[k]) + k
        level = torch.where(r >= rough[k], seg, level)
    return level
