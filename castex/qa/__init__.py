"""Quality flags that need no reference (issue #22): unseen texels, seam visibility, baked lighting,
PBR plausibility, effective resolution — from a textured mesh and its maps alone.

:func:`check_asset` runs every check on a GLB (the export stage's ``asset.glb`` or any other tool's)
and writes ``qa.json`` plus small diagnostic images; :func:`check_maps` does the same on a mesh already
in memory. Each flag is ``ok`` / ``warn`` / ``fail`` against :class:`castex.config.QAConfig`'s
``(warn, fail)`` bands (docs/qa.md says what each means). The metrics themselves are
:mod:`castex.qa.metrics`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ..config import QAConfig, RenderConfig
from ..errors import InputError
from ..images import resize, rgb, write_image
from ..mesh.load import load_mesh
from ..mesh.process import normalize_mesh
from ..io import read_json, write_json_atomic
from ..camera import sample_training_cameras
from ..render import Renderer, prepare_mesh_attributes
from ..render.shading import perturb_normal
from ..textures import _unit, maps_from_images
from . import metrics as M
from .metrics import sampling_weight

LEVELS = ("ok", "warn", "fail")
FLAGS = ("unseen_texels", "seams", "baked_lighting", "albedo_range", "metal_reflectance", "metallic_binary",
         "normal_map", "effective_resolution")
IMAGE_MAX = 512  # diagnostic images are at most this wide


def grade(value: float | None, band: tuple[float, float]) -> str:
    """``ok`` / ``warn`` / ``fail`` of ``value`` against ``(warn, fail)``; a band with warn > fail means lower
    is worse. None (nothing to measure) is ``ok``."""
    if value is None:
        return "ok"
    warn, fail = band
    if warn <= fail:
        return "fail" if value >= fail else "warn" if value >= warn else "ok"
    return "fail" if value <= fail else "warn" if value <= warn else "ok"


def worst(levels) -> str:
    levels = list(levels)
    return max(levels, key=LEVELS.index) if levels else "ok"


def _small(img: np.ndarray) -> np.ndarray:
    """Nearest-neighbour downscale to at most IMAGE_MAX wide (diagnostics stay small, texels stay crisp)."""
    step = max(1, int(np.ceil(max(img.shape[:2]) / IMAGE_MAX)))
    return img[::step, ::step]


def _png(path: Path, rgb01: np.ndarray) -> str:
    write_image(path, (np.clip(_small(rgb01), 0, 1) * 255 + 0.5).astype(np.uint8), color=True)
    return path.name


def material_maps(mesh) -> list[dict[str, np.ndarray] | None]:
    """Per material: ``kd_linear [H, W, 3]``, ``metallic [H, W]``, ``normal_raw [H, W, 3]`` (decoded
    ``2c − 1``, not renormalized; absent without a normal map), ``normal_unit`` (for shading),
    ``has_metallic``; None for a material without images."""
    out = []
    for images in mesh.texture_sets():
        if not images:
            out.append(None)
            continue
        maps, missing = maps_from_images(images.get("base_color"), images.get("metallic_roughness"),
                                         images.get("normal"), metallic=0.0,
                                         roughness_image=images.get("roughness"), metallic_image=images.get("metallic"))
        entry = {"kd_linear": maps.kd.numpy().astype(np.float64), "metallic": maps.metallic[..., 0].numpy(),
                 "normal_unit": maps.normal.numpy().astype(np.float64), "has_metallic": "metallic" not in missing,
                 "has_kd": "kd" not in missing}
        if images.get("normal") is not None:
            raw = _unit(rgb(images["normal"])).astype(np.float64) * 2 - 1
            entry["normal_raw"] = raw if raw.shape[:2] == maps.size else resize(raw, maps.size)
        out.append(entry)
    return out


def load_asset(path: str | Path, target_extent: float = 2.0):
    """A GLB/glTF/OBJ as the normalized, attribute-complete mesh the checks read (refuses one without UVs)."""
    mesh = load_mesh(path)
    if mesh.uvs is None:
        raise InputError("has no UVs, so it has no textures to check", path=path,
                         hint="castex qa checks a textured asset (base colour, metallic-roughness, normal maps)")
    if not any(mesh.texture_sets()):
        raise InputError("has no textures (no base colour, metallic-roughness or normal map was loaded)", path=path,
                         hint="castex qa checks a textured asset")
    return prepare_mesh_attributes(normalize_mesh(mesh, target_extent))


def check_asset(glb: str | Path, light, cfg: QAConfig, render: RenderConfig, out_dir: str | Path,
                target_extent: float = 2.0) -> dict[str, Any]:
    """Every check on ``glb`` under ``light`` (the training light) → the qa report, written to
    ``out_dir/qa.json`` (images beside it)."""
    mesh = load_asset(glb, target_extent)
    return check_maps(mesh, material_maps(mesh), light, cfg, render, out_dir, source=str(glb))


def check_maps(mesh, mats: list[dict | None], light, cfg: QAConfig, render: RenderConfig, out_dir: str | Path,
               source: str = "") -> dict[str, Any]:
    """The checks on a normalized mesh with normals/tangents/UVs and per-material maps (:func:`material_maps`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    seconds: dict[str, float] = {}
    seen = _coverage(mesh, mats, light, cfg, render, seconds)
    materials = []
    names = mesh.meta.get("material_names") or []
    for m, maps in enumerate(mats):
        if maps is None:
            continue
        name = str(names[m]) if m < len(names) else f"material_{m}"
        materials.append(_check_material(mesh, m, name, maps, seen[m], light, cfg, render, out_dir, seconds))
    flags = {f: worst(mat["flags"][f] for mat in materials) for f in FLAGS}
    report = {"source": source, "flags": flags, "overall": worst(flags.values()), "materials": materials,
              "thresholds": cfg.model_dump(mode="json"), "seconds": seconds,
              "total_seconds": round(time.perf_counter() - started, 3),
              "sources": {"albedo_range": "Adobe Substance 3D, The PBR Guide part 2 (W. McDermott): non-metal albedo "
                                          "30-50 to 240 sRGB; metal reflectance 70-100 % = 180-255 sRGB",
                          "delta_e": "CIEDE2000, scikit-image deltaE_ciede2000 (D65)"}}
    write_json_atomic(out_dir / "qa.json", report)
    return report


def _coverage(mesh, mats, light, cfg: QAConfig, render: RenderConfig, seconds: dict) -> list[np.ndarray | None]:
    import torch

    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(int(cfg.seed))
    cams = sample_training_cameras(cfg.views, render, gen)
    sizes = [m["kd_linear"].shape[:2] if m is not None else (1, 1) for m in mats]
    renderer = Renderer(mesh, light, render.model_copy(update={"device": "cpu"}), "cpu")
    seen = sampling_weight(renderer, cams, cfg.resolution, mesh.face_materials, sizes)
    seconds["coverage"] = round(time.perf_counter() - t0, 3)
    return [s if m is not None else None for s, m in zip(seen, mats)]


def _faces_of(mesh, m: int) -> np.ndarray:
    return np.arange(len(mesh.faces)) if mesh.face_materials is None else np.nonzero(mesh.face_materials == m)[0]


def _check_material(mesh, m: int, name: str, maps: dict, weight: np.ndarray, light, cfg: QAConfig,
                    render: RenderConfig, out_dir: Path, seconds: dict) -> dict[str, Any]:
    kd = maps["kd_linear"]
    h, w = kd.shape[:2]
    srgb = M.srgb_encode(kd)
    faces_m = _faces_of(mesh, m)
    flat, fid_local = M.uv_texel_faces(mesh.uvs, mesh.faces[faces_m], (h, w))
    fid = faces_m[fid_local]
    covered = np.zeros(h * w, dtype=bool)
    covered[flat] = True
    seen_flat = M.seen_from_weight(weight.reshape(-1), covered, cfg.seen_weight)
    res: dict[str, Any] = {"name": name, "slot": m, "size": [h, w], "covered_texels": int(covered.sum())}
    tag = f"_{m}" if len(mesh.texture_sets()) > 1 else ""

    # unseen texels
    unseen = covered & ~seen_flat
    res["unseen_fraction"] = float(unseen.sum() / max(covered.sum(), 1))
    mask = np.zeros((h * w, 3))
    mask[covered & seen_flat] = srgb.reshape(-1, 3)[covered & seen_flat] * 0.6 + 0.2
    mask[unseen] = (1.0, 0.0, 1.0)
    res["unseen_image"] = _png(out_dir / f"unseen{tag}.png", mask.reshape(h, w, 3))

    # seams
    t0 = time.perf_counter()
    res.update(_seams(mesh, m, maps, srgb, cfg, out_dir, tag))
    seconds[f"seams{tag}"] = round(time.perf_counter() - t0, 3)

    # baked lighting, over seen texels (a seeded subsample)
    t0 = time.perf_counter()
    vis = np.nonzero(seen_flat[flat])[0]
    rng = np.random.default_rng(cfg.seed)
    pick = np.sort(rng.choice(vis, cfg.max_texels, replace=False)) if len(vis) > cfg.max_texels else vis
    res["baked_lighting"], shade = None, None
    if len(pick) >= 3:
        bary = M.texel_barycentrics(mesh.uvs, mesh.faces, flat[pick], fid[pick], (h, w))
        tri = mesh.faces[fid[pick]]
        pos = (mesh.positions[tri] * bary[..., None]).sum(1)
        n_geo = (mesh.normals[tri] * bary[..., None]).sum(1)
        n_geo /= np.maximum(np.linalg.norm(n_geo, axis=-1, keepdims=True), 1e-12)
        t4 = (mesh.tangents[tri] * bary[..., None]).sum(1)
        n = _perturb(n_geo, t4, maps["normal_unit"].reshape(-1, 3)[flat[pick]])
        irr = M.irradiance(light, n, rotations=8 if render.rotate_light else 1)
        ao = M.ambient_occlusion(mesh.positions, mesh.faces, pos, n_geo, cfg.ao_rays, cfg.seed)
        shade = irr * ao
        lum = kd.reshape(-1, 3)[flat[pick]] @ M.LUMA
        res["baked_lighting"] = round(M.correlation(lum, shade), 6)
        img = np.zeros((h * w, 3))
        img[flat[pick]] = (shade / max(shade.max(), 1e-12))[:, None]
        res["shading_image"] = _png(out_dir / f"shading{tag}.png", img.reshape(h, w, 3))
    seconds[f"baked_lighting{tag}"] = round(time.perf_counter() - t0, 3)

    # PBR plausibility (sRGB luminance of the linear albedo)
    lum_srgb = M.srgb_encode(kd.reshape(-1, 3) @ M.LUMA) * 255
    metal = maps["metallic"].reshape(-1)
    is_metal = covered & (metal >= 0.5)
    non_metal = covered & ~(metal >= 0.5)
    lo, hi = cfg.albedo_srgb_range
    res["albedo_out_of_range"] = float(((lum_srgb < lo) | (lum_srgb > hi))[non_metal].mean()) if non_metal.any() else 0.0
    res["metal_too_dark"] = float((lum_srgb < cfg.metal_min_srgb)[is_metal].mean()) if is_metal.any() else 0.0
    mm = cfg.metallic_margin
    res["metallic_in_between"] = (float(((metal > mm) & (metal < 1 - mm))[covered].mean())
                                  if maps["has_metallic"] and covered.any() else None)
    if "normal_raw" in maps:
        nr = maps["normal_raw"].reshape(-1, 3)[covered]
        bad = (np.abs(np.linalg.norm(nr, axis=-1) - 1) > cfg.normal_tolerance) | (nr[:, 2] < 0)
        res["normal_bad"] = float(bad.mean()) if len(nr) else 0.0
    else:
        res["normal_bad"] = None

    # effective resolution
    eff, trail = M.effective_resolution(kd @ M.LUMA, cfg.detail_threshold)
    res["effective_resolution"], res["resolution_trail"] = eff, trail

    res["flags"] = {
        "unseen_texels": grade(res["unseen_fraction"], cfg.unseen_fraction),
        "seams": grade(res.get("seam_delta_e_p90"), cfg.seam_delta_e),
        "baked_lighting": grade(res["baked_lighting"], cfg.baked_lighting),
        "albedo_range": grade(res["albedo_out_of_range"], cfg.albedo_out_of_range),
        "metal_reflectance": grade(res["metal_too_dark"], cfg.metal_too_dark),
        "metallic_binary": grade(res["metallic_in_between"], cfg.metallic_in_between),
        "normal_map": grade(res["normal_bad"], cfg.normal_bad),
        "effective_resolution": grade(eff / max(h, w), cfg.resolution_ratio),
    }
    return res


def _perturb(n: np.ndarray, t4: np.ndarray, n_ts: np.ndarray) -> np.ndarray:
    """World normals ``[N, 3]`` from geometric normals, tangents ``[N, 4]`` and tangent-space normals
    (:func:`castex.render.shading.perturb_normal`, the renderer's own)."""
    import torch

    t = t4[:, :3] - n * (t4[:, :3] * n).sum(-1, keepdims=True)
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    sign = np.where(t4[:, 3] < 0, -1.0, 1.0)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    n_ts = n_ts / np.maximum(np.linalg.norm(n_ts, axis=-1, keepdims=True), 1e-12)
    return perturb_normal(f(n), f(t), f(sign), f(n_ts)).numpy().astype(np.float64)


def _seams(mesh, m: int, maps: dict, srgb: np.ndarray, cfg: QAConfig, out_dir: Path, tag: str) -> dict[str, Any]:
    from PIL import Image, ImageDraw

    h, w = srgb.shape[:2]
    edges = M.uv_cut_edges(mesh)
    if mesh.face_materials is not None:
        edges = edges[mesh.face_materials[edges[:, 4]] == m]
    out: dict[str, Any] = {"seam_edges": int(len(edges))}
    img = Image.fromarray((np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)).convert("RGB")
    if len(edges):
        uv, bary, _ = M.seam_samples(mesh, edges, (h, w), cfg.seam_points)
        a = M.bilinear(srgb, uv[:, :, 0].reshape(-1, 2))
        b = M.bilinear(srgb, uv[:, :, 1].reshape(-1, 2))
        de = M.ciede2000(a, b).reshape(len(edges), -1).mean(1)
        # world normals on both sides at the matched points (normal map applied)
        ns = []
        for side in range(2):
            tri = mesh.faces[edges[:, 4 + side]]
            bb = bary[:, :, side]  # [E, K, 3]
            ng = (mesh.normals[tri][:, None] * bb[..., None]).sum(2).reshape(-1, 3)
            ng /= np.maximum(np.linalg.norm(ng, axis=-1, keepdims=True), 1e-12)
            t4 = (mesh.tangents[tri][:, None] * bb[..., None]).sum(2).reshape(-1, 4)
            ns.append(_perturb(ng, t4, M.bilinear(maps["normal_unit"], uv[:, :, side].reshape(-1, 2))))
        ang = np.degrees(np.arccos(np.clip((ns[0] * ns[1]).sum(-1), -1, 1))).reshape(len(edges), -1).mean(1)
        order = np.argsort(-de)
        k = order[0]
        mid = uv[k, len(uv[k]) // 2]  # [2 sides, 2]
        texel = lambda p: [round(float(p[0] * w - 0.5), 2), round(float((1 - p[1]) * h - 0.5), 2)]  # noqa: E731
        out.update({
            "seam_delta_e_median": round(float(np.median(de)), 4),
            "seam_delta_e_p90": round(float(np.percentile(de, 90)), 4),
            "seam_delta_e_worst": round(float(de[k]), 4),
            "seam_normal_deg_median": round(float(np.median(ang)), 4),
            "seam_normal_deg_worst": round(float(ang.max()), 4),
            "worst_seams": [{"delta_e": round(float(de[i]), 4), "vertices": [int(edges[i, 0]), int(edges[i, 1])],
                             "texels": [texel(uv[i, len(uv[i]) // 2, 0]), texel(uv[i, len(uv[i]) // 2, 1])]}
                            for i in order[:10]],
            "worst_seam_texels": [texel(mid[0]), texel(mid[1])],
        })
        draw = ImageDraw.Draw(img)
        top = set(order[: max(1, len(order) // 20)].tolist())
        for i in order[::-1]:
            colour = (255, 0, 0) if i in top else (0, 255, 255)
            for side in range(2):
                p = [(float(q[0] * w), float((1 - q[1]) * h)) for q in (mesh.uvs[edges[i, 2 * side]],
                                                                       mesh.uvs[edges[i, 2 * side + 1]])]
                draw.line(p, fill=colour, width=max(1, w // 256) if i in top else 1)
    out["seam_image"] = _png(out_dir / f"seams{tag}.png", np.asarray(img, dtype=np.float64) / 255)
    return out


QA_REPORT = Path("qa") / "qa.json"  # where the qa stage writes it, inside a run folder


def read_flags(run_dir: str | Path) -> dict[str, str] | None:
    """``{"overall": level, <flag>: level, ...}`` of a run folder's ``qa/qa.json``; None when there is none
    (or it is not a qa report: a hostile file gives no flags, never an exception)."""
    import json

    path = Path(run_dir) / QA_REPORT
    if not path.is_file() or path.is_symlink():
        return None
    try:
        rep = read_json(path)
        flags = {f: str(rep["flags"][f]) for f in FLAGS}
        overall = str(rep["overall"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if any(v not in LEVELS for v in (*flags.values(), overall)):
        return None
    return {"overall": overall, **flags}


def flags_markdown(flags: dict[str, str] | None) -> list[str]:
    """Markdown lines of a flags table (the per-asset Prefect summary)."""
    if not flags:
        return []
    return ["| qa flag | level |", "|---|---|", *(f"| {k} | {v} |" for k, v in flags.items()), ""]
