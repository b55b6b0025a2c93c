"""The input's node tree (issue #21 item 3): what the export needs to write the surface back under the artist's nodes.

Training sees one world-space mesh (:func:`castex.mesh.load.load_mesh` flattens the scene). This module records,
beside it, the tree it came from, as ``meta["scene_tree"]``::

    {"kind": "gltf" | "obj",
     "scene": {"name"?, "nodes": [root node indices]},
     "nodes": [{"name"?, "children": [...], "mesh"?, "translation"?, "rotation"?, "scale"?, "matrix"?, "extras"?}],
     "meshes": [{"name"?, "primitives": count}],
     "sources": [{"node": n, "mesh": m, "primitive": p, "world": 4x4 row-major}]}

and per face (``MeshData.face_sources`` ``[F]``) the index of the source it came from. Node and mesh fields are the
file's own, verbatim (TRS or matrix exactly as given). A glTF mesh used by two nodes is two sources (one per node)
with the same ``mesh``: the export writes it once when both instances still match.

An OBJ's ``o`` objects (or, in a file without ``o``, its ``g`` groups when there are two or more) become one
root node + mesh each, named after the object; faces before the first one belong to an object named after the file's stem (Blender's rule).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

_NODE_KEYS = ("name", "translation", "rotation", "scale", "matrix", "extras")
_TRIANGLE_MODES = (4, 5, 6)  # TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN: what trimesh turns into faces


def node_matrix(node: dict[str, Any]) -> np.ndarray:
    """A glTF node's local ``[4, 4]`` matrix (row-major): its ``matrix`` (column-major in the file) or ``T·R·S``."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    t = np.asarray(node.get("translation", [0.0, 0.0, 0.0]), dtype=np.float64)
    x, y, z, w = np.asarray(node.get("rotation", [0.0, 0.0, 0.0, 1.0]), dtype=np.float64)
    s = np.asarray(node.get("scale", [1.0, 1.0, 1.0]), dtype=np.float64)
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * s[None, :]
    m[:3, 3] = t
    return m


