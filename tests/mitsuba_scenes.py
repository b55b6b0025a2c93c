"""The Mitsuba 3 cross-check scenes, shared by tests/test_render_mitsuba.py and the script that
renders their cached references (bench/mitsuba_refs.py).

One UV sphere (tests/conftest.py :func:`make_uv_sphere`), two orbit views, three lat-long
lights (the packaged mud_road_puresky HDR and two CC0 Poly Haven HDRIs from Blender's
studio lights, tests/data/envmaps), and the materials below. Mitsuba renders them with
its path tracer (``llvm_ad_rgb``), ``hide_emitters`` so its alpha is the object mask.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REFS = ROOT / "tests" / "data" / "mitsuba_refs.npz"
RES = 48
CAMS = dict(azimuth_deg=[30.0, 210.0], elevation_deg=[10.0, -25.0], radius=3.2, fov_deg=45.0)

# light name → file (the same file Mitsuba's envmap emitter reads)
ENVMAPS = {
    "mud_road": ROOT / "castex" / "data" / "envmaps" / "mud_road_puresky_1k.hdr",
    "studio": ROOT / "tests" / "data" / "envmaps" / "studio.exr",
    "venice": ROOT / "tests" / "data" / "envmaps" / "venice_sunset.exr",
}

# material name → (Mitsuba BSDF, castex constant maps {kd, metallic, roughness}, specular on)
# roughconductor with material "none" is a perfect (F = 1) GGX conductor: castex's metal with kd = 1.
MATERIALS = {
    "mirror": ({"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": 0.08 ** 2},
               dict(kd=1.0, metallic=1.0, roughness=0.08), True),
    "lambert": ({"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8] * 3}},
                dict(kd=0.8, metallic=0.0, roughness=0.5), False),
    "metal_0.3": ({"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": 0.3 ** 2},
                  dict(kd=1.0, metallic=1.0, roughness=0.3), True),
    "metal_0.6": ({"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": 0.6 ** 2},
                  dict(kd=1.0, metallic=1.0, roughness=0.6), True),
}


def envmap_emitter(path: Path) -> dict:
    return {"type": "envmap", "filename": str(path)}


def write_ply(mesh, path: Path) -> Path:
    """Binary PLY with positions, our vertex normals and UVs (v flipped: Mitsuba's bitmap row 0 is v = 0)."""
    v = mesh.num_vertices
    cols = [mesh.positions, mesh.normals]
    names = ["x", "y", "z", "nx", "ny", "nz"]
    if mesh.uvs is not None:
        cols.append(np.stack([mesh.uvs[:, 0], 1.0 - mesh.uvs[:, 1]], 1))
        names += ["u", "v"]
    verts = np.concatenate(cols, 1).astype("<f4")
    faces = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = mesh.faces
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {v}"]
    header += [f"property float {n}" for n in names]
    header += [f"element face {len(mesh.faces)}", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode())
        f.write(verts.tobytes())
        f.write(faces.tobytes())
    return path


def mitsuba_render(mi, ply: Path, bsdf: dict, cams, emitter: dict, max_depth: int = 2, spp: int = 256,
                   res: int = RES, seed: int = 0) -> np.ndarray:
    """``[B, res, res, 4]`` linear RGBA from Mitsuba's path tracer for our cameras (view i uses seed + i)."""
    images = []
    for i in range(len(cams)):
        c = cams[i]
        c2w = c.cam_to_world[0].double()
        eye = c.eye[0].double()
        sensor = {
            "type": "perspective", "fov": float(c.fov_deg[0]), "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(origin=eye.tolist(), target=(eye - c2w[:3, 2]).tolist(),
                                                       up=c2w[:3, 1].tolist()),
            "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"},
                     "pixel_format": "rgba"},
            "sampler": {"type": "independent", "sample_count": spp, "seed": seed + i},
        }
        scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "path", "max_depth": max_depth, "hide_emitters": True},
            "emitter": emitter,
            "shape": {"type": "ply", "filename": str(ply), "bsdf": bsdf, "face_normals": False},
            "sensor": sensor,
        })
        images.append(np.array(mi.render(scene)))
    return np.stack(images)


def psnr_in_mask(a: np.ndarray, ref: np.ndarray, alpha_a: np.ndarray, alpha_ref: np.ndarray) -> float:
    """PSNR (peak = the reference's max) over the pixels both renders fully cover."""
    mask = (alpha_a > 0.999) & (alpha_ref > 0.999)
    assert mask.sum() > 200, "the views must cover the object"
    mse = float(((a - ref) ** 2)[mask].mean())
    peak = float(ref[mask].max())
    return 10 * math.log10(peak * peak / max(mse, 1e-20))


def load_refs(path: Path = REFS) -> dict[str, np.ndarray]:
    """The cached references: ``{"<material>/<light>": [2, B, RES, RES, 4]}`` (two independent halves,
    seeds differ) and ``"spp"`` (samples per pixel of each half). No pickle."""
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def noise_floor_db(halves: np.ndarray) -> float:
    """PSNR of the two-half mean against the (unknown) converged image, from the halves' difference:
    Var(a − b) = 2σ², Var((a + b)/2) = σ²/2, so the mean's floor is PSNR(a, b) + 10·log10(4)."""
    a, b = halves[0], halves[1]
    return psnr_in_mask(a[..., :3], b[..., :3], a[..., 3], b[..., 3]) + 10 * math.log10(4.0)
