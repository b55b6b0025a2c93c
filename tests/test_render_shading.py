"""Shading known answers: white furnace, normal mapping, gradients, compositing, encoding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from castex.camera import orbit_cameras
from castex.config import RenderConfig
from castex.render import Renderer
from castex.render.encoding import linear_to_srgb, srgb_to_linear, to_guidance
from castex.render.light import EnvLight
from castex.render.splitsum import latlong_dirs
from castex.render.shading import shade
from castex.textures import PBRMaps


@pytest.fixture(scope="module")
def furnace():
    return EnvLight.uniform(1.5)


def _maps(size=8, **kw) -> PBRMaps:
    return PBRMaps.constant(size, **kw)


def _interior(out, thresh=0.999):
    return out.alpha[..., 0] > thresh


def test_white_furnace_diffuse(uv_sphere, furnace):
    r = Renderer(uv_sphere, furnace, RenderConfig(supersample=1))
    cams = orbit_cameras([0.0, 120.0, 250.0], [0.0, 45.0, -60.0], 3.5)
    out = r.render(_maps(kd=1.0, metallic=0.0, roughness=0.5), cams, 48, specular=False)
    rgb = out.rgb[_interior(out)]
    rel = (rgb / 1.5 - 1).abs().max().item()
    print(f"white furnace, diffuse: max relative error {rel:.2e}")
    assert rgb.numel() > 1000 and rel < 0.01


def test_white_furnace_rough_metal(uv_sphere, furnace):
    """Metallic 1, roughness 1, kd 1 under a uniform sky: radiance = L · E(n·v), E the GGX
    directional albedo, checked against an independent Monte Carlo of E; the energy the
    single-scattering BRDF loses (1 − E) is reported, not hidden."""
    from test_light import _vndf_albedo

    r = Renderer(uv_sphere, furnace, RenderConfig(supersample=1))
    cams = orbit_cameras(30.0, 20.0, 3.5)
    gb = r.rasterize(cams, 48)
    out = r.render(_maps(kd=1.0, metallic=1.0, roughness=1.0), cams, 48, gbuffer=gb)
    g = gb.cache["geom"]
    nv = (g["n"] * g["v"]).sum(-1).clamp(0, 1)
    rgb = out.rgb.reshape(-1, 3)[g["idx"]][:, 0]
    gen = torch.Generator().manual_seed(7)
    order = torch.argsort(nv)
    picks = order[torch.linspace(0, len(order) - 1, 16).long()]  # pixels spanning n·v from grazing to head-on
    picks = picks[nv[picks] > 0.05]
    expected = np.array([1.5 * sum(_vndf_albedo(float(nv[i]), 1.0, 200_000, gen)) for i in picks])
    rel = np.abs(rgb[picks].numpy() / expected - 1)
    print(f"white furnace, metal r=1: max relative error vs MC {rel.max():.3%} (mean {rel.mean():.3%}); "
          f"energy reflected {float(rgb.min() / 1.5):.3f}..{float(rgb.max() / 1.5):.3f} of L")
    assert rel.max() < 0.02


def test_flat_normal_map_equals_no_normal_map(uv_sphere):
    light = EnvLight.default()
    r = Renderer(uv_sphere, light, RenderConfig(supersample=1))
    cams = orbit_cameras([10.0, 200.0], [25.0, -10.0], 3.5)
    maps = _maps(16, kd=0.6, metallic=0.3, roughness=0.4)
    gb = r.rasterize(cams, 32)
    out = r.render(maps, cams, 32, gbuffer=gb)
    g = gb.cache["geom"]
    n = g["view"].numel()
    ref = shade(torch.full((n, 3), 0.6), torch.full((n, 1), 0.4), torch.full((n, 1), 0.3), g["n"], g["v"], light)
    torch.testing.assert_close(out.rgb.reshape(-1, 3)[g["idx"]], ref, atol=1e-6, rtol=0)


def _one_sided_light(axis: int) -> EnvLight:
    d = latlong_dirs(32, 64).float()
    img = (2.0 * d[..., axis].clamp_min(0))[..., None].expand(32, 64, 3).contiguous()
    return EnvLight.from_latlong(img, base_height=32, samples=64)


@pytest.mark.parametrize("axis,tilt", [(0, (0.5, 0.0)), (1, (0.0, 0.5))])
def test_tilted_normal_map_turns_shading_toward_the_light(uv_sphere, axis, tilt):
    """Seen from the front (+Z) the sphere's tangent (+u) is world +X and its bitangent (+v)
    world +Y: a map normal tilted to +x (+y) must brighten under light from +X (+Y), and the
    opposite tilt must darken (glTF/OpenGL convention: +Y of the map is +v)."""
    r = Renderer(uv_sphere, _one_sided_light(axis), RenderConfig(supersample=1))
    cams = orbit_cameras(0.0, 0.0, 3.5)
    gb = r.rasterize(cams, 24)

    def centre(nxy):
        maps = _maps(16, kd=0.8, metallic=0.0, roughness=0.5)
        n = torch.tensor([nxy[0], nxy[1], 1.0])
        maps.normal[:] = n / n.norm()
        return float(r.render(maps, cams, 24, gbuffer=gb, specular=False).rgb[0, 10:14, 10:14, 0].mean())

    flat, toward, away = centre((0.0, 0.0)), centre(tilt), centre((-tilt[0], -tilt[1]))
    assert toward > flat * 1.2 and away < flat * 0.8, (toward, flat, away)


def test_gradcheck_shading():
    torch.manual_seed(0)
    img = torch.rand(8, 16, 3) + 0.2
    light = EnvLight.from_latlong(img, base_height=16, samples=64)
    p = 6
    dd = dict(dtype=torch.float64)
    kd = torch.rand(p, 3, **dd).requires_grad_()
    rough = (0.1 + 0.3 * torch.rand(p, 1, **dd)).requires_grad_()
    metal = torch.rand(p, 1, **dd).requires_grad_()
    n = torch.nn.functional.normalize(torch.randn(p, 3, **dd) + torch.tensor([0, 0, 2.0], **dd), dim=-1).requires_grad_()
    v = torch.nn.functional.normalize(torch.tensor([0.2, 0.1, 1.0], **dd).expand(p, 3), dim=-1)

    def fn(kd, rough, metal, n):
        return shade(kd, rough, metal, torch.nn.functional.normalize(n, dim=-1), v, light)

    assert torch.autograd.gradcheck(fn, (kd, rough, metal, n), eps=1e-6, atol=1e-4)


def test_gradcheck_render_wrt_maps(uv_sphere):
    light = EnvLight.default()
    r = Renderer(uv_sphere, light, RenderConfig(supersample=2))
    cams = orbit_cameras(30.0, 10.0, 3.2)
    gb = r.rasterize(cams, 4)
    base = PBRMaps.constant(4, kd=0.5, roughness=0.3, metallic=0.2, dtype=torch.float64)
    torch.manual_seed(1)
    kd0 = torch.rand(4, 4, 3, dtype=torch.float64).requires_grad_()
    rough0 = (0.15 + 0.3 * torch.rand(4, 4, 1, dtype=torch.float64)).requires_grad_()

    def fn(kd, rough):
        maps = PBRMaps(kd, rough, base.metallic, base.normal)
        return r.render(maps, cams, 4, gbuffer=gb).rgb

    assert torch.autograd.gradcheck(fn, (kd0, rough0), eps=1e-6, atol=1e-4, fast_mode=True)


def test_background_supersampling_and_gbuffer_reuse(uv_sphere):
    r = Renderer(uv_sphere, EnvLight.default(), RenderConfig(supersample=2))
    cams = orbit_cameras([0.0, 90.0], 0.0, 3.5)
    bg = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    maps = _maps(8)
    gb = r.rasterize(cams, 16)
    assert gb.shape == (2, 32, 32)
    out = r.render(maps, cams, 16, background=bg, gbuffer=gb)
    again = r.render(maps, cams, 16, background=bg)
    torch.testing.assert_close(out.rgb, again.rgb)
    assert out.rgb.shape == (2, 16, 16, 3) and out.alpha.shape == (2, 16, 16, 1)
    torch.testing.assert_close(out.rgb[:, 0, 0], bg)  # corners are background
    edge = (out.alpha > 0.01) & (out.alpha < 0.99)
    assert edge.any()  # supersampled silhouette has partial coverage
    with pytest.raises(ValueError, match="gbuffer"):
        r.render(maps, cams, 8, gbuffer=gb)


def test_gradients_reach_only_seen_texels(uv_sphere):
    r = Renderer(uv_sphere, EnvLight.default(), RenderConfig(supersample=1))
    maps = _maps(32)
    for t in maps.tensors().values():
        t.requires_grad_()
    out = r.render(maps, orbit_cameras(0.0, 0.0, 3.5), 32)
    out.rgb.sum().backward()
    g = maps.kd.grad.abs().sum(-1)
    assert g[:, 8:24].sum() > 0  # the front half of the u range (u ≈ 0.5 faces +Z)
    back = g[:, :8].sum() + g[:, 24:].sum()  # the back (u near 0 / 1) is only reached by coarse mips at the limb
    assert back < 0.05 * g[:, 8:24].sum(), (back, g[:, 8:24].sum())
    for name in ("roughness", "metallic", "normal"):
        assert getattr(maps, name).grad.abs().sum() > 0


def test_light_rotation_moves_highlights(uv_sphere):
    light = _one_sided_light(0)  # bright toward +X
    r = Renderer(uv_sphere, light, RenderConfig(supersample=1))
    cams = orbit_cameras(0.0, 0.0, 3.5)
    maps = _maps(8, kd=0.8, metallic=0.0)
    plain = r.render(maps, cams, 24, specular=False).rgb[0, 12, :, 0]
    turned = r.render(maps, cams, 24, specular=False, light_rotation_deg=torch.tensor([180.0])).rgb[0, 12, :, 0]
    assert plain[16] > plain[7] * 2  # lit from the right (+X) ...
    assert turned[7] > turned[16] * 2  # ... and from the left after half a turn
    torch.testing.assert_close(turned, plain.flip(0), atol=2e-2, rtol=0)


def test_encoding():
    x = torch.tensor([0.0, 0.0031308, 0.5, 1.0, 2.0])
    y = linear_to_srgb(x)
    np.testing.assert_allclose(y.numpy()[:4], [0.0, 0.04045, 0.735357, 1.0], atol=1e-4)
    torch.testing.assert_close(srgb_to_linear(y[:4]), x[:4], atol=1e-5, rtol=0)
    g = to_guidance(torch.full((2, 4, 5, 3), 3.0), "srgb", clamp=True)
    assert g.shape == (2, 3, 4, 5)
    torch.testing.assert_close(g, torch.ones_like(g))
    assert math.isclose(float(to_guidance(torch.full((1, 1, 1, 3), 0.5), "srgb")[0, 0, 0, 0]), 0.735357, abs_tol=1e-4)
    # the paper's model input: linear radiance, unclamped
    torch.testing.assert_close(to_guidance(torch.full((2, 4, 5, 3), 3.0)), torch.full((2, 3, 4, 5), 3.0))


def test_backward_is_deterministic(uv_sphere):
    """Identical steps give bit-identical gradients (a resumed run must match an uninterrupted one)."""
    r = Renderer(uv_sphere, EnvLight.default(), RenderConfig(supersample=2))
    cams = orbit_cameras([0.0, 100.0, 220.0], [10.0, 40.0, -20.0], 3.0)
    gb = r.rasterize(cams, 24)
    grads = []
    for _ in range(3):
        torch.manual_seed(0)
        maps = _maps(64)
        maps.kd.uniform_()
        for t in maps.tensors().values():
            t.requires_grad_()
        r.render(maps, cams, 24, gbuffer=gb, light_rotation_deg=torch.tensor([10.0, 50.0, 90.0])).rgb.square().sum().backward()
        grads.append(torch.cat([t.grad.reshape(-1) for t in maps.tensors().values()]))
    assert torch.equal(grads[0], grads[1]) and torch.equal(grads[0], grads[2])


@pytest.mark.parametrize("kd,metallic", [((1.0, 0.5, 0.0), 1.0), ((0.0, 0.0, 0.0), 0.0)],
                         ids=["coloured_metal", "black_dielectric"])
def test_furnace_specular_is_f0_a_plus_b(uv_sphere, furnace, kd, metallic):
    """Uniform sky L: specular radiance = L·(F0·A + B) per channel, F0 = kd for a metal and 0.04
    for a dielectric (diffuse kd = 0 here), A and B from an independent Monte Carlo (visible-normal
    sampling) — a coloured F0 and the dielectric's 4 % are what white metal cannot see."""
    from test_light import _vndf_albedo

    r = Renderer(uv_sphere, furnace, RenderConfig(supersample=1))
    cams = orbit_cameras(30.0, 20.0, 3.5)
    gb = r.rasterize(cams, 32)
    maps = _maps(kd=0.0, metallic=metallic, roughness=0.5)
    maps.kd[:] = torch.tensor(kd)
    out = r.render(maps, cams, 32, gbuffer=gb)
    g = gb.cache["geom"]
    nv = (g["n"] * g["v"]).sum(-1).clamp(0, 1)
    rgb = out.rgb.reshape(-1, 3)[g["idx"]]
    order = torch.argsort(nv)
    picks = order[torch.linspace(0, len(order) - 1, 8).long()]
    picks = picks[nv[picks] > 0.1]
    gen = torch.Generator().manual_seed(11)
    f0 = torch.tensor(kd, dtype=torch.float64) if metallic else torch.full((3,), 0.04, dtype=torch.float64)
    for i in picks:
        a, b = _vndf_albedo(float(nv[i]), 0.5, 100_000, gen)
        expected = 1.5 * (f0 * a + b)
        err = (rgb[i].double() - expected).abs().max().item()
        assert err < 0.01 * 1.5, (float(nv[i]), rgb[i].tolist(), expected.tolist())


