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

import numpy as np
import torch

from castex.config import config_from_yaml
from castex.mesh import MeshData
import castex.recovery
from castex.recovery import score_recovery
from castex.render.light import EnvLight
from castex.stages.texturing import reference_maps
from castex.textures import PBRMaps

from cli_helpers import castex_cli

# view PSNR in dB on the 20 protocol views, measured by this test on the 2-core AMD EPYC CPU dev machine
# (deterministic): stage I 42.93 @64 / 30.62 @256 (train light), 30.37 @256 relit; stage II 37.22 @256 train
# light, 36.80 @256 relit; asserted 3 dB under each (relit stage II also ≥ 30, the bar).
MEASURED = {"stage_1@64": 42.9, "stage_2@256": 37.2, "stage_2@256 relit": 36.8}
SETTINGS = ["--preset", "bake", "--texture-size", "512", "--uv", "keep",
            "--set", "stage_1.steps=80", "--set", "stage_2.steps=30",
            "--set", "export.turntable=false"]


CAMERA_FIELDS = ("world_to_cam", "fov_deg", "eye", "azimuth_deg", "elevation_deg")


def _visible_texels_once(monkeypatch):
    """score_recovery's visible texels depend on the mesh, the views, the light, the resolution and the map
    size, not on the maps scored: stage I and stage II at one light and resolution get the same mask. Compute
    each once (same inputs, same deterministic CPU code: bit-identical scores), not once per scored maps;
    the mask costs a 2·resolution render with its backward of all 20 views."""
    real, done = castex.recovery.visible_texels, []

    def same_light(a, b) -> bool:
        return (a.scale == b.scale and torch.equal(a.irradiance, b.irradiance) and torch.equal(a.dfg, b.dfg)
                and len(a.specular) == len(b.specular) and all(map(torch.equal, a.specular, b.specular)))

    def same_views(a, b) -> bool:
        ta = [a.light_rotation_deg, a.background, *(getattr(a.cameras, f) for f in CAMERA_FIELDS)]
        tb = [b.light_rotation_deg, b.background, *(getattr(b.cameras, f) for f in CAMERA_FIELDS)]
        return all(x.shape == y.shape and torch.equal(x, y) for x, y in zip(ta, tb))

    def same_mesh(a, b) -> bool:
        return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("positions", "faces", "uvs", "normals"))

    def once(renderer, views, resolution, size):
        for (r, n, light, v, cfg, mesh), seen in done:
            if ((r, n) == (resolution, size) and cfg == renderer.cfg and same_light(light, renderer.light)
                    and same_views(v, views) and same_mesh(mesh, renderer.mesh)):
                return seen
        seen = real(renderer, views, resolution, size)
        done.append(((resolution, size, renderer.light, views, renderer.cfg, renderer.mesh), seen))
        return seen

    monkeypatch.setattr(castex.recovery, "visible_texels", once)


def test_bake_recovers_spots_texture_on_protocol_views_relit(spot_obj, sky_hdr, tmp_path, monkeypatch):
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
    _visible_texels_once(monkeypatch)
    scores = {
        "stage_1@64": score_recovery(mesh, light, cfg.render, stage_1, reference, 64),
        "stage_1@256": score_recovery(mesh, light, cfg.render, stage_1, reference, 256),
        "stage_2@256": score_recovery(mesh, light, cfg.render, stage_2, reference, 256),
        "stage_1@256 relit": score_recovery(mesh, relight, cfg.render, stage_1, reference, 256),
        "stage_2@256 relit": score_recovery(mesh, relight, cfg.render, stage_2, reference, 256),
    }
    print(json.dumps({k: v.as_dict() for k, v in scores.items()}))
    s1, s2 = scores["stage_1@256 relit"], scores["stage_2@256 relit"]
    assert scores["stage_1@64"].view_psnr >= MEASURED["stage_1@64"] - 3.0, scores
    assert scores["stage_2@256"].view_psnr >= MEASURED["stage_2@256"] - 3.0, scores
    assert s2.view_psnr >= max(30.0, MEASURED["stage_2@256 relit"] - 3.0), scores
    assert s2.view_psnr > s1.view_psnr + 3.4, scores  # stage II adds the detail 64² cannot hold (measured +6.4)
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
