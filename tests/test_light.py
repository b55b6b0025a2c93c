"""Environment light: lat-long convention, DFG table vs Monte Carlo, prefiltering, I/O."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from castex.errors import InputError
from castex.render.light import EnvLight, read_envmap
from castex.render.splitsum import (
    compute_irradiance,
    dfg_table,
    dir_to_uv,
    latlong_dirs,
    latlong_pyramid,
    lookup_dfg,
    mip_roughness,
    prefilter_specular,
    prefilter_specular_exact,
    roughness_to_level,
    sample_latlong,
    smith_g1,
    uv_to_dir,
)


def test_latlong_convention_round_trip():
    d = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    uv = dir_to_uv(d)
    assert uv[0, 1] < 1e-3  # +Y is the top row
    np.testing.assert_allclose(uv[1:].numpy(), [[0.5, 0.5], [0.0, 0.5], [0.25, 0.5]], atol=1e-6)
    rnd = torch.nn.functional.normalize(torch.randn(100, 3, dtype=torch.float64), dim=-1)
    torch.testing.assert_close(uv_to_dir(dir_to_uv(rnd)), rnd)


def _vndf_albedo(n_dot_v: float, rough: float, n: int, gen: torch.Generator) -> tuple[float, float]:
    """Independent Monte Carlo of (A, B) by visible-normal sampling (Heitz 2018), pseudo-random.

    With separable Smith, f·cos/pdf = F · G1(l); A takes 1 − Fc, B takes Fc.
    """
    a = max(rough * rough, 1e-4)
    v = torch.tensor([math.sqrt(1 - n_dot_v ** 2), 0.0, n_dot_v], dtype=torch.float64)
    vh = torch.nn.functional.normalize(torch.tensor([a * v[0], a * v[1], v[2]]), dim=0)
    t1 = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64) if vh[0] ** 2 + vh[1] ** 2 < 1e-12 else \
        torch.nn.functional.normalize(torch.tensor([-vh[1], vh[0], 0.0], dtype=torch.float64), dim=0)
    t2 = torch.linalg.cross(vh, t1)
    u1, u2 = torch.rand(n, generator=gen, dtype=torch.float64), torch.rand(n, generator=gen, dtype=torch.float64)
    r, phi = torch.sqrt(u1), 2 * math.pi * u2
    p1, p2 = r * torch.cos(phi), r * torch.sin(phi)
    s = 0.5 * (1 + vh[2])
    p2 = (1 - s) * torch.sqrt(1 - p1 * p1) + s * p2
    nh = p1[:, None] * t1 + p2[:, None] * t2 + torch.sqrt((1 - p1 * p1 - p2 * p2).clamp_min(0))[:, None] * vh
    m = torch.nn.functional.normalize(torch.stack([a * nh[:, 0], a * nh[:, 1], nh[:, 2].clamp_min(0)], -1), dim=-1)
    vm = (v * m).sum(-1)
    lz = 2 * vm * m[:, 2] - v[2]
    g1l = torch.where(lz > 0, smith_g1(lz.clamp_min(1e-9), torch.tensor(a, dtype=torch.float64)), torch.zeros_like(lz))
    fc = (1 - vm.clamp(0, 1)) ** 5
    return float(((1 - fc) * g1l).mean()), float((fc * g1l).mean())


def test_dfg_table_matches_independent_monte_carlo():
    gen = torch.Generator().manual_seed(1234)
    pairs = torch.rand(24, 2, generator=gen, dtype=torch.float64)
    nv = 0.05 + 0.95 * pairs[:, 0]
    rough = 0.05 + 0.95 * pairs[:, 1]
    table = dfg_table()
    ours = lookup_dfg(table, nv.float(), rough.float())
    errors = []
    for i in range(len(nv)):
        a, b = _vndf_albedo(float(nv[i]), float(rough[i]), 200_000, gen)
        errors.append(max(abs(a - float(ours[i, 0])), abs(b - float(ours[i, 1]))))
    print(f"DFG vs Monte Carlo: max |error| {max(errors):.4f} over {len(errors)} pairs")
    assert max(errors) < 0.01


def test_dfg_limits():
    table = dfg_table()
    ab = lookup_dfg(table, torch.tensor([0.999, 0.5]), torch.tensor([0.01, 0.01]))
    # a mirror at any angle reflects everything when F0 = 1: A + B = 1, and B = Schlick's (1 − n·v)^5 share
    torch.testing.assert_close(ab.sum(-1), torch.ones(2), atol=0.01, rtol=0)
    assert abs(float(ab[1, 1]) - 0.5 ** 5) < 0.01


def test_uniform_sky_prefilters_to_itself():
    light = EnvLight.uniform(0.7)
    d = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    torch.testing.assert_close(light.diffuse(d), torch.full((50, 3), 0.7), atol=1e-4, rtol=0)
    for r in (0.0, 0.3, 0.7, 1.0):
        torch.testing.assert_close(light.specular_radiance(d, torch.full((50,), r)), torch.full((50, 3), 0.7),
                                   atol=1e-4, rtol=0)


def test_irradiance_of_a_linear_sky_is_closed_form():
    # L(d) = 1 + a·d  ⇒  (1/π) ∫ L max(n·l, 0) dl = 1 + (2/3) a·n
    a = torch.tensor([0.3, 0.5, -0.2], dtype=torch.float64)
    img = (1 + latlong_dirs(64, 128) @ a)[..., None].expand(64, 128, 3).float()
    irr = compute_irradiance(img)
    n = latlong_dirs(*irr.shape[:2]).float()
    expected = 1 + (2.0 / 3.0) * (n @ a.float())
    err = (irr[..., 0] - expected).abs().max()
    assert err < 0.01, err


def test_specular_prefilter_matches_dense_convolution():
    """Filtered importance sampling vs a brute-force quadrature of the same GGX lobe (N = V = R)."""
    gen = torch.Generator().manual_seed(0)
    src = torch.rand(16, 32, 3, generator=gen)
    src = torch.nn.functional.interpolate(src.permute(2, 0, 1)[None], size=(64, 128), mode="bilinear")[0].permute(1, 2, 0)
    rough = 0.5
    ours = prefilter_specular(latlong_pyramid(src), rough, (8, 16), samples=1024)
    ldirs = latlong_dirs(64, 128).reshape(-1, 3)
    row_sa = (torch.cos(torch.arange(64) * math.pi / 64) - torch.cos(torch.arange(1, 65) * math.pi / 64)) * 2 * math.pi / 128
    sa = row_sa[:, None].expand(64, 128).reshape(-1).double()
    ndirs = latlong_dirs(8, 16).reshape(-1, 3)
    alpha = rough ** 2
    h = torch.nn.functional.normalize(ndirs[:, None] + ldirs[None], dim=-1)
    nh = (ndirs[:, None] * h).sum(-1)
    nl = (ndirs @ ldirs.T).clamp_min(0)
    d = alpha ** 2 / (math.pi * (nh ** 2 * (alpha ** 2 - 1) + 1) ** 2)
    wgt = d * nl * sa / (4 * nh.clamp_min(1e-6))  # pdf_l = D·(n·h)/(4 v·h) with v = n, Jacobian of h → l
    dense = (wgt @ src.reshape(-1, 3).double()) / wgt.sum(-1, keepdim=True)
    err = (ours.reshape(-1, 3).double() - dense).abs().max() / dense.abs().max()
    assert err < 0.03, err


def _dense_ggx_prefilter(src: torch.Tensor, ndirs: torch.Tensor, rough: float) -> torch.Tensor:
    """Brute force, written independently of castex: Σ L(l) D(h) max(n·l, 0) dω / Σ D max(n·l, 0) dω
    over every texel of ``src`` (v = n, so the pdf of l is D/4 and the normalisation cancels it)."""
    h, w = src.shape[:2]
    theta = (torch.arange(h, dtype=torch.float64) + 0.5) * math.pi / h
    phi = (torch.arange(w, dtype=torch.float64) + 0.5) * 2 * math.pi / w
    t, p = torch.meshgrid(theta, phi, indexing="ij")
    ldirs = torch.stack([torch.sin(t) * torch.sin(p), torch.cos(t), -torch.sin(t) * torch.cos(p)], -1).reshape(-1, 3)
    row_sa = (torch.cos(theta - math.pi / (2 * h)) - torch.cos(theta + math.pi / (2 * h))) * 2 * math.pi / w
    sa = row_sa[:, None].expand(h, w).reshape(-1)
    a2 = rough ** 4
    hv = torch.nn.functional.normalize(ndirs.double()[:, None] + ldirs[None], dim=-1)
    nh = (ndirs.double()[:, None] * hv).sum(-1)
    d = a2 / (math.pi * (nh ** 2 * (a2 - 1) + 1) ** 2)
    wgt = d * (ndirs.double() @ ldirs.T).clamp_min(0) * sa
    return (wgt @ src.reshape(-1, 3).double()) / wgt.sum(-1, keepdim=True)


@pytest.mark.parametrize("rough", [0.3, 0.6])
def test_exact_prefilter_sees_a_tiny_bright_lamp(rough):
    """Issue #23: a dim sky with one very bright texel (the studio HDRI's lamps). The exact
    quadrature matches brute force to 1e-3 of the peak; filtered importance sampling with the
    same 1024 samples per texel was off by ~25 % per direction on the real studio HDRI."""
    src = torch.full((64, 128, 3), 0.2)
    src[20, 37] = torch.tensor([800.0, 600.0, 400.0])
    src[41, 90:92] = 300.0
    ours = prefilter_specular_exact(latlong_pyramid(src), rough, (16, 32))
    assert ours is not None
    dense = _dense_ggx_prefilter(src, latlong_dirs(16, 32).reshape(-1, 3), rough)
    err = (ours.reshape(-1, 3).double() - dense).abs().max() / dense.abs().max()
    assert err < 1e-3, err


def test_rough_lookup_reads_the_exact_lobe():
    """A rough lookup (0.6) no longer blends the 0.5 and 1.0 levels (``tail_levels``): the light's
    specular_radiance at roughness 0.6 is the brute-force prefilter at 0.6 within 5 % of the peak
    (measured 3.9 %; the old layout, ``num_levels=6, tail_levels=1``, is off by 36 % here)."""
    src = torch.full((64, 128, 3), 0.2)
    src[20, 37] = 900.0
    light = EnvLight.from_latlong(src, base_height=32)
    assert light.meta["spec_roughness"][-4:] == pytest.approx([0.625, 0.75, 0.875, 1.0])
    d = torch.nn.functional.normalize(torch.randn(200, 3, generator=torch.Generator().manual_seed(1)), dim=-1)
    dense = _dense_ggx_prefilter(src, d, 0.6)
    got = light.specular_radiance(d, torch.full((200,), 0.6)).double()
    err = (got - dense).abs().max() / dense.abs().max()
    assert err < 0.05, err


def test_mip_roughness_mapping():
    rough = mip_roughness(6)
    np.testing.assert_allclose(rough, [0.08, 0.185, 0.29, 0.395, 0.5, 1.0], atol=1e-9)
    levels = roughness_to_level(torch.tensor(rough + [0.0, 0.75]), 6)
    np.testing.assert_allclose(levels.numpy(), [0, 1, 2, 3, 4, 5, 0, 4.5], atol=1e-5)


def test_light_rotation_turns_the_environment():
    img = torch.zeros(32, 64, 3)
    img[12:20, 30:34] = 10.0  # a bright patch at u ≈ 0.5, i.e. toward +Z
    light = EnvLight.from_latlong(img, base_height=32, samples=64)
    from castex.render.shading import rotate_y

    d = torch.tensor([[0.0, 0.0, 1.0]])
    assert float(light.radiance(d)[0, 0]) > 1.0
    # rotating the light by +90° about +Y moves what was at +Z to +X
    ang = torch.tensor([math.radians(90.0)])
    turned = rotate_y(torch.tensor([[1.0, 0.0, 0.0]]), torch.cos(ang), -torch.sin(ang))
    torch.testing.assert_close(turned, d, atol=1e-6, rtol=0)


def test_save_load_round_trip(tmp_path):
    light = EnvLight.uniform(2.0).with_scale(1.5)
    path = light.save(tmp_path / "light.pt")
    back = EnvLight.load(path)
    assert back.scale == 1.5 and len(back.specular) == len(light.specular)
    torch.testing.assert_close(back.irradiance, light.irradiance)
    torch.testing.assert_close(back.dfg, light.dfg)
    (tmp_path / "junk.pt").write_bytes(b"not a light")
    with pytest.raises(InputError, match="light file"):
        EnvLight.load(tmp_path / "junk.pt")


def test_read_envmap_real_file_and_errors(sky_hdr, tmp_path):
    img = read_envmap(sky_hdr)
    assert img.shape == (512, 1024, 3) and img.dtype == np.float32 and img.min() >= 0
    with pytest.raises(InputError, match="not found"):
        read_envmap(tmp_path / "missing.hdr")
    (tmp_path / "bad.hdr").write_bytes(b"garbage")
    with pytest.raises(InputError):
        read_envmap(tmp_path / "bad.hdr")
    import OpenImageIO as oiio

    square = tmp_path / "square.exr"
    out = oiio.ImageOutput.create(str(square))
    out.open(str(square), oiio.ImageSpec(16, 16, 3, oiio.FLOAT))
    out.write_image(np.ones((16, 16, 3), np.float32))
    out.close()
    with pytest.raises(InputError, match="2:1"):
        read_envmap(square)


def test_default_light_is_usable():
    light = EnvLight.default()
    d = torch.nn.functional.normalize(torch.randn(20, 3), dim=-1)
    assert torch.isfinite(light.diffuse(d)).all() and light.diffuse(d).min() > 0
    # a bilinear lookup of an image at texel centres reproduces the texel (lat-long sampler sanity)
    src = torch.rand(8, 16, 3, dtype=torch.float64)
    torch.testing.assert_close(sample_latlong(src, latlong_dirs(8, 16).reshape(-1, 3)), src.reshape(-1, 3))


def test_prepare_light_stage(tmp_path, sky_hdr):
    from castex.config import RenderConfig
    from castex.io import read_json
    from castex.stages import prepare_light

    out = prepare_light.run(None, RenderConfig(envmap="builtin:studio", envmap_scale=2.0), tmp_path)
    report = read_json(out["report"])
    assert report["source"] == "builtin:studio" and report["scale"] == 2.0
    light = EnvLight.load(out["light"])
    assert light.scale == 2.0 and len(light.specular) == len(report["specular_levels"])
    hdr = sky_hdr
    out2 = prepare_light.run(hdr, RenderConfig(), tmp_path / "b")
    assert read_json(out2["report"])["inputs"]["envmap"]["path"] == str(hdr)
    with pytest.raises(InputError):
        prepare_light.run(tmp_path / "nope.exr", RenderConfig(), tmp_path / "c")
    assert not (tmp_path / "c" / "light" / "light.json").exists()
    assert read_json(out["report"])["specular_levels"][0] == [128, 256, 3]  # default prefilter_base_res 64


def test_prefilter_base_res_sets_the_chain_like_envlight(tmp_path):
    """render.prefilter_base_res is cube-face pixels: lat-long base 2·res × 4·res, halving per level but
    never coarser than a quarter lobe halfwidth per texel (up to the base), 16 rows at least: at res 32
    the roughness 0.08 … 0.5 levels all need the base, 0.625/0.75 need 32 rows, 0.875/1.0 16."""
    from castex.config import RenderConfig
    from castex.io import read_json
    from castex.stages import prepare_light

    out = prepare_light.run(None, RenderConfig(envmap="builtin:studio", prefilter_base_res=32), tmp_path)
    report = read_json(out["report"])
    assert [lv[:2] for lv in report["specular_levels"]] == [[64, 128]] * 5 + [[32, 64]] * 2 + [[16, 32]] * 2
    assert report["config"]["prefilter_base_res"] == 32


def test_paper_light_clip_is_the_public_loaders_8bit_read_before_scale_and_prefilter(tmp_path, monkeypatch):
    """render.envmap_clip_8bit (issue #23): the public code's imageio read returns uint8, so a sun of
    50.0 comes back as 1.0 before the ×2. Known answers: round(255·clip(x, 0, 1))/255 per value; a
    uniform sky of 50 then has irradiance/π 1.0 × scale 2 = 2.0 (100 without the clip), and the
    setting is in the stage's declared config (cache key) and report. (The prefilter is made small
    here: the default 128-row chain costs minutes on the shared CPU and is covered above.)"""
    from castex.config import RenderConfig
    from castex.images import write_image
    from castex.io import read_json
    from castex.render.light import clip_to_8bit
    from castex.stages import dag, prepare_light

    x = np.array([[[-1.0, 0.0, 0.25], [0.2, 1.0, 50.0]]], dtype=np.float32)
    assert np.array_equal(clip_to_8bit(x), np.array([[[0, 0, 64], [51, 255, 255]]], dtype=np.float32) / 255.0)
    hdr = write_image(tmp_path / "sun.exr", np.full((16, 32, 3), 50.0, dtype=np.float32))
    real = EnvLight.from_file.__func__
    small = dict(base_height=16, num_levels=2, samples=16, cache=False)
    monkeypatch.setattr(prepare_light.EnvLight, "from_file", classmethod(lambda cls, *a, **k: real(cls, *a, **{**k, **small})))
    means = {}
    for clip in (False, True):
        out = prepare_light.run(hdr, RenderConfig(envmap_scale=2.0, envmap_clip_8bit=clip), tmp_path / str(clip))
        light, report = EnvLight.load(out["light"]), read_json(out["report"])
        means[clip] = float(light.irradiance.mean()) * light.scale
        assert report["clip_8bit"] is clip and report["config"]["envmap_clip_8bit"] is clip, report
    assert means[True] == pytest.approx(2.0, rel=1e-3) and means[False] == pytest.approx(100.0, rel=1e-3), means
    assert "render.envmap_clip_8bit" in dag.STAGES["prepare_light"].config
