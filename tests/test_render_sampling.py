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
