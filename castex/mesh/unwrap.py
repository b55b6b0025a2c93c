"""UVs: checks (overlap by rasterizing UV triangles), xatlas unwrapping, tangents.

UV convention (castex/mesh.py): origin bottom-left, v up; texel row = (1 − v)·H,
so row 0 of every image here is the top (v = 1). A texel (row r, column c) has
its centre at u = (c + ½)/W, v = 1 − (r + ½)/H.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from ..config import UnwrapConfig
from ..errors import InputError
from .data import MeshData
from .process import split_vertex_indices, vertex_normals, vertex_slots
from .. import plugins

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- rasterizing
def _uv_coverage_pairs(uvs: np.ndarray, faces: np.ndarray, size: int, batch: int = 1 << 22):
    """Yield (flat texel index ``[N]``, face id ``[N]``) for every texel centre inside a UV triangle.

    A vectorized scanline rasterizer, written by hand because the usual 2-D drawing
    libraries include polygon edges, so two triangles sharing an edge would both
    claim it and read as overlap. Fill rule (top-left, as in Direct3D): a texel
    centre belongs to a triangle when its row centre is in [y_min, y_max) and its
    column centre in [x_left, x_right) of the triangle's span on that row. Edge
    crossings are computed from the edge's endpoints in a canonical order, so two
    triangles sharing an edge get bit-identical crossings and a shared edge is
    covered exactly once. Texels outside the unit square are dropped.
    """
    uv = np.asarray(uvs, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    # texel space: x right, y down (row index); texel (r, c) has its centre at (c + 0.5, r + 0.5)
    xy = np.stack([uv[:, 0] * size, (1.0 - uv[:, 1]) * size], axis=1)
    tri = xy[f]  # [F, 3, 2]
    ok = np.isfinite(tri).all(axis=(1, 2))
    fids = np.nonzero(ok)[0]
    if len(fids) == 0:
        return
    tri = tri[fids]
    ymin, ymax = tri[:, :, 1].min(axis=1), tri[:, :, 1].max(axis=1)
    r0 = np.clip(np.ceil(ymin - 0.5), 0, size).astype(np.int64)
    r1 = np.clip(np.ceil(ymax - 0.5), 0, size).astype(np.int64)  # exclusive
    heights = np.maximum(r1 - r0, 0)
    # edges in canonical endpoint order (by y, then x): identical floats for shared edges
    ea = tri
    eb = tri[:, [1, 2, 0]]
    swap = (eb[..., 1] < ea[..., 1]) | ((eb[..., 1] == ea[..., 1]) & (eb[..., 0] < ea[..., 0]))
    lo_pt = np.where(swap[..., None], eb, ea)  # [F, 3, 2]
    hi_pt = np.where(swap[..., None], ea, eb)
    # faces in batches of about `batch` candidate texels (bounding-box estimate)
    widths_est = np.ceil(tri[:, :, 0].max(axis=1) - tri[:, :, 0].min(axis=1)) + 1
    cost = np.cumsum(heights * widths_est + heights)
    start = 0
    n = len(fids)
    while start < n:
        base = cost[start - 1] if start else 0.0
        stop = max(int(np.searchsorted(cost, base + batch, side="right")), start + 1)
        sl = slice(start, stop)
        h = heights[sl]
        local = np.repeat(np.arange(stop - start), h)  # one entry per (face, row)
        row = r0[sl][local] + (np.arange(len(local)) - np.repeat(np.cumsum(h) - h, h))
        cy = row + 0.5
        a, b = lo_pt[sl][local], hi_pt[sl][local]  # [R, 3, 2]
        crosses = (cy[:, None] >= a[..., 1]) & (cy[:, None] < b[..., 1])  # half-open: each row meets 2 edges
        dy = b[..., 1] - a[..., 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = a[..., 0] + (cy[:, None] - a[..., 1]) * (b[..., 0] - a[..., 0]) / dy
        xl = np.where(crosses, x, np.inf).min(axis=1)
        xr = np.where(crosses, x, -np.inf).max(axis=1)
        c0 = np.clip(np.ceil(xl - 0.5), 0, size)
        c1 = np.clip(np.ceil(xr - 0.5), 0, size)
        good = np.isfinite(xl) & np.isfinite(xr)
        c0 = np.where(good, c0, 0).astype(np.int64)
        c1 = np.where(good, c1, 0).astype(np.int64)
        w = np.maximum(c1 - c0, 0)
        span = np.repeat(np.arange(len(w)), w)
        col = c0[span] + (np.arange(len(span)) - np.repeat(np.cumsum(w) - w, w))
        yield row[span] * size + col, fids[sl][local][span]
        start = stop


def rasterize_uv(uvs: np.ndarray, faces: np.ndarray, size: int) -> np.ndarray:
    """Per-texel face id of the UV layout.

    uvs ``[V, 2]`` (OBJ convention), faces ``[F, 3]`` → ``[size, size]`` int64, the id
    of the face whose UV triangle contains the texel centre, −1 where none does.
    Row 0 is the top of the image (v = 1). Where several faces cover a texel the
    largest face id wins.
    """
    out = np.full(size * size, -1, dtype=np.int64)
    for flat, fid in _uv_coverage_pairs(uvs, faces, size):
        np.maximum.at(out, flat, fid)
    return out.reshape(size, size)


def uv_coverage_counts(uvs: np.ndarray, faces: np.ndarray, size: int) -> np.ndarray:
    """``[size, size]`` int64: how many UV triangles cover each texel centre."""
    counts = np.zeros(size * size, dtype=np.int64)
    for flat, _ in _uv_coverage_pairs(uvs, faces, size):
        counts += np.bincount(flat, minlength=size * size)
    return counts.reshape(size, size)


def uv_overlap(uvs: np.ndarray, faces: np.ndarray, size: int) -> float:
    """Fraction of covered texels that more than one UV triangle covers (0 = no overlap).

    Texels are those of a ``size``×``size`` image; 0.0 when nothing is covered.
    """
    counts = uv_coverage_counts(uvs, faces, size)
    covered = int((counts > 0).sum())
    return float((counts > 1).sum() / covered) if covered else 0.0


def uv_stats(uvs: np.ndarray, faces: np.ndarray, size: int = 512) -> dict[str, float]:
    """coverage (fraction of the unit square covered), overlap (see :func:`uv_overlap`),
    out_of_unit_square (fraction of the total UV triangle area outside [0, 1]², by rasterizing),
    degenerate_uv_faces (zero UV area), finite."""
    uv = np.asarray(uvs, dtype=np.float64)
    finite = bool(np.isfinite(uv).all())
    if not finite:
        return {"coverage": 0.0, "overlap": 0.0, "out_of_unit_square": 1.0, "degenerate_uv_faces": int(len(faces)),
                "finite": False}
    counts = uv_coverage_counts(uv, faces, size)
    covered = int((counts > 0).sum())
    t = uv[faces]
    area = 0.5 * np.abs((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1])
                        - (t[:, 2, 0] - t[:, 0, 0]) * (t[:, 1, 1] - t[:, 0, 1]))
    total = float(area.sum())
    # UV area inside the unit square = texels covered (with multiplicity) / size²
    inside = float(counts.sum()) / float(size * size)
    return {
        "coverage": covered / float(size * size),
        "overlap": float((counts > 1).sum() / covered) if covered else 0.0,
        "out_of_unit_square": float(min(max(1.0 - inside / total, 0.0), 1.0)) if total > 0 else 0.0,
        "degenerate_uv_faces": int((area <= 1e-14).sum()),
        "finite": True,
    }


# --------------------------------------------------------------------------- tangents
def compute_tangents(positions: np.ndarray, faces: np.ndarray, uvs: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Per-vertex tangents with handedness, MikkTSpace-style.

    positions ``[V, 3]``, faces ``[F, 3]``, uvs ``[V, 2]``, normals ``[V, 3]`` unit →
    ``[V, 4]``: xyz unit tangent ⟂ normal pointing along +u, w = ±1 with
    bitangent = w · cross(normal, tangent) pointing along +v (glTF's rule).

    Follows MikkTSpace's recipe: each face's tangent dP/du is projected into the
    vertex's tangent plane, normalised, and accumulated weighted by the corner
    angle; the result is re-orthogonalised (Gram–Schmidt). Written by hand because
    the Python binding of MikkTSpace on PyPI ships only as a source package that
    needs a C compiler and Cython. Difference from the C library: it splits a
    vertex whose faces disagree in handedness or do not form one edge-connected
    fan; castex keeps the vertex (topology is fixed), and takes the sign of the
    accumulated bitangent. tests/test_unwrap.py checks this against Blender's
    MikkTSpace (``calc_tangents``): on Spot every other corner agrees within 0.1°.
    """
    p = np.asarray(positions, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    uv = np.asarray(uvs, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    tp, tuv = p[f], uv[f]
    e1, e2 = tp[:, 1] - tp[:, 0], tp[:, 2] - tp[:, 0]
    d1, d2 = tuv[:, 1] - tuv[:, 0], tuv[:, 2] - tuv[:, 0]
    r = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    good = np.abs(r) > 1e-20
    inv = np.where(good, 1.0 / np.where(good, r, 1.0), 0.0)
    ft = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * inv[:, None]  # dP/du
    fb = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * inv[:, None]  # dP/dv
    tan = np.zeros_like(p)
    bit = np.zeros_like(p)
    for k in range(3):
        vi = f[:, k]
        nk = n[vi]
        # corner angle between the edges projected into the vertex's tangent plane
        a = tp[:, (k + 1) % 3] - tp[:, k]
        b = tp[:, (k + 2) % 3] - tp[:, k]
        a = a - nk * np.einsum("ij,ij->i", a, nk)[:, None]
        b = b - nk * np.einsum("ij,ij->i", b, nk)[:, None]
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        t = ft - nk * np.einsum("ij,ij->i", ft, nk)[:, None]
        t_len = np.linalg.norm(t, axis=1, keepdims=True)
        t = np.where(t_len > 1e-300, t / np.maximum(t_len, 1e-300), 0.0)
        w = (angle * good)[:, None]
        np.add.at(tan, vi, t * w)
        bb = fb - nk * np.einsum("ij,ij->i", fb, nk)[:, None]
        bb_len = np.linalg.norm(bb, axis=1, keepdims=True)
        bb = np.where(bb_len > 1e-300, bb / np.maximum(bb_len, 1e-300), 0.0)
        np.add.at(bit, vi, bb * w)
    # Gram–Schmidt against the normal
    tan = tan - n * np.einsum("ij,ij->i", tan, n)[:, None]
    length = np.linalg.norm(tan, axis=1)
    missing = length < 1e-12
    if missing.any():  # no usable UV triangle at this vertex: any direction ⟂ normal
        nm = n[missing]
        helper = np.where(np.abs(nm[:, 0:1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        alt = helper - nm * np.einsum("ij,ij->i", helper, nm)[:, None]
        tan[missing] = alt
        length = np.linalg.norm(tan, axis=1)
    tan = tan / length[:, None]
    sign = np.where(np.einsum("ij,ij->i", np.cross(n, tan), bit) < 0, -1.0, 1.0)
    return np.concatenate([tan, sign[:, None]], axis=1)


# --------------------------------------------------------------------------- checks
def check_input_uvs(mesh: MeshData, cfg: UnwrapConfig, size: int = 512) -> dict[str, Any]:
    """Can the input UVs be kept? → {"usable": bool, "reasons": [...], **uv_stats}."""
    reasons: list[str] = []
    if mesh.uvs is None:
        if mesh.meta.get("uvs_dropped"):
            return {"usable": False, "reasons": [mesh.meta["uvs_dropped"]]}
        uv_faces = mesh.meta.get("uv_faces", 0)
        return {"usable": False, "reasons": [f"no UVs on every face ({uv_faces} of {mesh.num_faces} faces have UVs)"]}
    finite_faces = np.isfinite(mesh.uvs[mesh.faces]).all(axis=(1, 2))
    if mesh.meta.get("uvs_partial") and not finite_faces.all():  # the file gave some faces no UVs
        return {"usable": False, "reasons": [
            f"no UVs on every face ({int(finite_faces.sum())} of {mesh.num_faces} faces have UVs)"]}
    stats = uv_stats(mesh.uvs, mesh.faces, size)
    if not stats["finite"]:
        reasons.append("UVs contain NaN/inf")
    else:
        if stats["degenerate_uv_faces"] == mesh.num_faces:
            reasons.append("every UV triangle has zero area")
        elif stats["degenerate_uv_faces"] > 0.01 * mesh.num_faces:
            reasons.append(f"{stats['degenerate_uv_faces']} of {mesh.num_faces} UV triangles have zero area")
        if stats["out_of_unit_square"] > 0.01:
            reasons.append(f"{stats['out_of_unit_square']:.1%} of the UV area lies outside [0,1]² (tiled/UDIM UVs)")
        if stats["overlap"] > cfg.max_overlap:
            reasons.append(f"UV overlap {stats['overlap']:.2%} exceeds unwrap.max_overlap={cfg.max_overlap:.2%}")
    materials = mesh.meta.get("material_names") or []
    if len(materials) > 1 and mesh.face_materials is None:  # several UV sets in one atlas (merge_materials)
        reasons.append(f"{len(materials)} materials/UV sets ({', '.join(materials)}) are merged into one atlas")
    return {"usable": not reasons, "reasons": reasons, **stats}


# --------------------------------------------------------------------------- materials
def split_vertices_by_material(mesh: MeshData) -> tuple[MeshData, np.ndarray]:
    """Copy every vertex used by faces of several materials once per material (UVs are per
    vertex and each material has its own). → (mesh, ``[V']`` source vertex of each vertex);
    the mesh itself (source = arange) when no vertex is shared."""
    if mesh.face_materials is None:
        return mesh, np.arange(mesh.num_vertices)
    faces, src = split_vertex_indices(mesh.faces, mesh.face_materials, mesh.num_vertices)
    if len(src) == mesh.num_vertices:
        return mesh, src
    pick = lambda a: None if a is None else a[src]  # noqa: E731
    return MeshData(positions=mesh.positions[src], faces=faces, uvs=pick(mesh.uvs), normals=pick(mesh.normals),
                    tangents=pick(mesh.tangents), to_original=mesh.to_original, textures=dict(mesh.textures),
                    meta=dict(mesh.meta), face_materials=mesh.face_materials,
                    material_textures=[dict(t) for t in mesh.material_textures]).carry_attributes(mesh, src), src


# --------------------------------------------------------------------------- xatlas
def default_padding(texture_size: int) -> int:
    """Chart padding in texels: 2 at 512², 4 at 1K, 8 at 2K, 16 at 4K (≈ texture_size/256).

    Enough that the export's gutter dilation and an engine's lower mips do not
    mix neighbouring charts.
    """
    return max(2, int(texture_size) // 256)


def xatlas_unwrap(positions: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None,
                  texture_size: int = 1024, padding: int | None = None) -> dict[str, Any]:
    """Unwrap with xatlas, packing into one ``texture_size``² atlas.

    → {"vmapping": ``[V']`` input vertex of each output vertex, "faces": ``[F, 3]``
    (same face order), "uvs": ``[V', 2]`` OBJ convention, "charts", "utilization",
    "atlas_size", "padding", "seconds"}.
    """
    import xatlas

    pad = default_padding(texture_size) if padding is None else int(padding)
    size = int(texture_size)
    pos32 = np.ascontiguousarray(positions, dtype=np.float32)
    idx32 = np.ascontiguousarray(faces, dtype=np.uint32)
    nrm32 = None if normals is None else np.ascontiguousarray(normals, dtype=np.float32)

    def generate(texels_per_unit: float):
        atlas = xatlas.Atlas()
        atlas.add_mesh(pos32, idx32, nrm32)
        pack = xatlas.PackOptions()
        pack.resolution = size
        pack.texels_per_unit = float(texels_per_unit)
        pack.padding = pad
        pack.bilinear = True
        atlas.generate(xatlas.ChartOptions(), pack)
        return atlas

    t0 = time.perf_counter()
    # xatlas with texels_per_unit = 0 only *approximates* the resolution (the atlas
    # may be e.g. 1895x968 for 1024); estimate the scale, then pack into exactly
    # size x size, shrinking the scale until everything fits in one atlas.
    atlas = generate(0.0)
    tpu = atlas.texels_per_unit * size / np.sqrt(float(atlas.width) * float(atlas.height)) * 0.97
    tries = 0
    while True:
        atlas = generate(tpu)
        tries += 1
        if atlas.atlas_count == 1 or tries >= 6:
            break
        tpu *= 0.92
    seconds = time.perf_counter() - t0
    vmapping, indices, uvs = atlas[0]
    # xatlas's uv origin is the top-left texel (y down); castex's is bottom-left
    uvs = np.asarray(uvs, dtype=np.float64).copy()
    uvs[:, 1] = 1.0 - uvs[:, 1]
    util = atlas.utilization
    return {
        "vmapping": np.asarray(vmapping, dtype=np.int64),
        "faces": np.asarray(indices, dtype=np.int64),
        "uvs": uvs,
        "charts": int(atlas.chart_count),
        "atlases": int(atlas.atlas_count),
        "utilization": float(np.mean(util)) if np.size(util) else 0.0,
        "atlas_size": [int(atlas.width), int(atlas.height)],
        "padding": pad,
        "texels_per_unit": float(atlas.texels_per_unit),
        "pack_attempts": tries + 1,
        "seconds": seconds,
    }


# --------------------------------------------------------------------------- the stage's work
def unwrap_mesh(mesh: MeshData, cfg: UnwrapConfig, texture_size: int) -> tuple[MeshData, dict[str, Any]]:
    """Keep the input UVs or make new ones (``cfg.mode``), then compute tangents.

    keep: use the input UVs (error if missing or non-finite; warnings for other
    problems); xatlas: always unwrap; auto: keep when :func:`check_input_uvs`
    finds them usable, else unwrap. Keeping leaves vertices and faces untouched.
    Several materials (``mesh.face_materials``): one texture set per material, each
    decided and unwrapped on its own (:func:`unwrap_per_material`), unless
    ``cfg.merge_materials``: all faces in one atlas, ``face_materials`` None.
    → (mesh with uvs and tangents on every vertex, JSON-able report).
    """
    sources = mesh.face_sources  # every path keeps the face order: the node tree's source per face carries over
    if mesh.face_materials is not None and mesh.num_materials > 1:
        if not cfg.merge_materials:
            out, report = unwrap_per_material(mesh, cfg, texture_size)
            out.face_sources = sources
            return out, report
        mesh = MeshData(positions=mesh.positions, faces=mesh.faces, uvs=mesh.uvs, normals=mesh.normals,
                        tangents=mesh.tangents, to_original=mesh.to_original, textures={},
                        meta=dict(mesh.meta)).carry_attributes(mesh)
    out, report = _unwrap_one(mesh, cfg, texture_size)
    report["merge_materials"] = bool(cfg.merge_materials)
    out.face_sources = sources
    return out, report


def _unwrap_one(mesh: MeshData, cfg: UnwrapConfig, texture_size: int) -> tuple[MeshData, dict[str, Any]]:
    """:func:`unwrap_mesh` for one texture set (one material, or all merged into one atlas)."""
    src = mesh.meta.get("source")
    check = check_input_uvs(mesh, cfg)
    report: dict[str, Any] = {"mode": cfg.mode, "texture_size": int(texture_size),
                              "input_uv_check": check, "warnings": []}
    if cfg.mode == "keep" or (cfg.mode == "auto" and check["usable"]):
        if mesh.uvs is None or not np.isfinite(mesh.uvs).all():
            raise InputError(
                "--uv keep: the mesh has no usable UVs (" + "; ".join(check["reasons"]) + ")",
                path=src, hint="use --uv auto or --uv xatlas to unwrap it",
            )
        if cfg.mode == "keep" and check["reasons"]:
            report["warnings"].extend(f"keeping the input UVs although: {r}" for r in check["reasons"])
        out = MeshData(positions=mesh.positions, faces=mesh.faces, uvs=mesh.uvs, normals=mesh.normals,
                       to_original=mesh.to_original, textures=dict(mesh.textures),
                       meta=dict(mesh.meta)).carry_attributes(mesh)
        report["uv_source"] = "input"
        report["utilization"] = check.get("coverage")
    else:
        if cfg.mode == "auto":
            report["reason_for_xatlas"] = check["reasons"]
        unwrapper = plugins.get("unwrapper", "xatlas")  # the registry's (a plugin may replace it)
        res = unwrapper(mesh.positions, mesh.faces, mesh.normals, texture_size, cfg.padding_texels)
        vm = res["vmapping"]
        meta = dict(mesh.meta)
        # the input's textures belong to the old UVs: they do not fit the new atlas
        if mesh.textures:
            report["warnings"].append(
                f"input textures ({', '.join(mesh.textures)}) dropped: they belong to the replaced UVs")
        meta["unwrap_source_vertex"] = vm.tolist()
        out = MeshData(positions=mesh.positions[vm], faces=res["faces"], uvs=res["uvs"],
                       normals=None if mesh.normals is None else mesh.normals[vm],
                       to_original=mesh.to_original, textures={}, meta=meta).carry_attributes(mesh, vm)
        report["uv_source"] = "xatlas"
        report["xatlas"] = {k: res[k] for k in ("charts", "atlases", "utilization", "atlas_size", "padding",
                                                  "texels_per_unit", "pack_attempts", "seconds")}
        report["utilization"] = res["utilization"]
        if len(mesh.meta.get("material_names") or []) > 1:
            report["merged_materials"] = mesh.meta["material_names"]
            report["warnings"].append(
                f"{len(mesh.meta['material_names'])} materials merged into one UV atlas "
                f"({', '.join(mesh.meta['material_names'])})")
        if res["atlases"] != 1:
            report["warnings"].append(f"xatlas produced {res['atlases']} atlases; only the first is used")
    if out.normals is None:
        out.normals = vertex_normals(out.positions, out.faces)
    out.tangents = compute_tangents(out.positions, out.faces, out.uvs, out.normals)
    final = uv_stats(out.uvs, out.faces, size=min(int(texture_size), 1024))
    report["final_uv"] = final
    report["vertices"] = out.num_vertices
    report["faces"] = out.num_faces
    report["vertex_count_kept"] = report["uv_source"] == "input"
    out.meta["unwrap"] = {"uv_source": report["uv_source"], "mode": cfg.mode}
    return out, report


def _udim_warning(name: str, reasons: list[str]) -> str | None:
    tiled = [r for r in reasons if "outside [0,1]²" in r]
    if not tiled:
        return None
    return (f"material {name!r}: {tiled[0]}: its tiles are re-unwrapped into one [0,1]² texture set for the "
            "material (castex trains one set per material, not one per UDIM tile)")


def unwrap_per_material(mesh: MeshData, cfg: UnwrapConfig, texture_size: int) -> tuple[MeshData, dict[str, Any]]:
    """One texture set per material: each material's faces keep their UVs (``cfg.mode``, judged
    on that material's faces alone) or are unwrapped by xatlas into their own [0, 1]² atlas.

    Vertices shared by two materials are split first (:func:`split_vertices_by_material`).
    Face order is kept; when every material keeps its UVs the vertices are kept too, else
    vertices are grouped by material (``meta["unwrap_source_vertex"]``: the input vertex of
    each). Material textures are kept for materials whose UVs are kept. The report lists,
    per material, ``uv_source`` (input / xatlas) and why.
    """
    src = mesh.meta.get("source")
    count = mesh.num_materials
    names = list(mesh.meta.get("material_names") or [])
    names += [f"material_{m}" for m in range(len(names), count)]
    split, split_src = split_vertices_by_material(mesh)
    fmat = split.face_materials
    input_sets = split.texture_sets()
    report: dict[str, Any] = {"mode": cfg.mode, "texture_size": int(texture_size), "merge_materials": False,
                              "materials": [], "warnings": []}
    if len(split_src) != mesh.num_vertices:
        report["split_vertices"] = int(len(split_src) - mesh.num_vertices)
    blocks: list[tuple[np.ndarray, np.ndarray]] = []  # per material: (vertex of `split`, uvs)
    faces = np.empty_like(split.faces)
    textures: list[dict[str, np.ndarray]] = []
    offset = 0
    for m in range(count):
        fidx = np.nonzero(fmat == m)[0]
        entry: dict[str, Any] = {"slot": m, "name": names[m], "faces": int(len(fidx))}
        report["materials"].append(entry)
        if not len(fidx):
            entry.update(uv_source=None, reasons=["no faces use this material"])
            textures.append({})
            continue
        used, local = np.unique(split.faces[fidx], return_inverse=True)
        local = local.reshape(-1, 3)
        sub_uvs = None if split.uvs is None else split.uvs[used]
        sub_meta = {"source": src, "uv_faces": 0}
        if sub_uvs is not None:
            sub_meta["uv_faces"] = int(np.isfinite(sub_uvs[local]).all(axis=(1, 2)).sum())
            if split.meta.get("uvs_partial"):
                sub_meta["uvs_partial"] = True
                if not sub_meta["uv_faces"]:  # the file gave this material no UVs
                    sub_uvs = None
        if split.meta.get("uvs_dropped"):
            sub_meta["uvs_dropped"] = split.meta["uvs_dropped"]
        sub = MeshData(positions=split.positions[used], faces=local,
                       uvs=sub_uvs,
                       normals=None if split.normals is None else split.normals[used], meta=sub_meta)
        check = check_input_uvs(sub, cfg)
        entry["input_uv_check"] = check
        if cfg.mode == "keep" or (cfg.mode == "auto" and check["usable"]):
            if sub.uvs is None or not np.isfinite(sub.uvs).all():
                raise InputError(
                    f"--uv keep: material {names[m]!r} has no usable UVs (" + "; ".join(check["reasons"]) + ")",
                    path=src, hint="use --uv auto or --uv xatlas to unwrap it (or --merge-materials for one atlas)")
            if cfg.mode == "keep" and check["reasons"]:
                report["warnings"].extend(f"material {names[m]!r}: keeping the input UVs although: {r}"
                                          for r in check["reasons"])
            entry.update(uv_source="input", why="mode keep" if cfg.mode == "keep" else "the input UVs are usable")
            blocks.append((used, sub.uvs))
            faces[fidx] = local + offset
            textures.append(dict(input_sets[m]))
        else:
            res = plugins.get("unwrapper", "xatlas")(sub.positions, sub.faces, sub.normals, texture_size,
                                                     cfg.padding_texels)
            entry.update(uv_source="xatlas", why="mode xatlas" if cfg.mode == "xatlas" else check["reasons"],
                         xatlas={k: res[k] for k in ("charts", "atlases", "utilization", "atlas_size", "padding",
                                                     "texels_per_unit", "pack_attempts", "seconds")})
            if cfg.mode == "auto" and (udim := _udim_warning(names[m], check["reasons"])):
                report["warnings"].append(udim)
            if input_sets[m]:
                report["warnings"].append(f"material {names[m]!r}: input textures ({', '.join(input_sets[m])}) "
                                          "dropped: they belong to the replaced UVs")
            if res["atlases"] != 1:
                report["warnings"].append(f"material {names[m]!r}: xatlas produced {res['atlases']} atlases; "
                                          "only the first is used")
            blocks.append((used[res["vmapping"]], res["uvs"]))
            faces[fidx] = res["faces"] + offset
            textures.append({})
        offset += len(blocks[-1][0])
    kept = all(e["uv_source"] in ("input", None) for e in report["materials"])
    meta = dict(split.meta)
    if kept and all(len(b[0]) for b in blocks):
        vsel = np.concatenate([b[0] for b in blocks])
    else:
        vsel = None
    if vsel is not None and np.array_equal(np.sort(vsel), np.arange(split.num_vertices)) and split.uvs is not None:
        # every material kept its UVs: vertices and faces stay as they are
        out = MeshData(positions=split.positions, faces=split.faces, uvs=split.uvs, normals=split.normals,
                       to_original=split.to_original, meta=meta, face_materials=fmat,
                       material_textures=textures).carry_attributes(split)
    else:
        vsel = np.concatenate([b[0] for b in blocks])
        meta["unwrap_source_vertex"] = split_src[vsel].tolist()
        out = MeshData(positions=split.positions[vsel], faces=faces, uvs=np.concatenate([b[1] for b in blocks]),
                       normals=None if split.normals is None else split.normals[vsel],
                       to_original=split.to_original, meta=meta, face_materials=fmat,
                       material_textures=textures).carry_attributes(split, vsel)
    sources = {e["uv_source"] for e in report["materials"]} - {None}
    report["uv_source"] = sources.pop() if len(sources) == 1 else "mixed"
    if out.normals is None:
        out.normals = vertex_normals(out.positions, out.faces)
    out.tangents = compute_tangents(out.positions, out.faces, out.uvs, out.normals)
    stats_size = min(int(texture_size), 1024)
    for e in report["materials"]:
        if e["faces"]:
            e["final_uv"] = uv_stats(out.uvs, out.faces[fmat == e["slot"]], size=stats_size)
    # the training strip's UVs (castex.materials.strip_uvs, not imported: it pulls in the renderer)
    strip = out.uvs.copy()
    strip[:, 0] = (vertex_slots(out.faces, fmat, out.num_vertices) + strip[:, 0]) / count
    report["final_uv"] = uv_stats(strip, out.faces, size=stats_size)
    report["vertices"] = out.num_vertices
    report["faces"] = out.num_faces
    report["vertex_count_kept"] = out.num_vertices == mesh.num_vertices and "unwrap_source_vertex" not in meta
    report["utilization"] = float(np.mean([e["final_uv"]["coverage"] for e in report["materials"] if e["faces"]]))
    out.meta["unwrap"] = {"uv_source": report["uv_source"], "mode": cfg.mode, "merge_materials": False,
                          "materials": [{"name": e["name"], "uv_source": e["uv_source"]} for e in report["materials"]]}
    return out, report
