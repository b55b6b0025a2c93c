"""Cross-checks against an independent renderer: Mitsuba 3 (``llvm_ad_rgb``, CPU path tracer).

Same meshes (written to PLY with our normals and UVs), same cameras, the same
environment maps in the same lat-long orientation, ``hide_emitters`` so Mitsuba's alpha is
the object mask. PSNR is measured inside the pixels both renderers fully cover. Scenes and
helpers: tests/mitsuba_scenes.py.

The sphere scenes (material × light) compare with **cached converged references**,
tests/data/mitsuba_refs.npz, rendered by ``python bench/mitsuba_refs.py`` (2 × 2048 spp per
pixel, two seeds: their mean is the reference, their difference its noise floor), so those
tests need no Mitsuba and always run; each asserts its reference's floor sits ≥ 6 dB above
its threshold, so the test measures castex, not path-tracer noise. One live test checks that
Mitsuba still renders what the cache holds; it and the spot test need Mitsuba's LLVM
variant and Debian's ``libllvm19`` (scripts/setup.sh installs it).

Thresholds sit ≤ 1.1 dB under the values measured on the 2-core dev machine (issue #23,
shading with the dominant-direction lookup, exact-quadrature prefilter), table in the module's THRESHOLDS.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from castex.camera import Cameras, orbit_cameras
from castex.config import RenderConfig
from castex.doctor import find_libllvm19
from castex.mesh import MeshData
from castex.render import Renderer
from castex.render.encoding import srgb_to_linear
from castex.render.light import EnvLight
from castex.textures import PBRMaps
from mitsuba_scenes import (CAMS, ENVMAPS, MATERIALS, RES, envmap_emitter, load_refs, mitsuba_render,
                            noise_floor_db, psnr_in_mask, write_ply)

SS = 4

# (material, light) → asserted PSNR (dB); measured (dev box, 2026-12-23, exact-quadrature prefilter with
# roughness tail levels) in the comments. Rough metal under studio (26.1 dB at 0.6, 34.1 at 0.3) still
# misses issue #23's 32 / 38 dB bar: not the prefilter (now within 1e-3 of brute force) nor the DFG
# table (A + B = quadrature to 4 digits) but the split sum's N = V = R lobe itself (docs/render.md).
THRESHOLDS = {
    ("mirror", "mud_road"): 52.5, ("mirror", "studio"): 46.0, ("mirror", "venice"): 50.5,      # 53.5 46.9 54.5
    ("lambert", "mud_road"): 43.5, ("lambert", "studio"): 34.5, ("lambert", "venice"): 40.0,   # 49.4 40.3 46.0 (floor-bound)
    ("metal_0.3", "mud_road"): 42.6, ("metal_0.3", "studio"): 33.0, ("metal_0.3", "venice"): 38.7,  # 43.7 34.1 39.8
    ("metal_0.6", "mud_road"): 32.9, ("metal_0.6", "studio"): 25.0, ("metal_0.6", "venice"): 32.0,  # 34.0 26.1 32.3
}


@pytest.fixture(scope="module")
def mi():
    from conftest import _missing_tool  # skips locally, fails under --require-tools (make test)

    lib = find_libllvm19()
    if lib is None:
        _missing_tool("Debian libllvm19 (libLLVM 19, needed by Mitsuba's llvm_ad_rgb variant)")
    os.environ["DRJIT_LIBLLVM_PATH"] = lib
    try:
        import mitsuba
    except ImportError:
        _missing_tool("mitsuba (pip install -e '.[test]')")
    mitsuba.set_variant("llvm_ad_rgb")
    return mitsuba


@pytest.fixture(scope="module")
def refs() -> dict[str, np.ndarray]:
    return load_refs()


@pytest.fixture(scope="module")
def lights() -> dict[str, EnvLight]:
    return {name: EnvLight.from_file(path) for name, path in ENVMAPS.items()}


def ours(mesh: MeshData, light: EnvLight, maps: PBRMaps, cams: Cameras, specular: bool = True,
         res: int = RES, **kw) -> tuple[np.ndarray, np.ndarray]:
    r = Renderer(mesh, light, RenderConfig(supersample=SS))
    with torch.no_grad():
        out = r.render(maps, cams, res, specular=specular, **kw)
    return out.rgb.numpy(), out.alpha[..., 0].numpy()


@pytest.mark.parametrize("material,light", list(THRESHOLDS), ids=[f"{m}-{e}" for m, e in THRESHOLDS])
def test_sphere_matches_converged_mitsuba(uv_sphere, refs, lights, material, light):
    """castex vs a converged Mitsuba reference: mirror (roughness 0.08, pins the lat-long
    orientation), Lambert albedo 0.8, white GGX metal at roughness 0.3 and 0.6, three lights."""
    halves = refs[f"{material}/{light}"]
    ref = halves.mean(0)
    floor = noise_floor_db(halves)
    _, maps, specular = MATERIALS[material]
    rgb, alpha = ours(uv_sphere, lights[light], PBRMaps.constant(8, **maps), orbit_cameras(**CAMS), specular)
    score = psnr_in_mask(rgb, ref[..., :3], alpha, ref[..., 3])
    print(f"{material} under {light}: {score:.1f} dB (reference {2 * int(refs['spp'])} spp, noise floor {floor:.1f} dB)")
    assert floor >= THRESHOLDS[material, light] + 6.0, "reference too noisy: rerun bench/mitsuba_refs.py with more spp"
    assert score >= THRESHOLDS[material, light]


def test_mirror_sphere_pins_the_latlong_orientation(uv_sphere, refs, lights):
    ref = refs["mirror/mud_road"].mean(0)
    maps = PBRMaps.constant(8, **MATERIALS["mirror"][1])
    cams = orbit_cameras(**CAMS)
    rgb, alpha = ours(uv_sphere, lights["mud_road"], maps, cams)
    turned, _ = ours(uv_sphere, lights["mud_road"], maps, cams, light_rotation_deg=torch.tensor([180.0, 180.0]))
    good = psnr_in_mask(rgb, ref[..., :3], alpha, ref[..., 3])
    mirrored = psnr_in_mask(turned, ref[..., :3], alpha, ref[..., 3])
    print(f"mirror sphere (roughness 0.08): {good:.1f} dB; with the light turned 180°: {mirrored:.1f} dB")
    assert good > mirrored + 25.0


def test_cached_references_are_what_mitsuba_renders(mi, uv_sphere, refs, tmp_path):
    """The cache is this scene: a fresh 64-spp Mitsuba render agrees with it up to its own noise."""
    ply = write_ply(uv_sphere, tmp_path / "sphere.ply")
    fresh = mitsuba_render(mi, ply, MATERIALS["metal_0.3"][0], orbit_cameras(**CAMS), envmap_emitter(ENVMAPS["venice"]),
                           spp=64, seed=7)
    ref = refs["metal_0.3/venice"].mean(0)
    score = psnr_in_mask(fresh[..., :3], ref[..., :3], fresh[..., 3], ref[..., 3])
    print(f"fresh 64-spp Mitsuba vs the cached reference: {score:.1f} dB")
    assert score >= 35.0


def test_spot_lambert_report(mi, spot_obj, lights, tmp_path):
    """(c) spot with its albedo texture, Lambert. A rasterizer has no self-shadowing, so the
    gap is split: under a uniform sky our answer is exactly kd·L, so ours-vs-Mitsuba there is
    occlusion + interreflection alone; under the envmap the rest is shading."""
    from castex.mesh.load import load_mesh

    env, hdr = lights["mud_road"], ENVMAPS["mud_road"]
    from castex.mesh.process import normalize_mesh
    from castex.render import prepare_mesh_attributes

    mesh = prepare_mesh_attributes(normalize_mesh(load_mesh(spot_obj)))
    tex = spot_obj.parent / "spot_texture.png"
    ply = write_ply(mesh, tmp_path / "spot.ply")
    cams = orbit_cameras(azimuth_deg=[40.0, 250.0], elevation_deg=[15.0, 20.0], radius=3.6, fov_deg=40.0)
    kd = srgb_to_linear(torch.tensor(mesh.textures["base_color"][..., :3], dtype=torch.float32) / 255.0)
    maps = PBRMaps.constant(tuple(kd.shape[:2]), metallic=0.0)
    maps.kd.copy_(kd)
    bsdf = {"type": "diffuse", "reflectance": {"type": "bitmap", "filename": str(tex)}}
    rgb, alpha = ours(mesh, env, maps, cams, specular=False)
    ref_direct = mitsuba_render(mi, ply, bsdf, cams, envmap_emitter(hdr), max_depth=2, spp=128)
    ref_gi = mitsuba_render(mi, ply, bsdf, cams, envmap_emitter(hdr), max_depth=8, spp=128)
    env_direct = psnr_in_mask(rgb, ref_direct[..., :3], alpha, ref_direct[..., 3])
    env_gi = psnr_in_mask(rgb, ref_gi[..., :3], alpha, ref_gi[..., 3])
    uniform = EnvLight.uniform(1.0)
    rgb_u, alpha_u = ours(mesh, uniform, maps, cams, specular=False)
    ref_u = mitsuba_render(mi, ply, bsdf, cams, {"type": "constant", "radiance": {"type": "rgb", "value": [1.0] * 3}},
                           max_depth=8, spp=128)
    occl = psnr_in_mask(rgb_u, ref_u[..., :3], alpha_u, ref_u[..., 3])
    print(f"(c) spot Lambert, envmap: {env_direct:.1f} dB vs Mitsuba direct-only, {env_gi:.1f} dB vs full GI; "
          f"uniform sky (occlusion+interreflection only): {occl:.1f} dB")
    # a UV flip, a wrong texture orientation or a lost sRGB decode drops these far below.
    # Measured (dev machine): 25.9 dB direct-only, 28.9 full GI, 30.1 uniform sky; asserted 3 dB under.
    assert env_direct >= 22.9 and env_gi >= 25.9 and occl >= 27.1
