"""Mesh clean-up, normals, normalization and topology statistics (preprocess stage).

Clean-up runs in pymeshlab. Every vertex and face carries its original index
through pymeshlab (as vertex/face "quality"), so after the filters the
surviving vertices are put back in their original order and their UVs are
looked up by index: removing duplicate/null faces and unreferenced vertices
never reorders or re-values what is kept.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ..config import MeshConfig
from ..errors import InputError
from .data import MeshData

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- normals
def vertex_normals(positions: np.ndarray, faces: np.ndarray, weld: bool = True) -> np.ndarray:
    """Angle-weighted vertex normals (Thürmer & Wüthrich 1998).

    positions ``[V, 3]``, faces ``[F, 3]`` (counter-clockwise front) → ``[V, 3]`` unit.
    Each face adds its unit normal times its corner angle at the vertex, so the
    result does not depend on how a surface is triangulated. With ``weld`` the
    copies of a vertex at a UV seam (same position) share one normal, so seams do
    not show as creases. Vertices touched only by degenerate faces (or none) get +Z.
    """
    p = np.asarray(positions, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if weld:
        uniq, inverse = np.unique(p, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        return vertex_normals(uniq, inverse[f], weld=False)[inverse]
    tri = p[f]  # [F, 3, 3]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn_len = np.linalg.norm(fn, axis=1, keepdims=True)
    fn = np.where(fn_len > 0, fn / np.maximum(fn_len, 1e-300), 0.0)
    normals = np.zeros_like(p)
    for k in range(3):
        e1 = tri[:, (k + 1) % 3] - tri[:, k]
        e2 = tri[:, (k + 2) % 3] - tri[:, k]
        l1 = np.linalg.norm(e1, axis=1)
        l2 = np.linalg.norm(e2, axis=1)
        cos = np.einsum("ij,ij->i", e1, e2) / np.maximum(l1 * l2, 1e-300)
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        np.add.at(normals, f[:, k], fn * angle[:, None])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    out = np.where(length > 1e-300, normals / np.maximum(length, 1e-300), np.array([0.0, 0.0, 1.0]))
    return out


def split_vertex_indices(faces: np.ndarray, face_materials: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """One vertex copy per (vertex, material) pair: faces ``[F, 3]``, face_materials ``[F]`` →
    (faces ``[F, 3]`` into the new vertices, ``[V']`` source vertex of each new vertex).

    New vertices are ordered by source vertex, then material, so a mesh whose
    vertices each belong to one material maps to itself (source = arange);
    unused vertices are kept.
    """
    faces = np.asarray(faces, dtype=np.int64)
    corner_mat = np.repeat(np.asarray(face_materials, dtype=np.int64), 3)
    unused = np.setdiff1d(np.arange(num_vertices), faces.reshape(-1))
    pairs = np.concatenate([np.stack([faces.reshape(-1), corner_mat], axis=1),
                            np.stack([unused, np.full(len(unused), -1)], axis=1)])
    uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)  # sorted by vertex, then material
    inverse = inverse.reshape(-1)
    return inverse[:faces.size].reshape(-1, 3), uniq[:, 0].copy()


def vertex_slots(faces: np.ndarray, face_materials: np.ndarray, num_vertices: int) -> np.ndarray:
    """``[V]`` material slot of each vertex of a mesh split by :func:`split_vertex_indices` (unused: 0).
    (:func:`castex.materials.vertex_materials` also checks that no vertex is shared.)"""
    out = np.zeros(num_vertices, dtype=np.int64)
    out[np.asarray(faces).reshape(-1)] = np.repeat(np.asarray(face_materials, dtype=np.int64), 3)
    return out


def corner_normals(positions: np.ndarray, faces: np.ndarray, *, angle_deg: float = 180.0,
                   smooth_groups: np.ndarray | None = None) -> np.ndarray:
    """Angle-weighted normal of every face corner, smoothed only across soft edges.

    positions ``[V, 3]``, faces ``[F, 3]`` → ``[F, 3, 3]`` unit. A corner averages (weighted
    by corner angle, as :func:`vertex_normals`) the faces around its *position* (UV-seam
    copies welded) that lie on the same smooth surface as its own face: with
    ``smooth_groups`` ``[F]`` the faces of the same non-zero group (group 0 = flat: the face
    alone, OBJ ``s off``); else the faces whose normal is within ``angle_deg`` of its own
    face's (three.js ``toCreasedNormals``; Blender's Smooth by Angle compares the two faces of
    an edge, which agrees except on fans that bend gradually). Hand-written: trimesh's
    ``smooth_shaded`` merges by angle but drops UVs, pymeshlab has no per-wedge angle split.
    """
    p = np.asarray(positions, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    _, weld = np.unique(p, axis=0, return_inverse=True)
    w = weld.reshape(-1)[f].reshape(-1)  # [C] welded vertex per corner (C = 3F, corner c = face c // 3)
    tri = p[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn_len = np.linalg.norm(fn, axis=1, keepdims=True)
    fn = np.where(fn_len > 0, fn / np.maximum(fn_len, 1e-300), 0.0)
    angle = np.empty((len(f), 3))
    for k in range(3):
        e1, e2 = tri[:, (k + 1) % 3] - tri[:, k], tri[:, (k + 2) % 3] - tri[:, k]
        cos = np.einsum("ij,ij->i", e1, e2) / np.maximum(np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
        angle[:, k] = np.arccos(np.clip(cos, -1.0, 1.0))
    face_of = np.repeat(np.arange(len(f)), 3)
    weighted = fn[face_of] * angle.reshape(-1, 1)  # [C, 3]
    # every (corner, corner at the same welded position) pair: sum over positions of valence²
    order = np.argsort(w, kind="stable")
    counts = np.bincount(w, minlength=int(w.max()) + 1)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    n_of = counts[w[order]]
    first = np.repeat(np.arange(len(order)), n_of)
    base = np.repeat(start[w[order]], n_of)
    offset = np.arange(len(first)) - np.repeat(np.cumsum(n_of) - n_of, n_of)
    a, b = order[first], order[base + offset]  # corner a gathers corner b
    fa, fb = face_of[a], face_of[b]
    if smooth_groups is not None:
        g = np.asarray(smooth_groups, dtype=np.int64).reshape(-1)
        keep = (fa == fb) | ((g[fa] == g[fb]) & (g[fa] != 0))
    else:
        cos_limit = np.cos(np.deg2rad(float(angle_deg))) - 1e-9
        keep = (fa == fb) | (np.einsum("ij,ij->i", fn[fa], fn[fb]) >= cos_limit)
    out = np.zeros((len(w), 3))
    for k in range(3):
        out[:, k] = np.bincount(a[keep], weights=weighted[b[keep], k], minlength=len(w))
    length = np.linalg.norm(out, axis=1, keepdims=True)
    fallback = np.where(np.linalg.norm(fn[face_of], axis=1, keepdims=True) > 0, fn[face_of], [0.0, 0.0, 1.0])
    return np.where(length > 1e-300, out / np.maximum(length, 1e-300), fallback).reshape(-1, 3, 3)


def split_by_corner_normals(faces: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One vertex per distinct (vertex, corner normal): a hard edge becomes two vertices.

    faces ``[F, 3]``, normals ``[F, 3, 3]`` per corner → (faces ``[F, 3]`` into the new
    vertices, ``[V']`` source vertex of each new vertex (ascending: the input's order, each
    vertex repeated once per distinct normal), ``[V', 3]`` normals). Corner normals equal
    to 1e-6 are one vertex.
    """
    vid = np.asarray(faces, dtype=np.int64).reshape(-1)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    key = np.concatenate([vid[:, None].astype(np.float64), np.rint(n * 1e6)], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return inverse.reshape(-1, 3).astype(np.int64), vid[first], n[first]


# --------------------------------------------------------------------------- normalize
def normalize_mesh(mesh: MeshData, target_extent: float = 2.0) -> MeshData:
    """Centre the bounding box at the origin and scale its largest extent to ``target_extent``.

    Returns a new :class:`MeshData` (same vertex order, UVs, textures, faces) whose
    ``to_original`` composes the old one with the inverse of this map, so
    ``result.original_positions()`` equals ``mesh.original_positions()``.
    Normals are unchanged (a uniform scale + translation does not rotate them).
    """
    p = mesh.positions
    lo, hi = p.min(axis=0), p.max(axis=0)
    extent = float((hi - lo).max())
    if not np.isfinite(extent) or extent <= 0:
        src = mesh.meta.get("source")
        raise InputError("the mesh has zero size (all vertices at one point)", path=src,
                         hint="check the export; there is nothing to texture")
    centre = (lo + hi) / 2.0
    scale = target_extent / extent
    forward = np.diag([scale, scale, scale, 1.0])
    forward[:3, 3] = -centre * scale  # x' = s (x - c)
    inverse = np.diag([1.0 / scale] * 3 + [1.0])
    inverse[:3, 3] = centre  # x = x'/s + c
    meta = dict(mesh.meta)
    meta["normalize"] = {"centre": centre.tolist(), "scale": scale, "target_extent": target_extent}
    return MeshData(
        positions=(p - centre) * scale,
        faces=mesh.faces.copy(),
        uvs=None if mesh.uvs is None else mesh.uvs.copy(),
        normals=None if mesh.normals is None else mesh.normals.copy(),
        tangents=None if mesh.tangents is None else mesh.tangents.copy(),
        to_original=mesh.to_original @ inverse,
        textures=dict(mesh.textures),
        meta=meta,
        face_materials=None if mesh.face_materials is None else mesh.face_materials.copy(),
        material_textures=[dict(t) for t in mesh.material_textures],
        face_sources=None if mesh.face_sources is None else mesh.face_sources.copy(),
    ).carry_attributes(mesh)


# --------------------------------------------------------------------------- topology
def weld_by_position(positions: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces re-indexed onto unique positions (UV-seam copies joined).

    → (unique positions ``[U, 3]``, faces ``[F, 3]`` into them). Exact equality: the
    seam copies of an OBJ/glTF vertex have bit-identical coordinates.
    """
    uniq, inverse = np.unique(positions, axis=0, return_inverse=True)
    return uniq, inverse.reshape(-1)[faces]


def topology_stats(positions: np.ndarray, faces: np.ndarray) -> dict[str, Any]:
    """Topology of the surface, with UV-seam copies welded by position.

    → watertight (every edge shared by exactly two faces, consistently oriented),
    components (face-connected), boundary_edges, non_manifold_edges (> 2 faces),
    euler_characteristic V − E + F, genus (2 − χ)/2 for a closed manifold single
    component (else None), degenerate_faces, duplicate_faces.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    upos, f = weld_by_position(positions, faces)
    tri = upos[f]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    degenerate = int(((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2]) | (area2 == 0)).sum())
    duplicate = int(len(f) - len(np.unique(np.sort(f, axis=1), axis=0)))
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    edges, counts = np.unique(undirected, axis=0, return_counts=True)
    boundary = int((counts == 1).sum())
    non_manifold = int((counts > 2).sum())
    # consistent orientation: each directed edge appears once
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    oriented = bool((dcounts == 1).all())
    used = np.unique(f)
    v_count = len(used)
    chi = int(v_count - len(edges) + len(f))
    # face adjacency through shared edges → components
    fid = np.tile(np.arange(len(f)), 3)
    _, edge_of = np.unique(undirected, axis=0, return_inverse=True)
    edge_of = edge_of.reshape(-1)
    inc = sp.coo_matrix((np.ones(len(fid)), (fid, edge_of)), shape=(len(f), len(edges))).tocsr()
    adj = inc @ inc.T
    n_comp, _ = connected_components(adj, directed=False)
    watertight = boundary == 0 and non_manifold == 0 and oriented
    genus = (2 - chi) // 2 if (watertight and n_comp == 1 and (2 - chi) % 2 == 0) else None
    return {
        "watertight": bool(watertight),
        "components": int(n_comp),
        "boundary_edges": boundary,
        "non_manifold_edges": non_manifold,
        "consistently_oriented": oriented,
        "euler_characteristic": chi,
        "genus": genus,
        "degenerate_faces": degenerate,
        "duplicate_faces": duplicate,
        "welded_vertices": int(v_count),
        "edges": int(len(edges)),
    }


# --------------------------------------------------------------------------- clean-up
def preprocess_mesh(mesh: MeshData, cfg: MeshConfig) -> tuple[MeshData, dict[str, Any]]:
    """Clean, optionally repair/decimate, keep (or compute) normals and normalize.

    The file's normals are kept with their hard-edge splits; a file without normals
    gets :func:`corner_normals` (OBJ smoothing groups, else ``cfg.smooth_angle_deg``) and a
    vertex per distinct corner normal (:func:`split_by_corner_normals`).
    → (normalized mesh with ``to_original`` set and unit ``normals``,
    JSON-able report of what each step changed). Raises :class:`InputError` when
    the mesh exceeds ``cfg.max_faces`` (suggesting ``mesh.decimate_to``) or has no
    faces left after cleaning.
    """
    import pymeshlab

    src = mesh.meta.get("source")
    report: dict[str, Any] = {"input": {"vertices": mesh.num_vertices, "faces": mesh.num_faces}, "warnings": []}
    limit = cfg.max_faces
    if mesh.num_faces > limit and (cfg.decimate_to is None or cfg.decimate_to > limit):
        raise InputError(
            f"has {mesh.num_faces} faces, more than mesh.max_faces={limit}",
            path=src,
            hint=f"decimate it: --set mesh.decimate_to={limit} (or raise --set mesh.max_faces=N)",
        )
    if not np.isfinite(mesh.positions).all():
        raise InputError("has NaN/inf vertex coordinates", path=src, hint="fix the mesh and re-export it")

    uvs = mesh.uvs
    meta = dict(mesh.meta)
    if uvs is not None and not np.isfinite(uvs).all() and not meta.get("uvs_partial"):
        bad = int((~np.isfinite(uvs).all(axis=1)).sum())
        msg = f"{bad} of {len(uvs)} input UVs are NaN/inf; the input UVs are dropped (the unwrap stage will run xatlas)"
        report["warnings"].append(msg)
        meta["uvs_dropped"] = msg
        meta["uv_faces"] = 0
        uvs = None

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(
        vertex_matrix=mesh.positions,
        face_matrix=mesh.faces.astype(np.int32),
        v_scalar_array=np.arange(mesh.num_vertices, dtype=np.float64),
        f_scalar_array=np.arange(mesh.num_faces, dtype=np.float64),
    ))
    steps: dict[str, Any] = {}

    def count() -> tuple[int, int]:
        m = ms.current_mesh()
        return m.vertex_number(), m.face_number()

    def step(name: str, fn, **kw) -> None:
        before = count()
        fn(**kw)
        after = count()
        steps[name] = {"vertices_removed": before[0] - after[0], "faces_removed": before[1] - after[1]}

    step("remove_duplicate_faces", ms.meshing_remove_duplicate_faces)
    step("remove_null_faces", ms.meshing_remove_null_faces)
    step("remove_unreferenced_vertices", ms.meshing_remove_unreferenced_vertices)
    merged_by_pymeshlab = False
    file_normals = mesh.normals
    if cfg.merge_close_vertices and uvs is None and file_normals is None:
        # no UVs to keep: weld vertices closer than a fraction of the bbox diagonal
        step("merge_close_vertices", ms.meshing_merge_close_vertices,
             threshold=pymeshlab.PercentageValue(cfg.merge_threshold * 100.0))
        merged_by_pymeshlab = True
        ms.meshing_remove_null_faces()
        ms.meshing_remove_duplicate_faces()
    if cfg.repair_non_manifold:
        step("repair_non_manifold_edges", ms.meshing_repair_non_manifold_edges)
        step("repair_non_manifold_vertices", ms.meshing_repair_non_manifold_vertices)
        ms.meshing_remove_unreferenced_vertices()

    m = ms.current_mesh()
    if m.face_number() == 0:
        raise InputError(
            f"no faces left after cleaning (all {mesh.num_faces} faces were duplicate or zero-area)",
            path=src, hint="the mesh has no usable surface; check the export",
        )
    pos = m.vertex_matrix().astype(np.float64)
    fac = m.face_matrix().astype(np.int64)
    vsrc = np.rint(m.vertex_scalar_array()).astype(np.int64)
    fsrc = np.rint(m.face_scalar_array()).astype(np.int64)
    # back to the input's order (filters only delete / append; make that explicit)
    vorder = np.argsort(vsrc, kind="stable")
    vrank = np.empty_like(vorder)
    vrank[vorder] = np.arange(len(vorder))
    pos, vsrc = pos[vorder], vsrc[vorder]
    fac = vrank[fac]
    forder = np.argsort(fsrc, kind="stable")
    fac, fsrc = fac[forder], fsrc[forder]
    new_uvs = None if uvs is None else uvs[vsrc]
    new_normals = None if file_normals is None else file_normals[vsrc]
    # pymeshlab keeps each surviving face's index (fsrc), so its material follows it
    fmat = None if mesh.face_materials is None else mesh.face_materials[fsrc]
    fsources = None if mesh.face_sources is None else mesh.face_sources[fsrc]  # the node tree's (castex.mesh.nodes)
    if fmat is not None:
        # a vertex of faces of two materials (welded above) becomes one copy per material:
        # each material has its own UVs, so the two sides never share a vertex
        before = len(pos)
        fac, split_src = split_vertex_indices(fac, fmat, len(pos))
        pos, vsrc = pos[split_src], vsrc[split_src]
        new_uvs = None if new_uvs is None else new_uvs[split_src]
        new_normals = None if new_normals is None else new_normals[split_src]
        if len(pos) != before:
            steps["split_vertices_by_material"] = {"vertices_added": len(pos) - before}

    if (uvs is not None or file_normals is not None) and cfg.merge_close_vertices:
        # with UVs or normals kept, only vertices equal in position AND uv AND normal (AND material)
        # are the same vertex (merging anything else would tear or stitch UV seams, smooth a hard
        # edge, or join two materials)
        before = len(pos)
        vmat = None if fmat is None else vertex_slots(fac, fmat, len(pos))  # one each: split above
        pos, fac, new_uvs, new_normals, vsrc = _merge_exact(pos, fac, new_uvs, new_normals, vsrc, vmat,
                                                            extra=_extra_columns(mesh, vsrc))
        steps["merge_equal_position_and_uv"] = {"vertices_removed": before - len(pos), "faces_removed": 0}
    report["merged_close_vertices"] = merged_by_pymeshlab

    normals_before_decimation = None
    if cfg.decimate_to is not None and len(fac) > cfg.decimate_to and new_normals is None:
        # hard edges first (smoothing groups, else the angle), so that the decimation keeps them (_decimate)
        fg = None if mesh.smooth_groups is None else mesh.smooth_groups[fsrc]
        fac, nsrc, new_normals = split_by_corner_normals(
            fac, corner_normals(pos, fac, angle_deg=cfg.smooth_angle_deg, smooth_groups=fg))
        pos, vsrc = pos[nsrc], vsrc[nsrc]
        new_uvs = None if new_uvs is None else new_uvs[nsrc]
        normals_before_decimation = ("computed: OBJ smoothing groups" if fg is not None
                                     else f"computed: smooth below {cfg.smooth_angle_deg:g}°")
    if cfg.decimate_to is not None and len(fac) > cfg.decimate_to:
        if fmat is None:
            pos, fac, new_uvs, new_normals = _decimate(pos, fac, new_uvs, cfg.decimate_to, normals=new_normals)
        else:
            pos, fac, new_uvs, new_normals, fmat = _decimate_per_material(pos, fac, new_uvs, fmat, cfg.decimate_to,
                                                                          normals=new_normals)
        steps["decimate"] = {"target_faces": cfg.decimate_to, "faces_after": int(len(fac)),
                             "uvs_kept": new_uvs is not None, "per_material": fmat is not None,
                             "hard_edges_kept": new_normals is not None}
        # the file's hard edges were kept fixed and normals re-averaged within each smooth patch
        # (_decimate); without file normals they are computed below by angle
        vsrc = None  # decimation creates new vertices: no index map to the input
        if fsources is not None:
            fsources = _nearest_face_sources(mesh, pos, fac)
        report["warnings"].append("decimation changed the topology: vertex order and count are not the input's")

    # faces that became degenerate only through welding/decimation
    tri = pos[fac]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    keep = area2 > 0
    fgroups = None if (mesh.smooth_groups is None or "decimate" in steps) else mesh.smooth_groups[fsrc]
    if not keep.all():
        fac = fac[keep]
        fmat = None if fmat is None else fmat[keep]
        fsources = None if fsources is None else fsources[keep]
        fgroups = None if fgroups is None else fgroups[keep]
        steps["remove_degenerate_after_merge"] = {"faces_removed": int((~keep).sum())}
    if len(fac) == 0:
        raise InputError("no faces left after cleaning", path=src, hint="the mesh has no usable surface; check the export")

    if new_normals is not None:
        normals = new_normals / np.maximum(np.linalg.norm(new_normals, axis=1, keepdims=True), 1e-300)
        report["normals"] = normals_before_decimation or "file"
    else:
        # a file without normals (or a decimated mesh): smoothing groups or the angle decide the hard edges
        corner = corner_normals(pos, fac, angle_deg=cfg.smooth_angle_deg, smooth_groups=fgroups)
        before = len(pos)
        fac, nsrc, normals = split_by_corner_normals(fac, corner)
        pos = pos[nsrc]
        new_uvs = None if new_uvs is None else new_uvs[nsrc]
        vsrc = None if vsrc is None else vsrc[nsrc]
        report["normals"] = ("computed: OBJ smoothing groups" if fgroups is not None
                             else f"computed: smooth below {cfg.smooth_angle_deg:g}°")
        if len(pos) != before:
            steps["split_hard_edges"] = {"vertices_added": int(len(pos) - before)}
    cleaned = MeshData(positions=pos, faces=fac, uvs=new_uvs, normals=normals,
                       to_original=mesh.to_original, textures=dict(mesh.textures), meta=meta,
                       face_materials=fmat, material_textures=[dict(t) for t in mesh.material_textures],
                       face_sources=fsources)
    if vsrc is not None:  # the input's other UV sets and vertex colours follow their vertices
        cleaned.carry_attributes(mesh, vsrc)
    elif mesh.has_extra_attributes():
        dropped = [f"TEXCOORD_{k}" for k in sorted(mesh.uv_sets) if k] + (["COLOR_0"] if mesh.colors is not None else [])
        if dropped:
            report["warnings"].append(f"decimation made new vertices: the input's {', '.join(dropped)} cannot "
                                      "follow them and are dropped")
    if len(fac) > limit:
        raise InputError(f"still has {len(fac)} faces after decimation, more than mesh.max_faces={limit}",
                         path=src, hint=f"use --set mesh.decimate_to={limit}")
    out = normalize_mesh(cleaned, cfg.target_extent)
    same_vertices = vsrc is not None and len(vsrc) == mesh.num_vertices and bool((vsrc == np.arange(len(vsrc))).all())
    out.meta["preprocess"] = {"vertex_order_kept": same_vertices}
    if vsrc is not None and not same_vertices:
        out.meta["preprocess"]["source_vertex"] = vsrc.tolist()  # input vertex index of each vertex
    report["steps"] = steps
    report["output"] = {"vertices": out.num_vertices, "faces": out.num_faces}
    report["vertex_order_kept"] = same_vertices
    report["uvs_kept"] = out.uvs is not None
    report["to_original"] = out.to_original.tolist()
    report["normalize"] = out.meta["normalize"]
    return out, report


def _nearest_face_sources(mesh: MeshData, pos: np.ndarray, fac: np.ndarray) -> np.ndarray:
    """``[F']`` node-tree source of each decimated face: the source of the input face whose centroid is nearest
    (decimation keeps no face map; a collapse near a node boundary may move a face across it, which the export's
    instance check then sees)."""
    from scipy.spatial import cKDTree

    before = mesh.positions[mesh.faces].mean(axis=1)
    _, nearest = cKDTree(before).query(pos[fac].mean(axis=1))
    return mesh.face_sources[nearest]


def _merge_exact(pos: np.ndarray, fac: np.ndarray, uvs: np.ndarray | None, normals: np.ndarray | None,
                 vsrc: np.ndarray, vmat: np.ndarray | None = None, extra: np.ndarray | None = None):
    """Merge vertices equal in position, UV and normal (those given; and material ``vmat`` ``[V]``
    when given; and the ``extra`` ``[V, K]`` columns: the other UV sets, vertex colours), keeping the
    first occurrence's order. → (pos, faces, uvs, normals, vsrc)."""
    parts = [pos] + [a for a in (uvs, normals, extra) if a is not None]
    key = np.concatenate(parts + ([] if vmat is None else [vmat[:, None].astype(np.float64)]), axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    if len(first) == len(pos):
        return pos, fac, uvs, normals, vsrc
    keep = np.sort(first)
    rank = np.empty(len(pos), dtype=np.int64)
    # group id -> new index in first-occurrence order
    group_new = np.empty(len(first), dtype=np.int64)
    group_of_keep = inverse[keep]
    group_new[group_of_keep] = np.arange(len(keep))
    rank[:] = group_new[inverse]
    return (pos[keep], rank[fac], None if uvs is None else uvs[keep], None if normals is None else normals[keep],
            vsrc[keep])


def _decimate_split(pos: np.ndarray, fac: np.ndarray, uvs: np.ndarray, normals: np.ndarray, target: int):
    """Texture-aware quadric collapse that never crosses a hard edge or a UV seam.

    The mesh is decimated *split*: vertices are one per distinct (position, UV, normal), so every UV
    seam and every hard edge is a mesh boundary, and MeshLab's ``preserveboundary`` never moves or
    collapses a boundary vertex (the with-texture variant's boundary handling). Both sides of a seam or
    hard edge therefore keep bit-identical positions and the surface does not crack. A collapse keeps
    one of its two vertices where it was (no optimal placement), so every output vertex is an input
    vertex and lies on the input surface. Each vertex carries its input index through MeshLab (vertex
    quality), so a vertex still where its index was keeps the file's normal exactly; any other gets
    the angle-weighted normal of its own patch's faces, which on a flat-shaded face is the face
    normal. → (positions, faces, uvs, normals).
    """
    import pymeshlab

    key = np.concatenate([pos, uvs, normals], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    f0 = inverse.reshape(-1)[fac]
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=pos[first], face_matrix=f0.astype(np.int32),
                               v_tex_coords_matrix=uvs[first],
                               v_scalar_array=np.arange(len(first), dtype=np.float64)))
    ms.compute_texcoord_transfer_vertex_to_wedge()  # sets the wedge texture index the collapse needs
    # optimalplacement off: each collapse keeps one of its edge's two vertices, so every vertex stays an input
    # vertex, on the input surface. With it on, the 5-D (position + UV) quadric of a patch whose boundary is all
    # pinned can be near-singular and its minimum far off the surface: an 8×8 curved sheet decimated to a single
    # interior vertex put it 0.96 off (a third of the bbox diagonal; which vertex depends on the input order).
    # The default boundaryweight (1) with it: preserveboundary already pins the seams and hard edges; measured
    # on the sheets, the box and Bob, the input-to-output Hausdorff distance is as low as or lower than
    # with optimal placement and weight 1000 (NOTE-nodes3 lists the numbers).
    ms.meshing_decimation_quadric_edge_collapse_with_texture(targetfacenum=int(target), preservenormal=True,
                                                             preserveboundary=True, boundaryweight=1.0,
                                                             optimalplacement=False)
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    p = m.vertex_matrix().astype(np.float64)
    f = m.face_matrix().astype(np.int64)
    src = np.rint(m.vertex_scalar_array()).astype(np.int64)  # the welded input vertex each one was
    w = m.wedge_tex_coord_matrix().astype(np.float64).reshape(-1, 3, 2)
    # per-wedge UVs → per-vertex: patches are apart, so each vertex has one UV; keep (vertex, uv) distinct anyway
    corners = np.concatenate([f.reshape(-1, 1).astype(np.float64), w.reshape(-1, 2)], axis=1)
    uniq, inv = np.unique(corners, axis=0, return_inverse=True)
    vid = uniq[:, 0].astype(np.int64)
    faces = inv.reshape(-1, 3).astype(np.int64)
    p_out, s_out = p[vid], src[vid]
    n_out = vertex_normals(p_out, faces, weld=False)  # within each patch (vertices at seams are apart)
    fixed = np.all(p_out == pos[first][s_out], axis=1)  # never moved: a boundary (seam / hard edge) vertex
    n_out[fixed] = normals[first][s_out[fixed]]
    return p_out, faces, uniq[:, 1:], n_out


def _extra_columns(mesh: MeshData, vsrc: np.ndarray) -> np.ndarray | None:
    """``[V, K]`` the input's UV sets and colours of vertices ``vsrc`` (NaN as -inf: equal rows compare equal),
    or None without any."""
    cols = [mesh.uv_sets[k][vsrc] for k in sorted(mesh.uv_sets)] + ([] if mesh.colors is None else [mesh.colors[vsrc]])
    return np.nan_to_num(np.concatenate(cols, axis=1), nan=-np.inf) if cols else None


def _decimate_per_material(pos: np.ndarray, fac: np.ndarray, uvs: np.ndarray | None, fmat: np.ndarray, target: int,
                           normals: np.ndarray | None = None):
    """Decimate each material's faces on their own, so every face keeps its material.

    Each material gets a share of ``target`` proportional to its face count. Its
    boundary (where it meets another material) is kept fixed (MeshLab's
    ``preserveboundary``: boundary vertices are never moved or collapsed), so both
    sides of a material border keep the same vertices and the surface does not crack.
    ``normals`` as for :func:`_decimate`.
    → (positions, faces, uvs, normals, face_materials), materials in slot order.
    """
    out_p, out_f, out_uv, out_n, out_m = [], [], [], [], []
    offset = 0
    total = len(fac)
    for m in np.unique(fmat):
        sub = fac[fmat == m]
        used, local = np.unique(sub, return_inverse=True)
        share = max(int(round(target * len(sub) / total)), 1)
        p, f, uv, n = _decimate(pos[used], local.reshape(-1, 3), None if uvs is None else uvs[used], share,
                                preserve_boundary=True, normals=None if normals is None else normals[used])
        out_p.append(p)
        out_f.append(f + offset)
        out_uv.append(uv)
        out_n.append(n)
        out_m.append(np.full(len(f), m, dtype=np.int64))
        offset += len(p)
    return (np.concatenate(out_p), np.concatenate(out_f), None if uvs is None else np.concatenate(out_uv),
            None if normals is None else np.concatenate(out_n), np.concatenate(out_m))


def _decimate(pos: np.ndarray, fac: np.ndarray, uvs: np.ndarray | None, target: int, preserve_boundary: bool = False,
              normals: np.ndarray | None = None):
    """Quadric edge collapse to at most ``target`` faces (texture-aware when UVs exist);
    ``preserve_boundary``: never move or collapse boundary vertices.

    ``normals`` ``[V, 3]`` (the file's, or computed before decimation), without UVs: vertices are
    welded only where position AND normal agree, so a hard edge is a boundary that MeshLab keeps
    fixed (``preserveboundary``) and no collapse merges across it; the new normals are
    angle-weighted within each smooth patch. With UVs (:func:`_decimate_split`): the same, with
    vertices welded where position, UV and normal agree, so UV seams and hard edges are both
    kept fixed. → (positions, faces, uvs, normals or None).
    """
    import pymeshlab

    ms = pymeshlab.MeshSet()
    if normals is not None and uvs is None:
        _, first, inverse = np.unique(np.concatenate([pos, normals], axis=1), axis=0, return_index=True,
                                      return_inverse=True)
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=pos[first], face_matrix=inverse.reshape(-1)[fac].astype(np.int32)))
        # autoclean off: its duplicate-vertex removal would weld the two sides of every hard edge
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target), preservenormal=True,
                                                    preservetopology=True, preserveboundary=True, autoclean=False)
    elif uvs is not None and normals is not None:
        return _decimate_split(pos, fac, uvs, normals, target)
    elif uvs is not None:
        # per-vertex UVs → per-wedge (this also sets the wedge texture index MeshLab's
        # texture-aware collapse needs), then weld the seam copies so the surface is
        # one piece and seams live in the wedges
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=pos, face_matrix=fac.astype(np.int32), v_tex_coords_matrix=uvs))
        ms.compute_texcoord_transfer_vertex_to_wedge()
        ms.meshing_merge_close_vertices(threshold=pymeshlab.PercentageValue(1e-6))
        ms.meshing_decimation_quadric_edge_collapse_with_texture(targetfacenum=int(target), preservenormal=True,
                                                                 preserveboundary=preserve_boundary)
    else:
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=pos, face_matrix=fac.astype(np.int32)))
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target), preservenormal=True,
                                                    preservetopology=True, preserveboundary=preserve_boundary)
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    p = m.vertex_matrix().astype(np.float64)
    f = m.face_matrix().astype(np.int64)
    if uvs is None:  # per smooth patch: the hard edges are apart
        return p, f, None, None if normals is None else vertex_normals(p, f, weld=False)
    w = m.wedge_tex_coord_matrix().astype(np.float64).reshape(-1, 3, 2)
    # per-wedge UVs → per-vertex: one vertex per distinct (position index, uv)
    corners = np.concatenate([f.reshape(-1, 1).astype(np.float64), w.reshape(-1, 2)], axis=1)
    uniq, inverse = np.unique(corners, axis=0, return_inverse=True)
    # with UVs MeshLab's texture-aware collapse needs the seams welded (a wedge texture index is only
    # set by transfer_vertex_to_wedge), so hard edges are welded too: normals are recomputed by angle
    return p[uniq[:, 0].astype(np.int64)], inverse.reshape(-1, 3).astype(np.int64), uniq[:, 1:], None
