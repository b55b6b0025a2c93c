"""Visibility backends: Embree vs the brute-force reference, and how a backend is chosen."""

from __future__ import annotations

import pytest
import torch

from castex import plugins
from castex.camera import orbit_cameras
from castex.errors import ConfigError
from castex.render.backend_embree import EmbreeRasterizer
from castex.render.backend_torch import TorchRasterizer
from castex.render.rasterizer import select_backend


@pytest.fixture(scope="module")
def spot(spot_obj):
    from castex.mesh.load import load_mesh
    from castex.mesh.process import normalize_mesh

    return normalize_mesh(load_mesh(spot_obj))


def _compare(mesh, cams, size):
    emb = EmbreeRasterizer(mesh.positions, mesh.faces).rasterize(cams, size, size)
    ref = TorchRasterizer(mesh.positions, mesh.faces).rasterize(cams, size, size)
    same = (emb.tri_id == ref.tri_id)
    both = same & (ref.tri_id >= 0)
    bary_err = (emb.bary - ref.bary).abs().amax(-1)[both].max()
    depth_err = (emb.depth - ref.depth).abs()[both].max()
    return same.float().mean().item(), bary_err.item(), depth_err.item(), (ref.tri_id >= 0).float().mean().item()


def test_embree_matches_brute_force_on_spot(spot):
    cams = orbit_cameras([20.0, 160.0], [15.0, -30.0], 3.2, fov_deg=40.0)
    agree, bary_err, depth_err, coverage = _compare(spot, cams, 32)
    print(f"spot: ids agree on {agree:.4%} of pixels, max bary error {bary_err:.2e}, depth {depth_err:.2e}")
    assert coverage > 0.2
    assert agree >= 0.995
    assert bary_err < 1e-3 and depth_err < 1e-3


def test_embree_matches_brute_force_on_sphere():
    from conftest import make_uv_sphere

    cams = orbit_cameras([0.0, 75.0], [0.0, 50.0], 3.0)
    agree, bary_err, _, coverage = _compare(make_uv_sphere(12, 24), cams, 32)
    assert coverage > 0.1 and agree >= 0.995 and bary_err < 1e-3


def test_background_and_depth_of_a_sphere(uv_sphere):
    cams = orbit_cameras(0.0, 0.0, 3.0, fov_deg=60.0)
    gb = EmbreeRasterizer(uv_sphere.positions, uv_sphere.faces).rasterize(cams, 33, 33)
    assert gb.tri_id[0, 0, 0] == -1 and torch.isinf(gb.depth[0, 0, 0])
    centre = gb.depth[0, 16, 16]
    assert abs(float(centre) - 2.0) < 2e-3  # sphere front at distance r − 1
    assert torch.allclose(gb.bary.sum(-1)[gb.mask], torch.ones(()), atol=1e-5)


def test_auto_selection_logic():
    everything = lambda name: True  # noqa: E731
    no_nv = lambda name: name != "nvdiffrast"  # noqa: E731
    only_torch = lambda name: name == "torch"  # noqa: E731
    assert select_backend("auto", "cuda", everything) == "nvdiffrast"
    assert select_backend("auto", "cuda:1", no_nv) == "embree"
    assert select_backend("auto", "cpu", everything) == "embree"
    assert select_backend("auto", "cpu", only_torch) == "torch"
    assert select_backend("torch", "cuda", everything) == "torch"
    with pytest.raises(ConfigError, match="CUDA"):
        select_backend("nvdiffrast", "cpu", everything)
    with pytest.raises(ConfigError, match="not available"):
        select_backend("nvdiffrast", "cuda", no_nv)
    with pytest.raises(ConfigError, match="no rasterizer"):
        select_backend("auto", "cpu", lambda name: False)


def test_backends_are_registered_plugins():
    assert {"embree", "nvdiffrast", "torch"} <= set(plugins.names("rasterizer"))
    from castex.render.rasterizer import make_rasterizer

    name, backend = make_rasterizer("auto", torch.zeros(3, 3), torch.tensor([[0, 1, 2]]), "cpu")
    assert name == "embree" and isinstance(backend, EmbreeRasterizer)
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError):
            make_rasterizer("nvdiffrast", torch.zeros(3, 3), torch.tensor([[0, 1, 2]]), "cpu")


@pytest.mark.requires_cuda  # conftest: skips as "hardware not present" without CUDA, also under --require-tools
def test_nvdiffrast_matches_embree(spot):  # pragma: no cover - runs on CUDA machines only
    from castex.render.backend_nvdiffrast import NvdiffrastRasterizer

    cams = orbit_cameras([20.0, 160.0, 300.0], [15.0, -30.0, 50.0], 3.2, fov_deg=40.0)
    emb = EmbreeRasterizer(spot.positions, spot.faces).rasterize(cams, 128, 128)
    nv = NvdiffrastRasterizer(spot.positions, spot.faces, "cuda").rasterize(cams, 128, 128).to("cpu")
    assert (emb.tri_id == nv.tri_id).float().mean() >= 0.995
    both = (emb.tri_id == nv.tri_id) & emb.mask
    assert (emb.bary - nv.bary).abs()[both].max() < 1e-2
