"""Mipmapped trilinear texture sampling: known values, LOD, gradients."""

from __future__ import annotations

import torch

from castex.render.texture_sampling import build_mip_chain, make_taps, max_levels, sample_trilinear, uv_lod


def _texel_centre_uv(h: int, w: int) -> torch.Tensor:
    """UVs of all texel centres, row-major from the top row (row = (1 − v)·H)."""
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    u = (xs.reshape(-1).double() + 0.5) / w
    v = 1.0 - (ys.reshape(-1).double() + 0.5) / h
    return torch.stack([u, v], -1)


def test_bilinear_at_texel_centres_returns_texels():
    tex = torch.rand(8, 16, 3, dtype=torch.float64)
    out = sample_trilinear(tex, _texel_centre_uv(8, 16), None)
    torch.testing.assert_close(out, tex.reshape(-1, 3))


def test_bilinear_midpoint_and_clamp_to_edge():
    tex = torch.tensor([[[0.0], [1.0]], [[2.0], [3.0]]], dtype=torch.float64)  # row 0 = top
    uv = torch.tensor([[0.5, 0.5], [0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
    out = sample_trilinear(tex, uv, None)[:, 0]
    torch.testing.assert_close(out, torch.tensor([1.5, 0.0, 3.0], dtype=torch.float64))


def test_mip_chain_is_block_average_and_top_level_is_mean():
    tex = torch.rand(16, 16, 2, dtype=torch.float64)
    chain = build_mip_chain(tex, max_levels((16, 16)))
    assert [c.shape[0] for c in chain] == [16, 8, 4, 2, 1]
    torch.testing.assert_close(chain[2], tex.view(4, 4, 4, 4, 2).mean((1, 3)))
    uv = torch.rand(5, 2, dtype=torch.float64)
    out = sample_trilinear(tex, uv, torch.full((5,), 10.0, dtype=torch.float64))  # clamped to the last level
    torch.testing.assert_close(out, tex.mean((0, 1)).expand(5, 2))


def test_lod_blends_levels_linearly():
    tex = torch.rand(8, 8, 1, dtype=torch.float64)
    chain = build_mip_chain(tex, 4)
    uv = torch.tensor([[0.3, 0.6]], dtype=torch.float64)
    lo = sample_trilinear(tex, uv, torch.tensor([1.0], dtype=torch.float64))
    hi = sample_trilinear(tex, uv, torch.tensor([2.0], dtype=torch.float64))
    mid = sample_trilinear(tex, uv, torch.tensor([1.25], dtype=torch.float64))
    torch.testing.assert_close(mid, 0.75 * lo + 0.25 * hi)
    # level 1 lookup equals a bilinear lookup of the half-size box-filtered map
    torch.testing.assert_close(lo, sample_trilinear(chain[1], uv, None))


def test_uv_lod_from_derivatives():
    dx = torch.tensor([[1 / 256, 0.0], [4 / 256, 0.0], [0.0, 0.0]])
    dy = torch.tensor([[0.0, 1 / 256], [0.0, 1 / 256], [0.0, 8 / 256]])
    torch.testing.assert_close(uv_lod(dx, dy, (256, 256)), torch.tensor([0.0, 2.0, 3.0]))


def test_taps_only_build_needed_levels():
    uv = torch.rand(100, 2)
    taps = make_taps(uv, torch.full((100,), 1.5), (4096, 4096))
    assert taps.num_levels == 3  # levels 1 and 2 only are sampled, chain built to level 2
    assert {lv[0] for lv in taps.levels} == {1, 2}
    total = torch.zeros(100).index_add(0, torch.cat([lv[1] for lv in taps.levels]),
                                       torch.cat([lv[3].sum(1) for lv in taps.levels]))
    torch.testing.assert_close(total, torch.ones(100))  # the weights are a partition of unity


def test_gradcheck_texture_sampling():
    torch.manual_seed(0)
    tex = torch.rand(4, 4, 2, dtype=torch.float64, requires_grad=True)
    uv = torch.rand(12, 2, dtype=torch.float64)
    lod = torch.rand(12, dtype=torch.float64) * 2.0
    assert torch.autograd.gradcheck(lambda t: sample_trilinear(t, uv, lod), (tex,))
    # non-square, odd size (ceil-mode pooling)
    tex2 = torch.rand(3, 5, 1, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: sample_trilinear(t, uv, lod), (tex2,))


def test_sample_maps_equals_per_map_sampling():
    from castex.render.texture_sampling import sample_maps

    torch.manual_seed(2)
    for h, w in ((16, 16), (10, 6)):  # even (stacked fast path) and odd (fallback)
        texs = [torch.rand(h, w, c, dtype=torch.float64) for c in (3, 1, 1, 3)]
        uv = torch.rand(40, 2, dtype=torch.float64)
        lod = torch.rand(40, dtype=torch.float64) * 4
        taps = make_taps(uv, lod, (h, w))
        joint = sample_maps(texs, taps)
        separate = torch.cat([sample_trilinear(t, uv, lod) for t in texs], -1)
        torch.testing.assert_close(joint, separate)
    small = [torch.rand(4, 4, c, dtype=torch.float64, requires_grad=True) for c in (2, 1)]
    uv, lod = torch.rand(10, 2, dtype=torch.float64), torch.rand(10, dtype=torch.float64) * 2
    taps = make_taps(uv, lod, (4, 4))
    assert torch.autograd.gradcheck(lambda a, b: sample_maps([a, b], taps), tuple(small))


def test_lod_and_mips_on_a_non_square_map():
    """An (H, W) = (64, 256) map: u scales by W and v by H (a swap gives other levels), the chain
    halves both sides down to min side 1 (7 levels), each level the block average."""
    dx = torch.tensor([[1 / 256, 0.0], [0.0, 0.0]])
    dy = torch.tensor([[0.0, 1 / 256], [0.0, 4 / 64]])
    torch.testing.assert_close(uv_lod(dx, dy, (64, 256)), torch.tensor([0.0, 2.0]))
    tex = torch.rand(64, 256, 1, dtype=torch.float64)
    assert max_levels((64, 256)) == 7
    chain = build_mip_chain(tex, max_levels((64, 256)))
    assert [tuple(c.shape[:2]) for c in chain] == [(64 >> k, 256 >> k) for k in range(7)]
    torch.testing.assert_close(chain[3], tex.view(8, 8, 32, 8, 1).mean((1, 3)))
    out = sample_trilinear(tex, _texel_centre_uv(8, 32), torch.full((256,), 3.0, dtype=torch.float64))
    torch.testing.assert_close(out, chain[3].reshape(-1, 1))


def _autograd_sample_maps(texs, taps):
    """The pre-#23 sample_maps, a reference: the whole stacked pyramid through plain autograd."""
    from castex.render.texture_sampling import _gather_level, downsample2x

    out = texs[0].new_zeros((taps.num_points, sum(t.shape[-1] for t in texs)))
    stacked = build_mip_chain(torch.cat([downsample2x(t) for t in texs], -1), taps.num_levels - 1) \
        if taps.num_levels > 1 else []
    for level, rows, index, weight in taps.levels:
        vals = torch.cat([_gather_level(t, index, weight) for t in texs], -1) if level == 0 \
            else _gather_level(stacked[level - 1], index, weight)
        out = out.index_add(0, rows, vals)
    return out


def test_blocked_sample_maps_equals_the_autograd_pyramid(monkeypatch):
    """sample_maps builds levels 1–2 and makes gradients in row blocks (issue #23's memory goal).
    Known answer: the plain-autograd pyramid, on random maps, UVs (some off the map) and LODs up to
    past the chain, with blocks from one per map down to 8 rows. Forward bit-identical; gradients
    bit-identical on even sizes, ≤ 1e-6 on odd ones (measured max 9.5e-7: the edge fold adds three
    terms in another order)."""
    import castex.render.texture_sampling as ts

    torch.manual_seed(3)
    for block in (1 << 21, 60):
        monkeypatch.setattr(ts, "BLOCK_ELEMENTS", block)
        for (h, w), lod_max in (((64, 64), 9.0), ((128, 32), 3.0), ((37, 53), 9.0), ((5, 9), 3.0), ((64, 64), 0.0)):
            texs = [torch.rand(h, w, c, requires_grad=True) for c in (3, 1, 1, 3)]
            uv = torch.rand(700, 2) * 1.2 - 0.1
            taps = make_taps(uv, torch.rand(700) * lod_max if lod_max else None, (h, w))
            ref, new = _autograd_sample_maps(texs, taps), ts.sample_maps(texs, taps)
            assert torch.equal(ref, new), (h, w, block)
            g = torch.randn_like(ref)
            for a, b in zip(torch.autograd.grad(ref, texs, g), torch.autograd.grad(new, texs, g)):
                if h % 2 == 0 and w % 2 == 0:
                    assert torch.equal(a, b), (h, w, block, (a - b).abs().max())
                else:
                    assert (a - b).abs().max() <= 1e-6, (h, w, block)
                    assert a.abs().max() > 0.1  # not a vacuous zero gradient


def test_gradcheck_blocked_sample_maps_in_float64(monkeypatch):
    """The blocked backward against finite differences: a 16×12 and an odd 11×7 map, LODs to past
    the chain (whole levels ≥ 3 and blocked levels 1–2 both sampled), blocks of 4 rows."""
    import castex.render.texture_sampling as ts

    monkeypatch.setattr(ts, "BLOCK_ELEMENTS", 16)
    torch.manual_seed(4)
    for h, w in ((16, 12), (11, 7)):
        texs = [torch.rand(h, w, c, dtype=torch.float64, requires_grad=True) for c in (2, 1)]
        uv, lod = torch.rand(30, 2, dtype=torch.float64), torch.rand(30, dtype=torch.float64) * 4.5
        taps = make_taps(uv, lod, (h, w))
        assert taps.num_levels >= 4 or min(h, w) < 8
        assert torch.autograd.gradcheck(lambda a, b: ts.sample_maps([a, b], taps), tuple(texs))
