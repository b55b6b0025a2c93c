"""Writing the surface back under the input's node tree (issue #21 item 3; the tree: :mod:`castex.mesh.nodes`).

The export's geometry (:func:`castex.export.glb.export_geometry`) is one world-space surface, as training saw it.
With the input's tree (``mesh.meta["scene_tree"]``) and each face's source (``mesh.face_sources``) it is cut
back into the input's (node, mesh, primitive) pieces and each piece mapped into its node's frame by the inverse
of the node's world matrix (:func:`to_node_frame`). A glTF mesh that several nodes use stays one mesh when every
instance still has the same mesh-local vertices, normals, tangents, UVs and faces (kept UVs, no decimation);
otherwise the instances that differ become meshes of their own, named in the asset's one node-tree warning.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..names import keep_name


def to_node_frame(positions: np.ndarray, normals: np.ndarray, tangents: np.ndarray, world: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-space positions ``[V, 3]``, unit normals ``[V, 3]``, tangents ``[V, 4]`` into the frame of a node whose
    world matrix is ``world`` ``[4, 4]``.

    Positions by ``world⁻¹``; normals by the transpose of its 3×3 ``A`` (the inverse of the inverse-transpose the
    loader applied, so a mirrored node's normals come back as the file's, with the faces' winding flipped back by
    the caller); tangents by ``A⁻¹`` (a surface direction), made ⟂ to the normal, with the handedness that keeps
    the world bitangent ``w · n × t`` mapped by ``A⁻¹`` too.
    """
    a = np.asarray(world, dtype=np.float64)[:3, :3]
    shift = np.asarray(world, dtype=np.float64)[:3, 3]
    inv = np.linalg.inv(a)
    pos = (positions - shift) @ inv.T
    nrm = normals @ a
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    t = tangents[:, :3] @ inv.T
    t = t - np.sum(t * nrm, axis=1, keepdims=True) * nrm
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    b = (np.where(tangents[:, 3:] < 0, -1.0, 1.0) * np.cross(normals, tangents[:, :3])) @ inv.T
    w = np.where(np.sum(np.cross(nrm, t) * b, axis=1) < 0, -1.0, 1.0)
    return pos, nrm, np.concatenate([t, w[:, None]], axis=1)


def _piece(geometry: dict[str, np.ndarray], sel: np.ndarray, slots: np.ndarray, world: np.ndarray) -> dict[str, Any]:
    """The faces ``sel`` of the flat geometry as one mesh-local piece (vertices in first-index order)."""
    faces = geometry["faces"][sel]
    vids, local = np.unique(faces, return_inverse=True)
    local = local.reshape(-1, 3)
    if np.linalg.det(np.asarray(world)[:3, :3]) < 0:  # the loader flipped a mirrored node's winding: undo it
        local = local[:, ::-1]
    pos, nrm, tan = to_node_frame(geometry["positions"][vids], geometry["normals"][vids],
                                  geometry["tangents"][vids], world)
    return {"vertices": vids, "faces": np.ascontiguousarray(local), "slots": slots[sel], "positions": pos,
            "normals": nrm, "tangents": tan, "uvs": geometry["uvs"][vids]}


def _same(a: dict[str, dict[str, Any]], b: dict[str, dict[str, Any]]) -> bool:
    """Two instances (primitive → piece) of one mesh hold the same mesh-local surface."""
    if sorted(a) != sorted(b):
        return False
    for p in a:
        x, y = a[p], b[p]
        if x["faces"].shape != y["faces"].shape or not (x["faces"] == y["faces"]).all():
            return False
        if not (x["slots"] == y["slots"]).all():
            return False
        tol = 1e-6 * max(1.0, float(np.abs(x["positions"]).max()))
        if not (np.allclose(x["positions"], y["positions"], rtol=0, atol=tol)
                and np.allclose(x["normals"], y["normals"], rtol=0, atol=1e-6)
                and np.allclose(x["tangents"], y["tangents"], rtol=0, atol=1e-6)
                and np.allclose(x["uvs"], y["uvs"], rtol=0, atol=1e-7)):
            return False
    return True


