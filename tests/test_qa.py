"""The qa stage's metrics on planted defects (issue #22): each check finds a defect we put there.

Known answers: a cube whose bottom is hidden from every view (analytic 1/6 of its UV area), one UV
island's colour shifted (that island's boundary is the worst seam), out-of-range albedo patches on a
known share of texels, a 256² texture upsampled to 2048², and the training light's shading baked into
a clean albedo. A clean texture passes every flag.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from castex.config import QAConfig, RenderConfig
from castex.mesh import MeshData

CELL_INSET = 0.06  # margin of each island inside its UV cell (gutters wider than a coarse mip texel)
SIZE = 128


def make_cube(n: int = 4) -> tuple[MeshData, list[tuple[float, float, float, float]]]:
    """A [-1, 1]³ cube, ``n × n`` quads per face, one UV island per face in a 3 × 2 grid of cells.

    Faces in order +X, −X, +Y, −Y, +Z, −Z (CCW seen from outside); → (mesh, island rectangles
    ``(u0, v0, u1, v1)`` in face order).
    """
    frames = [((1, 0, 0), (0, 0, -1), (0, 1, 0)), ((-1, 0, 0), (0, 0, 1), (0, 1, 0)),
              ((0, 1, 0), (1, 0, 0), (0, 0, -1)), ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
              ((0, 0, 1), (1, 0, 0), (0, 1, 0)), ((0, 0, -1), (-1, 0, 0), (0, 1, 0))]
    pos, uvs, nrm, faces, rects = [], [], [], [], []
    g = np.arange(n + 1) / n
    for k, (nv, s, t) in enumerate(frames):
        nv, s, t = map(np.array, (nv, s, t))
        cu, cv = (k % 3) / 3, (k // 3) / 2
        u0, v0 = cu + CELL_INSET / 3 * 3 * 0.5, cv + CELL_INSET
        u1, v1 = cu + 1 / 3 - CELL_INSET / 3 * 3 * 0.5, cv + 0.5 - CELL_INSET
        rects.append((u0, v0, u1, v1))
        base = len(pos)
        for j in range(n + 1):
            for i in range(n + 1):
                pos.append(nv + (2 * g[i] - 1) * s + (2 * g[j] - 1) * t)
                uvs.append((u0 + (u1 - u0) * g[i], v0 + (v1 - v0) * g[j]))
                nrm.append(nv)
        for j in range(n):
            for i in range(n):
                a, b = base + j * (n + 1) + i, base + j * (n + 1) + i + 1
                c, d = a + n + 1, b + n + 1
                faces += [(a, b, d), (a, d, c)]
    return MeshData(np.array(pos, float), np.array(faces), np.array(uvs), np.array(nrm, float)), rects


def island_mask(rect, size: int = SIZE) -> np.ndarray:
    """``[size, size]`` bool: texel centres inside the UV rectangle (row 0 = v 1)."""
    u0, v0, u1, v1 = rect
    c = (np.arange(size) + 0.5) / size
    u, v = c[None, :], 1 - c[:, None]
    return (u >= u0) & (u < u1) & (v >= v0) & (v < v1)


def clean_maps(mesh: MeshData, size: int = SIZE, seed: int = 0) -> dict:
    """A plausible texture: mid-grey albedo with a little position-independent noise, dielectric,
    flat normals (material_maps' layout)."""
    rng = np.random.default_rng(seed)
    kd = np.full((size, size, 3), 0.18) * (1 + 0.03 * rng.standard_normal((size, size, 1)))
    return {"kd_linear": kd, "metallic": np.zeros((size, size)), "normal_unit": np.tile([0.0, 0.0, 1.0], (size, size, 1)),
            "normal_raw": np.tile([0.0, 0.0, 1.0], (size, size, 1)), "has_metallic": True, "has_kd": True}


@pytest.fixture(scope="module")
def light():
    from castex.render.light import EnvLight

    return EnvLight.default(scale=2.0)


@pytest.fixture(scope="module")
def cube():
    from castex.render import prepare_mesh_attributes

    mesh, rects = make_cube()
    return prepare_mesh_attributes(mesh), rects


def run_checks(mesh, maps, light, tmp_path, render=None, **qa):
    """check_maps on one material; coverage views at 64² unless a test asks otherwise (suite time)."""
    from castex.qa import check_maps

    qa.setdefault("resolution", 64)
    return check_maps(mesh, [maps], light, QAConfig(**qa), render or RenderConfig(), tmp_path)


def test_hidden_underside_is_the_unseen_share(cube, light, tmp_path):
    """Cameras at elevation ≥ 10° never see the bottom face: unseen = its island's share of the UV
    texels (1/6 by construction), within 2 %."""
    mesh, rects = cube
    render = RenderConfig(elevation_deg=(10.0, 60.0))
    rep = run_checks(mesh, clean_maps(mesh), light, tmp_path, render, resolution=128)["materials"][0]
    covered = sum(island_mask(r).sum() for r in rects)
    expected = island_mask(rects[3]).sum() / covered
    assert abs(rep["unseen_fraction"] - expected) <= 0.02, (rep["unseen_fraction"], expected)
    assert rep["flags"]["unseen_texels"] == "fail"
    assert (tmp_path / rep["unseen_image"]).is_file()
    # the default distribution (elevation −60…60) sees every face
    rep = run_checks(mesh, clean_maps(mesh), light, tmp_path / "all")["materials"][0]
    assert rep["unseen_fraction"] <= 0.01, rep["unseen_fraction"]


def test_shifted_island_is_the_worst_seam(cube, light, tmp_path):
    mesh, rects = cube
    maps = clean_maps(mesh)
    shifted = island_mask(rects[4])  # +Z: a warm tint on one island
    maps["kd_linear"][shifted] = maps["kd_linear"][shifted] * np.array([1.6, 1.0, 0.6])
    rep = run_checks(mesh, maps, light, tmp_path)["materials"][0]
    u0, v0, u1, v1 = rects[4]
    worst = rep["worst_seam_texels"]
    # one side of the worst seam lies on the +Z island's boundary, within one texel
    x0, x1 = u0 * SIZE - 0.5, u1 * SIZE - 0.5
    y0, y1 = (1 - v1) * SIZE - 0.5, (1 - v0) * SIZE - 0.5
    def boundary_distance(p):
        x, y = p
        inside = x0 - 1 <= x <= x1 + 1 and y0 - 1 <= y <= y1 + 1
        return min(abs(x - x0), abs(x - x1), abs(y - y0), abs(y - y1)) if inside else np.inf
    assert min(boundary_distance(p) for p in worst) <= 1.0, (worst, (x0, y0, x1, y1))
    assert rep["seam_delta_e_worst"] > 10 and rep["flags"]["seams"] == "fail"
    clean = run_checks(mesh, clean_maps(mesh), light, tmp_path / "clean")["materials"][0]
    assert clean["seam_delta_e_p90"] < 2.0 and clean["flags"]["seams"] == "ok", clean["seam_delta_e_p90"]


def test_out_of_range_patches_are_the_planted_share(cube, light, tmp_path):
    mesh, rects = cube
    maps = clean_maps(mesh)
    covered = np.zeros((SIZE, SIZE), bool)
    for r in rects:
        covered |= island_mask(r)
    patch = np.zeros((SIZE, SIZE), bool)
    patch[10:40, 8:30] = True  # a block inside island 0 (dark), one in island 4 (too bright)
    patch[80:100, 50:70] = True
    maps["kd_linear"][patch[..., None].repeat(3, -1)] = 0.004  # sRGB ≈ 13 < 30
    maps["kd_linear"][80:100, 50:70] = 0.95  # sRGB ≈ 249 > 240
    metal = maps["metallic"]
    metal[0:64, 64:] = 1.0  # a metal quarter, dark (0.18 linear = sRGB 118 < 180): all of it too dark
    metal[100:110, 0:10] = 0.5  # in-between metallic
    rep = run_checks(mesh, maps, light, tmp_path)["materials"][0]
    non_metal = covered & ~(metal >= 0.5)
    assert abs(rep["albedo_out_of_range"] - (patch & non_metal).sum() / non_metal.sum()) <= 0.01
    assert abs(rep["metal_too_dark"] - 1.0) <= 0.01
    mid = covered & (metal > 0.1) & (metal < 0.9)
    assert abs(rep["metallic_in_between"] - mid.sum() / covered.sum()) <= 0.01


def test_bad_normals_are_counted(cube, light, tmp_path):
    mesh, rects = cube
    maps = clean_maps(mesh)
    covered = np.zeros((SIZE, SIZE), bool)
    for r in rects:
        covered |= island_mask(r)
    bad = np.zeros((SIZE, SIZE), bool)
    bad[15:50, 5:38] = True  # inside island 3 (rows 8-56, columns 4-38): about 10 % of the covered texels
    maps["normal_raw"][bad] = (0.0, 0.0, -1.0)  # pointing inward
    rep = run_checks(mesh, maps, light, tmp_path)["materials"][0]
    assert abs(rep["normal_bad"] - (bad & covered).sum() / covered.sum()) <= 0.01
    assert rep["flags"]["normal_map"] == "fail"


@pytest.mark.parametrize("mode", ["bicubic", "bilinear", "nearest"])
def test_upsampled_texture_reports_its_true_resolution(mode):
    from castex.qa.metrics import effective_resolution

    rng = np.random.default_rng(0)
    small = rng.random((256, 256))
    big = torch.nn.functional.interpolate(torch.as_tensor(small)[None, None], size=(2048, 2048),
                                          mode=mode)[0, 0].numpy()
    eff, trail = effective_resolution(big, QAConfig().detail_threshold)
    assert 128 <= eff <= 512, trail  # within one octave of 256
    eff_small, _ = effective_resolution(small, QAConfig().detail_threshold)
    assert eff_small == 256


def test_baked_light_is_found_and_clean_albedo_is_not(uv_sphere, light, tmp_path):
    """Bake the training light's diffuse shading (irradiance at the vertex normals, castex's light) into a
    clean albedo: the baked-lighting correlation passes the fail threshold (the clean one is ok: below)."""
    from castex.qa import metrics as M
    from castex.render import prepare_mesh_attributes

    mesh = prepare_mesh_attributes(uv_sphere)
    size = 128
    maps = clean_maps(mesh, size)  # the same maps unbaked: test_clean_texture_passes_every_flag
    # shading per texel from its sphere normal (= its position), under the light averaged over rotations
    flat, fid = M.uv_texel_faces(mesh.uvs, mesh.faces, (size, size))
    bary = M.texel_barycentrics(mesh.uvs, mesh.faces, flat, fid, (size, size))
    p = (mesh.positions[mesh.faces[fid]] * bary[..., None]).sum(1)
    shade = M.irradiance(light, p / np.linalg.norm(p, axis=-1, keepdims=True), rotations=8)
    baked = maps["kd_linear"].reshape(-1, 3).copy()
    baked[flat] *= (shade / shade.mean())[:, None]
    maps = dict(maps, kd_linear=baked.reshape(size, size, 3))
    rep = run_checks(mesh, maps, light, tmp_path / "baked")["materials"][0]
    assert rep["baked_lighting"] > QAConfig().baked_lighting[1], rep["baked_lighting"]
    assert rep["flags"]["baked_lighting"] == "fail"


def test_clean_texture_passes_every_flag(uv_sphere, light, tmp_path):
    """A plausible texture (mid-grey, fine noise at its own size), dielectric, flat normals, on a sphere the
    default view distribution sees everywhere: every flag ok."""
    from castex.render import prepare_mesh_attributes

    mesh = prepare_mesh_attributes(uv_sphere)
    rep = run_checks(mesh, clean_maps(mesh, 128), light, tmp_path)
    assert rep["overall"] == "ok", {k: v for k, v in rep["materials"][0].items() if not isinstance(v, list)}