def test_mirrored_uvs_keep_the_bitangent_up():
    """A sphere whose u runs the other way (u' = 1 − u, tangent −t, handedness w = −1): the map's
    +Y is still +v (world up at the front), so a normal tilted to +y brightens under light from +Y.
    Ignoring w would turn the bitangent down and darken it."""
    from conftest import make_uv_sphere

    mesh = make_uv_sphere()
    mesh.uvs[:, 0] = 1.0 - mesh.uvs[:, 0]
    mesh.tangents[:, :3] *= -1.0
    mesh.tangents[:, 3] = -1.0
    r = Renderer(mesh, _one_sided_light(1), RenderConfig(supersample=1))
    cams = orbit_cameras(0.0, 0.0, 3.5)
    gb = r.rasterize(cams, 24)

    def centre(ny):
        maps = _maps(16, kd=0.8, metallic=0.0, roughness=0.5)
        n = torch.tensor([0.0, ny, 1.0])
        maps.normal[:] = n / n.norm()
        return float(r.render(maps, cams, 24, gbuffer=gb, specular=False).rgb[0, 10:14, 10:14, 0].mean())

    flat, toward, away = centre(0.0), centre(0.5), centre(-0.5)
    assert toward > flat * 1.2 and away < flat * 0.8, (toward, flat, away)