def node_layout(mesh, geometry: dict[str, np.ndarray]) -> tuple[dict[str, Any] | None, list[str]]:
    """The GLB's nodes and meshes for ``mesh`` (a :class:`castex.mesh.MeshData` with ``meta["scene_tree"]`` and
    ``face_sources``) and its export ``geometry`` (world space). → (layout, notes); (None, []) without a tree.

    layout: ``{"scene": {...}, "nodes": [glTF node JSON, "mesh" = index into layout meshes],
    "meshes": [{"name"?, "primitives": [{"piece": piece, "slot": m, "faces": [F', 3]}]}]}`` where a piece holds
    ``vertices`` (indices into ``geometry``) and mesh-local ``positions`` / ``normals`` / ``tangents``.
    notes: renamed names and meshes no longer shared (one line each; the caller joins them into one warning).
    """
    tree = mesh.meta.get("scene_tree")
    sources = mesh.face_sources
    if not tree or sources is None or len(sources) != len(geometry["faces"]):
        return None, []
    slots = (np.zeros(len(geometry["faces"]), dtype=np.int64) if mesh.face_materials is None
             else np.asarray(mesh.face_materials, dtype=np.int64))
    notes: list[str] = []
    # per (node, mesh): primitive -> piece
    instances: dict[tuple[int, int], dict[int, dict[str, Any]]] = {}
    for s, src in enumerate(tree["sources"]):
        sel = np.nonzero(sources == s)[0]
        if len(sel):
            instances.setdefault((src["node"], src["mesh"]), {})[src["primitive"]] = _piece(
                geometry, sel, slots, np.asarray(src["world"], dtype=np.float64))
    out_meshes: list[dict[str, Any]] = []
    first: dict[int, tuple[int, dict[int, dict[str, Any]]]] = {}  # input mesh -> (out mesh, its instance)
    node_mesh: dict[int, int] = {}
    unshared: dict[int, list[str]] = {}
    for (node, m), prims in sorted(instances.items()):
        if m in first and _same(first[m][1], prims):
            node_mesh[node] = first[m][0]
            continue
        if m in first:
            unshared.setdefault(m, []).append(str(tree["nodes"][node].get("name", node)))
        info = tree["meshes"][m] if m < len(tree["meshes"]) else {}
        entry: dict[str, Any] = {"primitives": []}
        if "name" in info:
            entry["name"] = _kept(info["name"], "mesh", notes)
        for p in sorted(prims):
            piece = prims[p]
            for slot in dict.fromkeys(piece["slots"].tolist()):  # one primitive per material slot (normally one)
                entry["primitives"].append({"piece": piece, "slot": int(slot),
                                            "faces": piece["faces"][piece["slots"] == slot]})
        out_meshes.append(entry)
        node_mesh[node] = len(out_meshes) - 1
        first.setdefault(m, (node_mesh[node], prims))
    for m, names in unshared.items():
        label = tree["meshes"][m].get("name", m) if m < len(tree["meshes"]) else m
        notes.append(f"mesh {label!r} is no longer shared by node(s) {', '.join(map(repr, names))}: their "
                     "mesh-local surface differs from the first instance's (new UVs, cleaning or decimation), so "
                     "each is written as its own mesh")
    out_nodes = []
    for i, n in enumerate(tree["nodes"]):
        node = {k: v for k, v in n.items() if k not in ("mesh", "children", "name")}
        if "name" in n:
            node["name"] = _kept(n["name"], "node", notes)
        if n.get("children"):
            node["children"] = list(n["children"])
        if i in node_mesh:
            node["mesh"] = node_mesh[i]
        out_nodes.append(node)
    return {"scene": dict(tree["scene"]), "nodes": out_nodes, "meshes": out_meshes}, notes


def _kept(name: Any, what: str, notes: list[str]) -> str:
    """``name`` verbatim where glTF, Blender and Unreal take it (:func:`castex.names.keep_name`), else its safe
    form, noted."""
    raw = str(name)
    out = keep_name(raw) if raw.strip() else raw
    if out != raw:
        notes.append(f"{what} name {raw!r} exported as {out!r} (Blender cuts names over 63 bytes; control "
                     "characters are refused)")
    return out


def node_warning(notes: list[str]) -> str | None:
    """The asset's one node-tree warning (None when nothing changed)."""
    return ("node tree: " + "; ".join(notes)) if notes else None


def obj_objects(mesh, num_faces: int) -> list[tuple[str, np.ndarray]] | None:
    """The OBJ's ``o`` objects: per node of the tree that holds faces, ``(name, face indices)`` in node order;
    None without a tree (one object)."""
    tree = mesh.meta.get("scene_tree")
    sources = mesh.face_sources
    if not tree or sources is None or len(sources) != num_faces:
        return None
    node_of = np.array([s["node"] for s in tree["sources"]], dtype=np.int64)
    face_node = node_of[sources]
    out = []
    for i, n in enumerate(tree["nodes"]):
        sel = np.nonzero(face_node == i)[0]
        if len(sel):
            name = str(n.get("name", f"node_{i}"))
            name = "".join(c if c.isprintable() else "_" for c in name).strip()  # one OBJ line
            out.append((name or f"node_{i}", sel))
    return out