def gltf_scene_tree(doc: dict[str, Any], parts: list[dict[str, Any]], parents: dict[str, str]
                    ) -> tuple[dict[str, Any] | None, list[int] | None, list[str]]:
    """The glTF document's tree and each loaded part's source index.

    ``parts``: the loader's parts, in concatenation order, each with trimesh's node name (``name``), geometry name
    (``geometry``), world ``transform`` and ``positions``; ``parents``: trimesh's graph child → parent (a mesh of
    several primitives is one child frame per primitive under the node's frame). trimesh names geometries with
    :func:`trimesh.util.unique_name` in file order; the same calls here map its names back to glTF primitives
    (checked: vertex count, mode). The node is found in the file's JSON: a scene node using that mesh whose world
    matrix is trimesh's placement of the part (trimesh's frame names, which it changes for a node called
    ``world``, only break ties). A part no node matches drops the tree with a warning instead of writing a wrong
    one. → (tree, source per part, warnings); (None, None, [why])
    when the tree cannot be kept.
    """
    from trimesh.util import unique_name

    nodes = [n if isinstance(n, dict) else {} for n in doc.get("nodes") or []]
    meshes = [m if isinstance(m, dict) else {} for m in doc.get("meshes") or []]
    accessors = doc.get("accessors") or []
    scenes = doc.get("scenes") or []
    scene_index = doc.get("scene", 0) if scenes else None
    scene = scenes[scene_index] if scene_index is not None and scene_index < len(scenes) else {"nodes": []}
    notes: list[str] = []
    if len(scenes) > 1:
        notes.append(f"only scene {scene_index} of {len(scenes)} is exported")
    # trimesh's frame names (exchange/gltf: one unique_name per node, in node order)
    name_index: dict[str, int] = {}
    counts: dict[str, int] = {}
    for i, n in enumerate(nodes):
        name_index[unique_name(n.get("name", str(i)), name_index, counts=counts)] = i
    geometry_index: dict[str, tuple[int, int]] = {}
    counts = {}
    for mi, m in enumerate(meshes):
        for pi, _ in enumerate(m.get("primitives") or []):
            geometry_index[unique_name(m.get("name", "GLTF"), geometry_index, counts=counts)] = (mi, pi)
    # world matrices of the scene's nodes
    world: dict[int, np.ndarray] = {}
    stack = [(int(r), np.eye(4)) for r in scene.get("nodes") or []]
    while stack:
        i, parent = stack.pop()
        if i in world or i >= len(nodes):
            continue
        world[i] = parent @ node_matrix(nodes[i])
        stack.extend((int(c), world[i]) for c in nodes[i].get("children") or [])

    def fail(why: str):
        return None, None, [f"node tree not kept ({why}): the surface is exported as one node"]

    sources: list[dict[str, Any]] = []
    part_source: list[int] = []
    for p in parts:
        frame = p["name"]
        mesh_prim = geometry_index.get(p["geometry"])
        if mesh_prim is None:
            return fail(f"geometry {p['geometry']!r} matches no glTF primitive")
        prim = (meshes[mesh_prim[0]].get("primitives") or [])[mesh_prim[1]]
        acc = (prim.get("attributes") or {}).get("POSITION")
        count = accessors[acc].get("count") if isinstance(acc, int) and acc < len(accessors) else None
        if count != len(p["positions"]) or prim.get("mode", 4) not in _TRIANGLE_MODES:
            return fail(f"mesh {mesh_prim[0]} primitive {mesh_prim[1]} does not match what was read")
        # the node: one of the scene's nodes using this mesh whose world matrix (from the file's JSON) is the one
        # trimesh placed the part by, not yet taken. trimesh's matrix is what the surface was placed by (it
        # normalizes a quaternion the file stored in float32): the export maps back by the same one. Frame names
        # only break a tie: trimesh renames some nodes (one called `world`, its base frame), so a name can miss.
        transform = np.asarray(p["transform"], dtype=np.float64)
        tol = 1e-6 * max(1.0, float(np.abs(transform).max()))
        taken = {(s["node"], s["mesh"], s["primitive"]) for s in sources}
        matches = [i for i in sorted(world) if nodes[i].get("mesh") == mesh_prim[0] and (i, *mesh_prim) not in taken
                   and np.allclose(world[i], transform, rtol=1e-6, atol=tol)]
        # the node's own frame, or (a mesh of several primitives) the primitive's frame under it
        named = [name_index.get(frame), name_index.get(parents.get(frame, ""))]
        node = next((c for c in named if c in matches), matches[0] if matches else None)
        if node is None:
            return fail(f"trimesh frame {frame!r} matches no node of the scene using mesh {mesh_prim[0]} "
                        "placed where trimesh placed it")
        sources.append({"node": node, "mesh": mesh_prim[0], "primitive": mesh_prim[1],
                        "world": transform.tolist()})
        part_source.append(len(sources) - 1)
    for i, n in enumerate(nodes):
        dropped = sorted(k for k in ("camera", "skin", "weights", "extensions") if k in n)
        if dropped and i in world:
            notes.append(f"node {n.get('name', i)!r}: {', '.join(dropped)} not kept")
    tree = {
        "kind": "gltf",
        "scene": {**({"name": scene["name"]} if "name" in scene else {}),
                  "nodes": [int(r) for r in scene.get("nodes") or []]},
        "nodes": [{**{k: n[k] for k in _NODE_KEYS if k in n}, "children": [int(c) for c in n.get("children") or []],
                   **({"mesh": int(n["mesh"])} if "mesh" in n else {})} for n in nodes],
        "meshes": [{**({"name": m["name"]} if "name" in m else {}), "primitives": len(m.get("primitives") or [])}
                   for m in meshes],
        "sources": sources,
    }
    return tree, part_source, notes


