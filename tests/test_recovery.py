"""Known answer, end to end (issues #5, #14): bake spot's own albedo through the real CLI.

`reference` guidance is the closed-form diffusion model of renders of spot with
its own texture (roughness 0.5 / metallic 0 fixed and known), so SDS is a
multi-view photometric fit whose answer is that texture. Starting from gray maps,
stage I (64²) then stage II (256²) fit it under the mud-road HDRI. Scored on the
paper protocol's 20 evaluation views, under the training light and *relit* under a
different light (castex's procedural studio ×1): a material relights, an albedo with
baked-in light does not. Thresholds: measured values in the test docstring.
"""

from __future__ import annotations

import json

from castex.config import config_from_yaml
from castex.mesh import MeshData
from castex.recovery import score_recoveries, score_recovery, score_recovery_grid
from castex.render.light import EnvLight
from castex.stages.texturing import reference_maps
from castex.textures import PBRMaps

from cli_helpers import castex_cli

# view PSNR in dB on the 20 protocol views, measured by this test on the 2-core AMD EPYC CPU dev machine
# (deterministic, 2026-12-24, stage II 20 steps): stage I 43.32 @64 / 30.41 @256 (train light), 30.16 @256 relit;
# stage II 37.39 @256 train light, 36.97 @256 relit; asserted 3 dB under each (relit stage II also ≥ 30, the
# issue's bar). Stage II's 256² steps (4 views each) are most of the run: 20 of them (30 before: stage II 37.96 /
# 37.55; stage I's scores are the same). The contact sheet and the qa stage are not what this test checks (the
# maps are, and the exported asset's presence): off, as the turntable.
MEASURED = {"stage_1@64": 43.3, "stage_2@256": 37.4, "stage_2@256 relit": 37.0}
SETTINGS = ["--preset", "bake", "--texture-size", "512", "--uv", "keep",
            "--set", "stage_1.steps=80", "--set", "stage_2.steps=20",
            "--set", "export.turntable=false", "--set", "export.contact_sheet=false", "--set", "qa.enabled=false"]


def test_bake_recovers_spots_texture_on_protocol_views_relit(spot_obj, sky_hdr, tmp_path):
    """Measured (2-core AMD EPYC CPU, seed 0): see MEASURED; asserted ~3 dB below each, the
    issue's bars (relit stage II ≥ 30 dB, stage II > stage I) included."""
    out = tmp_path / "bake"
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(out), *SETTINGS, "--envmap", str(sky_hdr))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (out / "asset.glb").is_file()

    cfg = config_from_yaml(out / "config.yaml")
    assert cfg.render.envmap == str(sky_hdr.resolve())
    mesh = MeshData.load(out / "mesh" / "uv.npz")
    light = EnvLight.load(out / "light" / "light.pt")
    relight = EnvLight.default(scale=1.0)
    g = cfg.stage_1.guidance
    reference = reference_maps(mesh, 512, g.reference_roughness, g.reference_metallic, spot_obj)
    stage_1 = PBRMaps.load(out / "stage_1" / "maps.pt")
    stage_2 = PBRMaps.load(out / "stage_2" / "maps.pt")
    # stage I and II share each light's reference renders, both lights the visible texels (score_recovery_grid)
    lit, relit = score_recovery_grid(mesh, [light, relight], cfg.render, [(stage_1, reference), (stage_2, reference)],
                                     256)
    scores = {
        "stage_1@64": score_recovery(mesh, light, cfg.render, stage_1, reference, 64),
        "stage_1@256": lit[0], "stage_2@256": lit[1], "stage_1@256 relit": relit[0], "stage_2@256 relit": relit[1],
    }
    print(json.dumps({k: v.as_dict() for k, v in scores.items()}))
    s1, s2 = scores["stage_1@256 relit"], scores["stage_2@256 relit"]
    assert scores["stage_1@64"].view_psnr >= MEASURED["stage_1@64"] - 3.0, scores
    assert scores["stage_2@256"].view_psnr >= MEASURED["stage_2@256"] - 3.0, scores
    assert s2.view_psnr >= max(30.0, MEASURED["stage_2@256 relit"] - 3.0), scores
    assert s2.view_psnr > s1.view_psnr + 3.8, scores  # stage II adds the detail 64² cannot hold (measured +6.81)
    assert s2.visible_texture_psnr > s1.visible_texture_psnr, scores


def test_protocol_views_and_visible_texels(uv_sphere):
    """The 20 protocol views look from elevations 0°/30°/60°: on a UV sphere (row 0 = north pole)
    the top texel rows are all seen, the bottom ones hardly (measured 100 % / 6.25 %, 88.3 % overall)."""

    from castex.config import RenderConfig
    from castex.recovery import protocol_views, visible_texels
    from castex.render import Renderer

    views = protocol_views()
    assert len(views.cameras) == 20 and set(views.cameras.elevation_deg.tolist()) == {0.0, 30.0, 60.0}
    renderer = Renderer(uv_sphere, EnvLight.default(), RenderConfig(device="cpu", supersample=1), "cpu")
    seen = visible_texels(renderer, views, 64, 64)
    assert seen[:8].all() and seen[-8:].float().mean() < 0.1
    assert 0.85 < float(seen.float().mean()) < 0.92


def test_scoring_several_maps_at_once_equals_scoring_each(uv_sphere):
    """score_recoveries shares the reference's renders and the visible texels, score_recovery_grid also the
    renders of a maps object scored against several references and the visible texels under several lights:
    each score must be exactly what score_recovery gives for that light, maps and reference alone."""
    import dataclasses

    import torch

    from castex.config import RenderConfig
    from conftest import make_test_maps

    rcfg = RenderConfig(device="cpu", supersample=1, stage_1_mode="direct", lod_bias=0.0)
    light = EnvLight.default()
    ref = make_test_maps(32)
    g = torch.Generator().manual_seed(1)
    maps = [dataclasses.replace(ref, kd=(ref.kd + 0.1 * torch.rand(ref.kd.shape, generator=g)).clamp(0, 1)),
            dataclasses.replace(ref, kd=ref.kd * 0.7, roughness=ref.roughness * 0.5)]
    together = score_recoveries(uv_sphere, light, rcfg, maps, ref, 64)
    alone = [score_recovery(uv_sphere, light, rcfg, m, ref, 64) for m in maps]
    assert together == alone
    assert together[0].view_psnr > together[1].view_psnr  # two different maps, not one score twice (28.6 / 21.8 dB)

    # a white uniform light (no studio lobes) and one maps scored against two references: one grid, each cell
    # exactly as if alone (32²: what is shared, not the size, is checked; 28.7 / 29.4 dB under the two lights)
    lights = [light, EnvLight.uniform(0.8)]
    pairs = [(maps[0], ref), (maps[0], maps[1])]
    grid = score_recovery_grid(uv_sphere, lights, rcfg, pairs, 32)
    assert grid == [[score_recovery(uv_sphere, lt, rcfg, m, r, 32) for m, r in pairs] for lt in lights]
    assert grid[0][0].view_psnr != grid[1][0].view_psnr  # the lights differ
