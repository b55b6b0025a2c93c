"""Cameras: look-at frames, orbit convention, training sampler, the 20 evaluation views."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from castex.camera import EVAL_VIEWS_JSON, Cameras, eval_cameras, look_at, orbit_cameras, sample_training_cameras
from castex.config import RenderConfig
from castex.errors import InputError
from castex.render.gbuffer import pixel_rays


def _project(cams: Cameras, p: torch.Tensor) -> torch.Tensor:
    """World points [3] → camera space [B, 3]."""
    homo = torch.cat([p, torch.ones(1)]).to(cams.world_to_cam.dtype)
    return (cams.world_to_cam @ homo)[:, :3]


def test_orbit_azimuth_zero_is_front_and_ninety_is_plus_x():
    cams = orbit_cameras([0.0, 90.0, 180.0], 0.0, 3.0)
    np.testing.assert_allclose(cams.eye.numpy(), [[0, 0, 3], [3, 0, 0], [0, 0, -3]], atol=1e-5)
    # the target sits on the optical axis at distance r, in front (−Z)
    np.testing.assert_allclose(_project(cams, torch.zeros(3)).numpy(), [[0, 0, -3]] * 3, atol=1e-5)


def test_look_at_is_rigid_with_up_up_and_right_right():
    cams = orbit_cameras([0.0, 37.0, 250.0], [20.0, -45.0, 89.9], 4.4)
    rot = cams.world_to_cam[:, :3, :3].double()
    np.testing.assert_allclose((rot @ rot.transpose(1, 2)).numpy(), np.eye(3)[None].repeat(3, 0), atol=1e-6)
    np.testing.assert_allclose(torch.linalg.det(rot).numpy(), 1.0, atol=1e-6)
    front = orbit_cameras(0.0, 0.0, 3.0)
    up_pt = _project(front, torch.tensor([0.0, 1.0, 0.0]))[0]
    right_pt = _project(front, torch.tensor([1.0, 0.0, 0.0]))[0]
    assert up_pt[1] > 0.99 and right_pt[0] > 0.99  # world +Y is image-up, +X is image-right from the front


def test_elevation_positive_is_above_and_straight_down_is_defined():
    cams = orbit_cameras(0.0, [30.0, 90.0, -90.0], 2.0)
    assert cams.eye[0, 1] > 0.9
    assert torch.isfinite(cams.world_to_cam).all()
    np.testing.assert_allclose(_project(cams, torch.zeros(3)).numpy(), [[0, 0, -2]] * 3, atol=1e-5)


def test_pixel_rays_centre_and_fov_edge():
    cams = orbit_cameras(0.0, 0.0, 3.0, fov_deg=60.0)
    _, d = pixel_rays(cams, 2, 2)  # pixel centres at ±0.5 of the half-extent
    half = math.tan(math.radians(30.0)) * 0.5
    np.testing.assert_allclose(d[0, 0, 0].numpy(), [-half, half, -1.0], atol=1e-9)  # top-left: left & up, looking −Z
    np.testing.assert_allclose(d[0, 1, 1].numpy(), [half, -half, -1.0], atol=1e-9)


def test_training_sampler_ranges_and_reproducibility():
    cfg = RenderConfig()
    a = sample_training_cameras(2000, cfg, torch.Generator().manual_seed(3))
    b = sample_training_cameras(2000, cfg, torch.Generator().manual_seed(3))
    assert torch.equal(a.world_to_cam, b.world_to_cam) and len(a) == 2000
    r = a.eye.double().norm(dim=-1)
    assert r.min() >= 4.4 * 0.5 - 1e-4 and r.max() <= 4.4 * 1.5 + 1e-4
    assert a.elevation_deg.min() >= -60 and a.elevation_deg.max() <= 60 and a.elevation_deg.std() > 30
    assert a.azimuth_deg.min() >= 0 and a.azimuth_deg.max() <= 360
    np.testing.assert_allclose(torch.rad2deg(torch.asin(a.eye[:, 1].double() / r)).numpy(),
                               a.elevation_deg.numpy(), atol=1e-3)
    assert torch.all(a.fov_deg == 30.0)


def test_eval_cameras_match_blender_positions_after_axis_change():
    cams = eval_cameras(extent=2.0)
    data = json.loads(EVAL_VIEWS_JSON.read_text())
    assert len(cams) == 20
    blender = np.array([v["camera_location_xyz_blender_zup"] for v in data["views"]])
    # Blender Z-up (x, y, z) is glTF Y-up (x, z, −y); distance 1.4 per unit extent, scaled to extent 2
    expected = np.stack([blender[:, 0], blender[:, 2], -blender[:, 1]], 1) * 2.0
    np.testing.assert_allclose(cams.eye.numpy(), expected, atol=1e-4)
    np.testing.assert_allclose(cams.fov_deg.numpy(), 49.1343, atol=1e-3)
    assert sorted(set(cams.elevation_deg.tolist())) == [0.0, 30.0, 60.0]


def test_eval_cameras_bad_file(tmp_path):
    bad = tmp_path / "v.json"
    bad.write_text("{}")
    with pytest.raises(InputError, match="viewpoint"):
        eval_cameras(path=bad)


def test_cameras_indexing_and_to():
    cams = orbit_cameras([0.0, 90.0, 180.0], 10.0, 3.0)
    one = cams[1]
    assert len(one) == 1 and torch.equal(one.eye, cams.eye[1:2])
    assert len(cams[-1]) == 1 and torch.equal(cams[-1].eye, cams.eye[2:])
    assert len(cams[torch.tensor([0, 2])]) == 2
    assert cams.to("cpu").world_to_cam.device.type == "cpu"
    both = Cameras.cat([cams[0], cams[2]])
    assert torch.equal(both.eye, cams.eye[[0, 2]])
    w2c = look_at(torch.tensor([[0.0, 5.0, 0.0]]), torch.zeros(1, 3))
    assert torch.isfinite(w2c).all()


def test_training_sampler_known_answer_on_asymmetric_ranges():
    """One-sided ranges make sign mistakes visible (a symmetric ±60° range hides an elevation sign
    flip), and the three draws must be independent: each angle from its own random number."""
    cfg = RenderConfig(elevation_deg=(10.0, 50.0), azimuth_deg=(20.0, 100.0), radius_scale=(1.0, 1.0))
    cams = sample_training_cameras(3000, cfg, torch.Generator().manual_seed(5))
    eye = cams.eye.double()
    assert (eye[:, 1] > 0).all(), "elevation 10..50 puts every camera above the object"
    az = torch.rad2deg(torch.atan2(eye[:, 0], eye[:, 2])) % 360
    np.testing.assert_allclose(az.numpy(), cams.azimuth_deg.double().numpy(), atol=1e-3)
    assert 19.99 <= float(az.min()) and float(az.max()) <= 100.01
    corr = np.corrcoef(cams.azimuth_deg.numpy(), cams.elevation_deg.numpy())[0, 1]
    assert abs(corr) < 0.1, f"azimuth and elevation correlate ({corr:.3f}): drawn from the same number?"