def obj_objects(path: Path) -> tuple[dict[frozenset, str | None], list[str | None]] | None:
    """An OBJ's object per triangle: ``{frozenset of the 3 corner positions: object name}`` and the names in the
    file's order of first use (None: faces before the first object); None without ``o``/``g``.

    Hand-written because trimesh's OBJ reader groups faces by material, not by object. Objects are the ``o``
    lines; a file without any ``o`` line whose faces lie in two or more ``g`` groups uses the groups instead
    (Blender's importer with "split by group"). Triangles are matched to trimesh's by their corner positions, as the smoothing groups are
    (:func:`castex.mesh.load._obj_smooth_groups`).
    """
    with open(path, "rb") as f:  # most OBJs name no object: skip the per-face pass over a big file
        head = b"\n" + f.read()
    if b"\no " not in head and b"\ng " not in head:
        return None
    verts: list[tuple[float, float, float]] = []
    by_o: dict[frozenset, str] = {}
    by_g: dict[frozenset, str] = {}
    obj, grp = None, None
    seen_o = seen_g = False
    order_o: list[str | None] = []
    order_g: list[str | None] = []
    with open(path, "rb") as f:
        for line in f:
            if line.startswith(b"v "):
                tok = line.split()
                verts.append((float(tok[1]), float(tok[2]), float(tok[3])))
            elif line.startswith((b"o ", b"g ")):
                name = line[2:].strip().decode("utf-8", "replace")
                if line.startswith(b"o "):
                    obj, seen_o = name, True
                else:
                    grp, seen_g = name, True
            elif line.startswith(b"f "):
                for key in obj_face_triangles(line, verts):
                    by_o[key], by_g[key] = obj, grp
                    for order, name in ((order_o, obj), (order_g, grp)):
                        if name not in order:
                            order.append(name)
    if seen_o:
        return by_o, order_o
    used = {name for name in by_g.values()}
    # a lone `g` (Maya's `g default` + one mesh group, as Spot has) names no objects: Blender's importer makes
    # one object of it too; only two or more groups with faces are objects of their own
    return (by_g, order_g) if seen_g and len(used) > 1 else None


def obj_face_triangles(line: bytes, verts: list[tuple[float, float, float]]):
    """The triangles of an OBJ ``f`` line, fan-triangulated as trimesh does, each as the frozenset of its 3 corner
    positions (parsed with the same ``float``), so they match trimesh's faces whatever order it puts them in.
    ``verts``: the ``v`` positions read so far (negative indices count back from the last one); corners that name
    no vertex yet are skipped."""
    idx = []
    for corner in line.split()[1:]:
        i = int(corner.split(b"/")[0])
        idx.append(i - 1 if i > 0 else len(verts) + i)
    for k in range(1, len(idx) - 1):
        try:
            yield frozenset((verts[idx[0]], verts[idx[k]], verts[idx[k + 1]]))
        except IndexError:
            continue


def obj_scene_tree(path: Path, parts: list[dict[str, Any]]) -> tuple[dict[str, Any] | None, list[np.ndarray] | None]:
    """The OBJ's objects as a tree of root nodes (one mesh each) and per part ``[F]`` source indices; (None, None)
    when the file names no object."""
    try:
        found = obj_objects(path)
    except (ValueError, IndexError, OSError):  # malformed lines: trimesh's reading stands, one node
        return None, None
    if found is None:
        return None, None
    table, order = found
    per_part = []
    for p in parts:
        tri = p["positions"][p["faces"]]
        per_part.append([table.get(frozenset(map(tuple, t.tolist()))) for t in tri])
    used = {name for labels in per_part for name in labels}
    names = [n for n in order if n in used] + [n for n in used if n not in order]  # the file's order
    label = [path.stem if n is None else n for n in names]
    tree = {
        "kind": "obj",
        "scene": {"nodes": list(range(len(names)))},
        "nodes": [{"name": n, "children": [], "mesh": i} for i, n in enumerate(label)],
        "meshes": [{"name": n, "primitives": 1} for n in label],
        "sources": [{"node": i, "mesh": i, "primitive": 0, "world": np.eye(4).tolist()} for i in range(len(names))],
    }
    return tree, [np.array([names.index(n) for n in labels], dtype=np.int64) for labels in per_part]
