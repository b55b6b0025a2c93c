"""Mipmapped (trilinear) texture sampling, differentiable w.r.t. the texture.

Textures are channels-last ``[H, W, C]`` with row 0 at the top; a UV ``(u, v)``
(origin bottom-left, v up) lands on continuous texel coordinates
``x = u·W − 0.5``, ``y = (1 − v)·H − 0.5`` (texel centres at integers), clamped to
the edge. The level of detail comes from the screen-space UV derivatives
(OpenGL's ρ = max(|∂uv/∂x|, |∂uv/∂y|) in texels, λ = log2 ρ).

Written by hand (not ``grid_sample``) because the pyramid is kept channels-last
and sampled at a few points per level: gathering 4 taps per point from the one
or two levels each point needs avoids a channels-first copy of a 4K map every
step, which is what keeps 4K maps nearly as cheap as 1K ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


def max_levels(size: tuple[int, int]) -> int:
    """Number of levels of a full mip chain for a ``(H, W)`` texture (down to 1 texel)."""
    return int(math.floor(math.log2(max(1, min(size))))) + 1


class _Box2x2(torch.autograd.Function):
    """2×2 box downsample of a channels-last ``[H, W, C]`` map with even H and W.

    Hand-written because it is the one per-step cost that grows with the texture:
    two strided adds forward, one broadcast copy backward (avg_pool2d's backward and
    the autograd of slicing both materialise extra full-size buffers).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        h, w, c = x.shape
        rows = x.view(h // 2, 2, w * c)
        rows = (rows[:, 0] + rows[:, 1]).view(h // 2, w // 2, 2, c)
        return (rows[:, :, 0] + rows[:, :, 1]) * 0.25

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> torch.Tensor:
        h2, w2, c = g.shape  # one full-size result; g may be a strided slice (stacked levels): no copy of it
        out = g.new_empty((h2 * 2, w2 * 2, c))
        out.view(h2, 2, w2, 2, c).copy_(g[:, None, :, None, :].expand(h2, 2, w2, 2, c))
        return out.mul_(0.25)


def downsample2x(x: torch.Tensor) -> torch.Tensor:
    """``[H, W, C]`` → ``[ceil(H/2), ceil(W/2), C]`` box filter (odd sizes: the edge row/column is repeated)."""
    h, w = x.shape[:2]
    if h % 2 or w % 2:
        x = torch.cat([x, x[-1:]], 0) if h % 2 else x
        x = torch.cat([x, x[:, -1:]], 1) if w % 2 else x
    if h == 1:
        x = torch.cat([x, x], 0)
    if w == 1:
        x = torch.cat([x, x], 1)
    return _Box2x2.apply(x.contiguous())


def build_mip_chain(tex: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """``[H, W, C]`` → ``levels`` maps ``[H >> l, W >> l, C]`` by 2×2 box filtering.

    Odd sizes round up (the last row/column is repeated). Differentiable; each level
    costs a quarter of the previous, so the chain is 4/3 of one read.
    """
    chain = [tex]
    for _ in range(1, levels):
        cur = chain[-1]
        if min(cur.shape[:2]) <= 1:
            break
        chain.append(downsample2x(cur))
    return chain


def uv_lod(uv_dx: torch.Tensor, uv_dy: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Level of detail ``[P]`` from UV derivatives ``[P, 2]`` per pixel step, for an ``(H, W)`` map."""
    h, w = size
    scale = uv_dx.new_tensor([float(w), float(h)])
    rho = torch.maximum((uv_dx * scale).norm(dim=-1), (uv_dy * scale).norm(dim=-1))
    return torch.log2(rho.clamp_min(1e-12)).clamp_min(0.0)


@dataclass
class MipTaps:
    """Precomputed gather indices and weights: sampling several maps of one size at the same points.

    ``levels[i] = (level, rows [n], index [n, 4], weight [n, 4])``: point ``rows`` gets
    ``sum(weight · map_level.flat[index])``. Built once per step (no gradient),
    applied to each map of the same size.
    """

    num_points: int
    num_levels: int
    levels: list[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]]

    def apply(self, chain: list[torch.Tensor]) -> torch.Tensor:
        """Sample a mip chain (``[h_l, w_l, C]`` per level) → ``[P, C]``."""
        c = chain[0].shape[-1]
        out = chain[0].new_zeros((self.num_points, c))
        for level, rows, index, weight in self.levels:
            out = out.index_add(0, rows, _gather_level(chain[level], index, weight))
        return out


class _GatherRows(torch.autograd.Function):
    """``flat[index]`` whose backward is deterministic: autograd's own backward of advanced
    indexing accumulates with ``index_put_(accumulate=True)``, which on CPU sums in a
    thread-dependent order, so two identical steps gave different gradients (and a resumed
    run drifted from an uninterrupted one); ``index_add_`` sums in index order."""

    @staticmethod
    def forward(ctx, flat: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(index)
        ctx.rows = flat.shape[0]
        return flat[index]

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        (index,) = ctx.saved_tensors
        grad = g.new_zeros((ctx.rows, g.shape[1])).index_add_(0, index, g)
        return grad, None


def _gather_level(tex: torch.Tensor, index: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``sum_k weight[:, k] · tex.flat[index[:, k]]`` → ``[n, C]`` (one gather; the 4-term sum unrolled,
    which is faster on CPU than a batched matmul of 1×4 by 4×C matrices)."""
    c = tex.shape[-1]
    vals = _GatherRows.apply(tex.reshape(-1, c), index.reshape(-1)).view(*index.shape, c)  # [n, 4, C]
    w = weight.to(vals.dtype).unsqueeze(-1)  # [n, 4, 1]
    return vals[:, 0] * w[:, 0] + vals[:, 1] * w[:, 1] + vals[:, 2] * w[:, 2] + vals[:, 3] * w[:, 3]


def _bilinear_taps(uv: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat indices ``[n, 4]`` and weights ``[n, 4]`` of the bilinear footprint (clamp to edge)."""
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.long(), y0.long()
    xs = torch.stack([x0, x0 + 1, x0, x0 + 1], -1).clamp(0, w - 1)
    ys = torch.stack([y0, y0, y0 + 1, y0 + 1], -1).clamp(0, h - 1)
    wx = torch.stack([1 - fx, fx, 1 - fx, fx], -1)
    wy = torch.stack([1 - fy, 1 - fy, fy, fy], -1)
    return ys * w + xs, wx * wy


def make_taps(uv: torch.Tensor, lod: torch.Tensor | None, size: tuple[int, int],
              max_level: int | None = None) -> MipTaps:
    """Trilinear taps for points ``uv [P, 2]`` at levels ``lod [P]`` (None: level 0, bilinear).

    λ is clamped to the chain; a point blends level ⌊λ⌋ and ⌊λ⌋+1 by the fraction.
    Only levels some point needs appear; ``num_levels`` says how deep the chain must go.
    """
    uv = uv.detach()
    p = uv.shape[0]
    h, w = size
    top = max_levels(size) - 1 if max_level is None else min(max_level, max_levels(size) - 1)
    if lod is None or top == 0 or p == 0:
        index, weight = _bilinear_taps(uv, h, w)
        rows = torch.arange(p, device=uv.device)
        return MipTaps(p, 1, [(0, rows, index, weight)])
    lod = lod.detach().clamp(0.0, float(top))
    l0 = torch.floor(lod).long().clamp_max(max(top - 1, 0))
    frac = lod - l0
    levels = []
    for level in range(0, top + 1):
        sel_lo = torch.nonzero(l0 == level).squeeze(1)
        sel_hi = torch.nonzero(l0 + 1 == level).squeeze(1)
        if sel_lo.numel() + sel_hi.numel() == 0:
            continue
        rows = torch.cat([sel_lo, sel_hi])
        blend = torch.cat([1.0 - frac[sel_lo], frac[sel_hi]])
        hl, wl = _level_size(h, level), _level_size(w, level)
        index, weight = _bilinear_taps(uv[rows], hl, wl)
        levels.append((level, rows, index, weight * blend.unsqueeze(-1)))
    deepest = max(lv[0] for lv in levels) if levels else 0
    return MipTaps(p, deepest + 1, levels)


def _level_size(n: int, level: int) -> int:
    for _ in range(level):
        n = max(1, (n + 1) // 2)
    return n


# Levels below this one are never held whole during a ``sample_maps`` forward or backward: they are
# built (forward) and their gradients summed (backward) in row blocks of the base map; this level and
# the coarser ones are held whole (at 4096², 8 channels: 8 MiB for level 3, against 128 MiB for level 1).
FIRST_WHOLE_LEVEL = 3
BLOCK_ELEMENTS = 1 << 21  # base-map values (all maps' channels) per row block: 8 MiB fp32
# The attribute a leaf map may carry to take its gradient in row blocks instead of as one tensor
# (castex.texture_adam sets it with ``fused=True``): ``sink(grad: MapGradient)``; the backward then
# returns no gradient for that map.
GRAD_SINK_ATTR = "_castex_grad_sink"


def sample_maps(texs: list[torch.Tensor], taps: MipTaps) -> torch.Tensor:
    """Sample several maps of one size at the same taps → ``[P, ΣC]`` (channels in order).

    Level 0 is gathered from each map directly (when any point needs it); level 1 and
    coarser are built on the stacked channels of all maps, so each is gathered once.
    The values are those of :func:`build_mip_chain` + :meth:`MipTaps.apply` per map, bit for bit.

    Why a hand-written autograd Function (issue #23): sampling is linear in the maps, so its
    backward needs only the taps, and a map's gradient is the tap gradients scattered into the
    levels and pushed down by the transposed box filter. Autograd of the plain pyramid kept every
    level's gradient and several full-size map gradients alive at once (445 MiB of the 4K step's
    peak); here the levels finer than ``FIRST_WHOLE_LEVEL`` exist only as row blocks, forward and
    backward, and a map with a gradient sink (fused TextureAdam) is updated block by block, so no
    full-size gradient is ever made.
    """
    if not taps.levels:
        return texs[0].new_zeros((taps.num_points, sum(t.shape[-1] for t in texs)))
    return _SampleMaps.apply(taps, *texs)


def _upsample_t(g: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """Transposed 2×2 box (with :func:`downsample2x`'s edge padding) of a coarse block ``[r, c, C]`` onto
    the finer block ``[rows, cols, C]`` it was built from (``rows`` < 2r only on the last block of an odd
    level; ``cols`` < 2c when the level's width is odd). Same arithmetic as the autograd of
    ``downsample2x``: broadcast copy, × 0.25, then the padded column and row added onto the edge."""
    r, c, ch = g.shape
    out = g.new_empty((r * 2, c * 2, ch))
    out.view(r, 2, c, 2, ch).copy_(g[:, None, :, None, :].expand(r, 2, c, 2, ch))
    out.mul_(0.25)
    if cols < 2 * c:
        out[:, cols - 1] += out[:, cols]
        out = out[:, :cols]
    if rows < 2 * r:
        out[rows - 1] += out[rows]
        out = out[:rows]
    return out


def _box_block(x: torch.Tensor, last: bool) -> torch.Tensor:
    """:func:`downsample2x` of a row block ``[R, W, C]`` of a level (R even unless ``last``, the level's
    final block): the same padding and the same additions, so the block of the next level is bit-equal
    to the rows of the whole-level downsample."""
    h, w = x.shape[:2]
    if h % 2:
        assert last, "only the last block of a level may have an odd row count"
        x = torch.cat([x, x[-1:]], 0)
    if w % 2:
        x = torch.cat([x, x[:, -1:]], 1)
    return _Box2x2.forward(None, x.contiguous())


@dataclass
class _Scatter:
    """One level's tap corners sorted by destination texel (stable: equal texels keep the order
    autograd's ``index_add_`` summed them in): ``index [m]`` into the level's flat texels, ``src
    [m, ΣC]`` the corner gradients (backward) or the positions ``pos [m]`` in the corner list (forward)."""

    index: torch.Tensor
    order: torch.Tensor

    @classmethod
    def of(cls, index: torch.Tensor) -> "_Scatter":
        flat = index.reshape(-1)
        order = torch.argsort(flat, stable=True)
        return cls(flat[order], order)

    def span(self, lo: int, hi: int) -> tuple[int, int]:
        """Positions in the sorted list of the corners landing on flat texels ``[lo, hi)``."""
        a = int(torch.searchsorted(self.index, lo))
        b = int(torch.searchsorted(self.index, hi))
        return a, b


def _level_shapes(h: int, w: int, levels: int) -> list[tuple[int, int]]:
    return [(_level_size(h, l), _level_size(w, l)) for l in range(levels)]


def _block_rows(h: int, w: int, channels: int, align: int) -> int:
    """Base-map rows per block: about BLOCK_ELEMENTS values, a multiple of ``align`` (2^levels blocked)."""
    rows = max(1, BLOCK_ELEMENTS // max(1, w * channels))
    return max(align, rows // align * align)


def _weighted_sum(vals: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """The 4-term sum of :func:`_gather_level` on gathered corners ``[n, 4, C]`` (same order)."""
    w = weight.to(vals.dtype).unsqueeze(-1)
    return vals[:, 0] * w[:, 0] + vals[:, 1] * w[:, 1] + vals[:, 2] * w[:, 2] + vals[:, 3] * w[:, 3]


class _SampleMaps(torch.autograd.Function):
    """``sample_maps`` with a backward that never holds a full-size level or map gradient (see there)."""

    @staticmethod
    def forward(ctx, taps: MipTaps, *texs: torch.Tensor) -> torch.Tensor:
        channels = [t.shape[-1] for t in texs]
        total = sum(channels)
        h, w = texs[0].shape[:2]
        deepest = taps.num_levels - 1
        shapes = _level_shapes(h, w, deepest + 1)
        blocked = min(deepest, FIRST_WHOLE_LEVEL - 1)  # levels 1..blocked exist only as row blocks
        whole_from = blocked + 1  # levels ≥ this are held whole (when deepest reaches them)
        by_level = {lv[0]: lv for lv in taps.levels}
        vals: dict[int, torch.Tensor] = {}
        if 0 in by_level:
            _, rows, index, weight = by_level[0]
            vals[0] = torch.cat([_gather_level(t, index, weight) for t in texs], -1)
        whole: list[torch.Tensor] = []
        if deepest >= 1:
            corners = {l: torch.empty((by_level[l][2].numel(), total), dtype=texs[0].dtype, device=texs[0].device)
                       for l in range(1, blocked + 1) if l in by_level}
            scatters = {l: _Scatter.of(by_level[l][2]) for l in corners}
            top = None
            if whole_from <= deepest:
                hw, ww = shapes[whole_from]
                top = texs[0].new_empty((hw, ww, total))
            align = 1 << (whole_from if top is not None else blocked)
            step = _block_rows(h, w, total, align)
            for a in range(0, h, step):
                b = min(h, a + step)
                last = b == h
                cur = torch.cat([_box_block(t[a:b], last) for t in texs], -1)  # level 1 rows
                for l in range(1, blocked + 1):
                    r0 = a >> l
                    wl = shapes[l][1]
                    if l in corners:
                        sc = scatters[l]
                        i0, i1 = sc.span(r0 * wl, (r0 + cur.shape[0]) * wl)
                        corners[l][sc.order[i0:i1]] = cur.reshape(-1, total)[sc.index[i0:i1] - r0 * wl]
                    if l < blocked or top is not None:
                        cur = _box_block(cur, last)
                if top is not None:
                    r0 = a >> whole_from
                    top[r0:r0 + cur.shape[0]] = cur
            for l, cv in corners.items():
                vals[l] = _weighted_sum(cv.view(-1, 4, total), by_level[l][3])
            if top is not None:
                whole = build_mip_chain(top, deepest - whole_from + 1)
                for l in range(whole_from, deepest + 1):
                    if l in by_level:
                        _, rows, index, weight = by_level[l]
                        vals[l] = _gather_level(whole[l - whole_from], index, weight)
        out = texs[0].new_zeros((taps.num_points, total))
        for level, rows, index, weight in taps.levels:
            out = out.index_add(0, rows, vals[level])
        ctx.taps = taps
        ctx.meta = (h, w, channels, texs[0].dtype, texs[0].device)
        ctx.sinks = [getattr(t, GRAD_SINK_ATTR, None) if t.is_leaf and t.requires_grad else None for t in texs]
        return out

    @staticmethod
    def backward(ctx, g_out: torch.Tensor):
        taps: MipTaps = ctx.taps
        h, w, channels, dtype, device = ctx.meta
        grads = _MapGradients(taps, g_out, h, w, channels)
        result: list[torch.Tensor | None] = [None]
        for m, sink in enumerate(ctx.sinks):
            if not ctx.needs_input_grad[m + 1]:
                result.append(None)
            elif sink is not None:
                sink(grads.of(m))
                result.append(None)
            else:
                result.append(grads.of(m).dense())
        return tuple(result)


class _MapGradients:
    """The gradients of all maps of one ``sample_maps`` call, from the tap gradients (see MapGradient)."""

    def __init__(self, taps: MipTaps, g_out: torch.Tensor, h: int, w: int, channels: list[int]):
        self.h, self.w, self.channels = h, w, channels
        total = sum(channels)
        self.total = total
        self.dtype, self.device = g_out.dtype, g_out.device
        deepest = taps.num_levels - 1
        self.shapes = _level_shapes(h, w, deepest + 1)
        self.blocked = min(deepest, FIRST_WHOLE_LEVEL - 1)
        whole_from = self.blocked + 1
        self.finite = bool(torch.isfinite(g_out).all()) and \
            bool((g_out.detach().abs().double().sum(0) < 1e36).all())
        # corner gradients per level: g_out[rows] · weight, point-major as _gather_level's autograd makes them
        src: dict[int, torch.Tensor] = {}
        self.scatter: dict[int, _Scatter] = {}
        for level, rows, index, weight in taps.levels:
            gv = g_out.index_select(0, rows)  # [n, ΣC]
            wv = weight.to(gv.dtype)
            corner = torch.stack([gv * wv[:, k:k + 1] for k in range(4)], 1).view(-1, total)  # [n·4, ΣC]
            if level <= self.blocked:
                sc = _Scatter.of(index)
                self.scatter[level] = sc
                src[level] = corner[sc.order]
            else:
                src[level] = (index.reshape(-1), corner)
        self.src = src
        self.top: torch.Tensor | None = None  # gradient of level whole_from, whole [h, w, ΣC]
        if whole_from <= deepest:
            g = None
            for l in range(deepest, whole_from - 1, -1):
                hl, wl = self.shapes[l]
                acc = None
                if l in src:
                    idx, corner = src[l]
                    acc = corner.new_zeros((hl * wl, total)).index_add_(0, idx, corner).view(hl, wl, total)
                if g is not None:
                    up = _upsample_t(g, hl, wl)
                    acc = up if acc is None else acc + up
                g = acc if acc is not None else g_out.new_zeros((hl, wl, total))
            self.top = g
        self.align = 1 << (whole_from if self.top is not None else self.blocked)

    def of(self, m: int) -> "MapGradient":
        c0 = sum(self.channels[:m])
        return MapGradient(self, slice(c0, c0 + self.channels[m]))

    def _scatter_block(self, level: int, r0: int, r1: int, cs: slice) -> torch.Tensor:
        hl, wl = self.shapes[level]
        c = cs.stop - cs.start
        acc = torch.zeros(((r1 - r0) * wl, c), dtype=self.dtype, device=self.device)
        if level in self.scatter:
            sc = self.scatter[level]
            i0, i1 = sc.span(r0 * wl, r1 * wl)
            if i1 > i0:
                acc.index_add_(0, sc.index[i0:i1] - r0 * wl, self.src[level][i0:i1, cs])
        return acc.view(r1 - r0, wl, c)

    def block(self, a: int, b: int, cs: slice) -> torch.Tensor:
        """The gradient of base rows ``[a, b)`` (``a`` aligned) for channels ``cs`` → ``[b - a, W, C]``."""
        last = b == self.h
        g = None
        top_level = self.blocked + 1 if self.top is not None else None
        if top_level is not None:
            r0 = a >> top_level
            r1 = self.shapes[top_level][0] if last else b >> top_level
            g = self.top[r0:r1, :, cs]
        for l in range(self.blocked, -1, -1):
            hl, wl = self.shapes[l]
            r0 = a >> l
            r1 = hl if last else b >> l
            acc = self._scatter_block(l, r0, r1, cs)
            if g is not None:
                acc = acc + _upsample_t(g, r1 - r0, wl)
            g = acc
        return g


class MapGradient:
    """The gradient of one ``[H, W, C]`` map from a :func:`sample_maps` call, made on demand in row
    blocks (the transposed pyramid, levels finer than ``FIRST_WHOLE_LEVEL`` never whole).

    ``finite``: True when every value is finite for certain (the incoming gradient is finite and
    its absolute sum per channel, a bound on any texel's gradient, is far from overflow); False
    means "check" (read the chunks once to see), not "non-finite"."""

    def __init__(self, owner: _MapGradients, cs: slice):
        self._o, self._cs = owner, cs
        self.shape = (owner.h, owner.w, cs.stop - cs.start)
        self.finite = owner.finite

    def blocks(self):
        """``(a, b, grad [b - a, W, C])`` for consecutive base-row blocks covering the map."""
        o = self._o
        step = _block_rows(o.h, o.w, self.shape[2] * 2, o.align)
        for a in range(0, o.h, step):
            b = min(o.h, a + step)
            yield a, b, o.block(a, b, self._cs)

    def flat_chunks(self, n: int):
        """The flattened gradient in consecutive pieces of ``n`` values (the last one shorter)."""
        pending: list[torch.Tensor] = []
        have = 0
        for _, _, blk in self.blocks():
            flat = blk.reshape(-1)
            while flat.numel():
                take = min(n - have, flat.numel())
                pending.append(flat[:take])
                have += take
                flat = flat[take:]
                if have == n:
                    yield pending[0] if len(pending) == 1 else torch.cat(pending)
                    pending, have = [], 0
        if have:
            yield pending[0] if len(pending) == 1 else torch.cat(pending)

    def dense(self) -> torch.Tensor:
        """The whole gradient ``[H, W, C]``."""
        out = None
        for a, b, blk in self.blocks():
            if out is None:
                out = blk.new_empty(self.shape)
            out[a:b] = blk
        return out


def sample_trilinear(tex: torch.Tensor, uv: torch.Tensor, lod: torch.Tensor | None) -> torch.Tensor:
    """Convenience: mipmapped sampling of one map ``[H, W, C]`` at ``uv [P, 2]``, ``lod [P]`` → ``[P, C]``."""
    taps = make_taps(uv, lod, tuple(tex.shape[:2]))
    return taps.apply(build_mip_chain(tex, taps.num_levels))
