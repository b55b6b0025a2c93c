"""Reading meshes (OBJ + MTL, GLB/glTF, PLY) into :class:`MeshData`, and ``inspect``.

What "vertex" means here: castex attributes are *per vertex* (DESIGN §5), so a
vertex is one distinct corner tuple of the file. An OBJ face corner ``v/vt/vn``
indexes positions, texture coordinates and normals separately; a position used
with two different ``vt`` (a UV seam) becomes two castex vertices at the same
place. For Spot that is 3225 vertices (its 3225 distinct ``v/vt`` pairs) from
2930 ``v`` lines. The order is trimesh's: sorted by the file's ``v`` index, so
the file's positions appear in their order, each repeated once per seam copy.
``meta["file_counts"]`` keeps the file's own line counts. Writing ``positions``,
``uvs`` and ``faces`` back (``f i/i/i``) reproduces the same triangles and seams.
glTF and PLY already store flat per-vertex attributes, so their vertex order and
count are the file's (per primitive, primitives concatenated in scene order).

UVs use the OBJ convention (origin bottom-left); trimesh flips glTF's top-left
texture coordinates on load (``v' = 1 - v``), which the glTF test checks against
a hand-written file.
"""

from __future__ import annotations

import logging
import os
import struct
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io import check_regular, check_regular_if_present, loads_json, open_regular, resolve_inside
from ..io import gltf_json as _gltf_json
from . import nodes as nodes_mod
from .attributes import PrimitiveMatcher, train_uv_set
from .data import MeshData
from ..images import check_budget_only as check_image, read_image, resize, to_unit
from .material_params import apply_uv_transform, default_params

log = logging.getLogger(__name__)

SUPPORTED_EXTENSIONS = (".obj", ".glb", ".gltf", ".ply")


# --------------------------------------------------------------------------- load
def load_mesh(path: str | Path) -> MeshData:
    """Load a triangle mesh with its UVs, normals and material textures.

    Returns a :class:`MeshData` whose ``positions`` are in the file's coordinates
    (node transforms of a glTF scene applied), quads/n-gons triangulated, every
    primitive concatenated into one mesh (the hierarchy is flattened; ``meta["nodes"]``
    records it, and ``meta["scene_tree"]`` + ``face_sources`` let the export write it back:
    :mod:`castex.mesh.nodes`). Several materials: ``face_materials`` ``[F]`` indexes
    ``meta["material_names"]`` (distinct names in first use along the faces) and
    ``material_textures[m]`` holds material m's images; one material:
    ``face_materials`` None and its images in ``textures``. ``meta`` records: ``source``,
    ``format``, ``file_counts``, ``materials`` (name + texture files per
    primitive), ``material_ranges`` (consecutive face ranges per primitive),
    ``uv_faces`` (faces whose every corner has a UV), ``nodes``, ``warnings``.
    Raises :class:`InputError` naming the file for missing/unsupported/unreadable
    files, point clouds, empty meshes, non-finite coordinates and meshes whose
    every triangle is degenerate.
    """
    path = Path(path)
    ext = _check_path(path)
    warn_list: list[str] = check_mesh_file(path)  # structure, containment, image budgets: before trimesh reads anything
    scene = _trimesh_load(path, ext)
    file_counts = _file_counts(path, ext)
    try:
        parts = _scene_parts(scene, path)
    except InputError:
        if file_counts.get("f"):
            raise InputError(
                f"has {file_counts['f']} face lines but none could be read (truncated or malformed file)",
                path=path, hint="re-export the mesh",
            ) from None
        raise
    if ext == ".obj" and not file_counts.get("vn"):
        _attach_smooth_groups(parts, path)
    elif ext in (".gltf", ".glb"):
        for p in parts:  # glTF 2.0 §3.7.2.1: without NORMAL, clients MUST compute flat normals
            if p["normals"] is None:
                p["smooth_groups"] = np.zeros(len(p["faces"]), dtype=np.int64)
    mesh = _merge_parts(parts, path, warn_list)
    scene_tree, face_sources = _scene_tree(path, ext, scene, parts, warn_list)

    meta: dict[str, Any] = {
        "source": str(path),
        "format": ext.lstrip("."),
        "file_counts": file_counts,
        "materials": [p["material_info"] for p in parts],
        "material_ranges": mesh.meta.pop("material_ranges"),
        "uv_faces": mesh.meta.pop("uv_faces"),
        "warnings": warn_list,
    }
    if mesh.meta.get("uvs_partial"):
        meta["uvs_partial"] = True
    # distinct materials (several primitives may share one), in the file's order: an OBJ's
    # first `usemtl` of each, a glTF's materials array (trimesh reorders the parts)
    names: list[str] = []
    for m in meta["materials"]:
        if m["name"] not in names:
            names.append(m["name"])
    file_order = _file_material_order(path, ext)
    names.sort(key=lambda n: file_order.index(n) if n in file_order else len(file_order))
    meta["material_names"] = names
    # which names the artist gave (OBJ `usemtl`, glTF `materials[].name`), not trimesh's stand-ins
    # (`material_0` for an OBJ without usemtl, our `default` for an unnamed glTF material): the
    # export keeps those verbatim (castex.names.AssetNames.kept)
    meta["file_material_names"] = [n for n in names if n in file_order]
    meta["nodes"] = _scene_nodes(scene)
    if scene_tree is not None:
        meta["scene_tree"] = scene_tree

    # the source images of every material slot
    sets: list[dict[str, np.ndarray]] = [{} for _ in names]
    files: list[dict[str, str]] = [{} for _ in names]
    if ext == ".obj":
        obj_maps = _obj_material_maps(path, warn_list)
        for info in meta["materials"]:
            info.update({f"{k}_file": v for k, v in obj_maps.get(info["name"], {}).get("files", {}).items()})
        for m, name in enumerate(names):
            if name in obj_maps:
                sets[m], files[m] = obj_maps[name]["images"], obj_maps[name]["files"]
    else:
        for p in parts:  # the first primitive using a material holds its images
            m = names.index(p["material"])
            if not sets[m] and p["textures"]:
                sets[m], files[m] = p["textures"], {k: "embedded" for k in p["textures"]}
        if ext in (".gltf", ".glb"):
            loaded_slots = set().union(*(p["textures"].keys() for p in parts))
            for slot, image in _gltf_declared_textures(path).items():
                if slot not in loaded_slots:
                    warn_list.append(f"{slot} texture {image!r} is declared but could not be loaded; continuing without it")
    meta["material_params"] = _material_params(path, ext, names, warn_list)
    uv_sets, colors = _merge_extra_attributes(parts)
    uvs = _select_train_uvs(mesh.uvs, uv_sets, parts, names, meta["material_params"])
    uvs = _apply_texture_transforms(uvs, mesh.faces, meta["material_ranges"], names, meta["material_params"])
    if ext == ".obj":  # the MTL's maps, as the glTF reader lists a material's textures
        for m, params in enumerate(meta["material_params"]):
            params["textures"] = sorted(sets[m]) if params.get("declared") else []
    face_materials = None
    if len(names) > 1:
        face_materials = np.concatenate([np.full(len(p["faces"]), names.index(p["material"]), dtype=np.int64)
                                         for p in parts])
        log.info("%s: %d materials (%s): one texture set each", path, len(names), ", ".join(names))
    single = len(names) == 1
    meta["texture_files"] = files[0] if single else {}
    meta["texture_sizes"] = {k: [int(v.shape[0]), int(v.shape[1])] for k, v in sets[0].items()} if single else {}
    if not single:
        meta["material_texture_files"] = files
        meta["material_texture_sizes"] = [{k: [int(v.shape[0]), int(v.shape[1])] for k, v in images.items()}
                                          for images in sets]
    for w in warn_list:
        log.warning("%s: %s", path, w)
    return MeshData(
        positions=mesh.positions, faces=mesh.faces, uvs=uvs, normals=mesh.normals,
        textures=sets[0] if single else {}, meta=meta, face_materials=face_materials,
        material_textures=[] if single else sets, smooth_groups=mesh.smooth_groups, face_sources=face_sources,
        uv_sets=uv_sets, colors=colors,
    )


def _merge_extra_attributes(parts: list[dict[str, Any]]) -> tuple[dict[int, np.ndarray], np.ndarray | None]:
    """The parts' input UV sets ``{k: [V, 2]}`` and COLOR_0 ``[V, 4]`` concatenated as :func:`_merge_parts`
    concatenates the vertices (NaN UV rows where a part lacks set k; colour 1 where a part has none: glTF's
    meaning of an absent COLOR_0)."""
    keys = sorted({k for p in parts for k in p.get("uv_sets", {})})
    uv_sets = {k: np.concatenate([p["uv_sets"].get(k, np.full((len(p["positions"]), 2), np.nan)) for p in parts])
               for k in keys}
    colors = None
    if any(p.get("colors") is not None for p in parts):
        colors = np.concatenate([p["colors"] if p.get("colors") is not None else np.ones((len(p["positions"]), 4))
                                 for p in parts])
    return uv_sets, colors


def _select_train_uvs(uvs: np.ndarray | None, uv_sets: dict[int, np.ndarray], parts: list[dict[str, Any]],
                      names: list[str], params: list[dict[str, Any]]) -> np.ndarray | None:
    """``[V, 2]`` UVs castex trains on: per part, its material's UV set (``params[m]["uv_set"]``,
    :func:`castex.mesh.attributes.train_uv_set`); trimesh's TEXCOORD_0 where that is set 0."""
    if not uv_sets or not any(p.get("uv_set", 0) for p in params):
        return uvs
    out = np.full((sum(len(p["positions"]) for p in parts), 2), np.nan) if uvs is None else uvs.copy()
    offset = 0
    for p in parts:
        n = len(p["positions"])
        k = params[names.index(p["material"])].get("uv_set", 0) if p["material"] in names else 0
        if k and k in p.get("uv_sets", {}):
            out[offset:offset + n] = p["uv_sets"][k]
        offset += n
    return out if np.isfinite(out).any() else uvs


def _scene_tree(path: Path, ext: str, scene, parts: list[dict[str, Any]], warn_list: list[str]
                ) -> tuple[dict[str, Any] | None, np.ndarray | None]:
    """The input's node tree and ``[F]`` source per face (:mod:`castex.mesh.nodes`), None for PLY / an OBJ
    without objects; a glTF tree that cannot be matched is named in a warning."""
    if ext in (".gltf", ".glb"):
        tree, per_part, notes = nodes_mod.gltf_scene_tree(_gltf_json(path), parts, dict(scene.graph.transforms.parents))
        warn_list.extend(notes)
        if tree is None:
            return None, None
        return tree, np.concatenate([np.full(len(p["faces"]), s, dtype=np.int64) for p, s in zip(parts, per_part)])
    if ext == ".obj":
        tree, per_part = nodes_mod.obj_scene_tree(path, parts)
        return (None, None) if tree is None else (tree, np.concatenate(per_part))
    return None, None


def _file_material_order(path: Path, ext: str) -> list[str]:
    """Material names in the order the file declares them (OBJ: first ``usemtl``; glTF: ``materials``)."""
    if ext == ".obj":
        order: list[str] = []
        with open(path, "rb") as f:
            for line in f:
                if line.startswith(b"usemtl"):
                    name = line[6:].decode("utf-8", "replace").strip()
                    if name not in order:
                        order.append(name)
        return order
    if ext in (".gltf", ".glb"):
        return [str(m.get("name")) for m in _gltf_json(path).get("materials", []) or [] if isinstance(m, dict)]
    return []


def _scene_nodes(scene) -> list[dict[str, Any]]:
    """The input's node hierarchy (for the report; the pipeline flattens it into one mesh).

    → one ``{"name", "parent", "matrix" (local 4×4, row-major), "geometry"}`` per node
    of the scene graph (trimesh's view: an OBJ is one root with a node per material).
    """
    graph = scene.graph
    parents = graph.transforms.parents  # child -> parent
    nodes = []
    for name in graph.nodes:
        if name == graph.base_frame:
            continue
        parent = parents.get(name)
        edge = graph.transforms.edge_data.get((parent, name), {}) if parent is not None else {}
        matrix = np.asarray(edge.get("matrix", np.eye(4)), dtype=np.float64)
        nodes.append({"name": str(name), "parent": None if parent in (None, graph.base_frame) else str(parent),
                      "matrix": matrix.tolist(), "geometry": edge.get("geometry")})
    return nodes


def _check_path(path: Path) -> str:
    try:
        path.resolve(strict=True)
    except RuntimeError:  # Python < 3.13 reports a symlink loop this way
        raise InputError("is a symlink loop", path=path, hint="point the link at a real mesh file") from None
    except OSError as exc:
        if exc.errno == 40:  # ELOOP
            raise InputError("is a symlink loop", path=path, hint="point the link at a real mesh file") from None
        raise InputError("mesh file does not exist", path=path,
                         hint="check the path (relative paths are taken from the current folder)") from None
    if not path.is_file():
        raise InputError("is not a file", path=path, hint="pass a mesh file (OBJ, GLB/glTF or PLY), not a folder")
    ext = path.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise InputError(
            f"unsupported mesh format {path.suffix or '(no extension)'!r}",
            path=path,
            hint=f"castex reads {', '.join(SUPPORTED_EXTENSIONS)}; convert the file (e.g. with Blender) first",
        )
    if path.stat().st_size == 0:
        raise InputError("file is empty", path=path, hint="the file was probably truncated; re-export it")
    try:
        with open(path, "rb") as f:
            f.read(1)
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror})", path=path, hint="check the file's permissions") from None
    return ext


def _trimesh_load(path: Path, ext: str):
    import trimesh

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # process=False: keep the file's vertex order/count (no merging, no
            # dropping of "unreferenced" vertices). OBJ v/vt pairs are unmerged
            # (maintain_order=False), because maintain_order=True picks one UV per
            # position and silently corrupts seams.
            return trimesh.load(str(path), force="scene", process=False, file_type=ext.lstrip("."))
    except Exception as exc:  # trimesh raises many types for malformed files
        raise InputError(
            f"could not read the file as {ext.lstrip('.').upper()} ({type(exc).__name__}: {exc})",
            path=path, hint="the file is not a mesh, is truncated, or uses features trimesh cannot read; re-export it",
        ) from exc


def _scene_parts(scene, path: Path) -> list[dict[str, Any]]:
    """One dict per mesh instance of the scene, positions in world coordinates."""
    import trimesh

    parts: list[dict[str, Any]] = []
    saw_points = False
    gltf_textures = _gltf_material_textures(path) if path.suffix.lower() in (".gltf", ".glb") else None
    # every TEXCOORD_n and COLOR_0, which trimesh does not read (castex.mesh.attributes)
    matcher = PrimitiveMatcher(path, _gltf_json(path)) if gltf_textures is not None else None
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh):
            saw_points = saw_points or isinstance(geom, trimesh.PointCloud)
            continue
        if len(geom.faces) == 0:
            saw_points = True
            continue
        transform = np.asarray(transform, dtype=np.float64)
        v = np.asarray(geom.vertices, dtype=np.float64)
        with np.errstate(invalid="ignore", over="ignore"):  # NaN/inf are reported below
            pos = v @ transform[:3, :3].T + transform[:3, 3]
        faces = np.asarray(geom.faces, dtype=np.int64)
        if np.linalg.det(transform[:3, :3]) < 0:  # a mirroring node flips winding
            faces = faces[:, ::-1].copy()
        normals = None
        if _has_file_normals(geom):
            n = np.asarray(geom.vertex_normals, dtype=np.float64)
            if n.shape == v.shape:
                normals = n @ np.linalg.inv(transform[:3, :3])  # inverse-transpose, row vectors
                normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-20)
        uv = None
        visual = geom.visual
        if getattr(visual, "kind", None) == "texture" and getattr(visual, "uv", None) is not None:
            uv_arr = np.asarray(visual.uv, dtype=np.float64)
            if uv_arr.shape[0] == len(v) and uv_arr.ndim == 2 and uv_arr.shape[1] >= 2:
                uv = uv_arr[:, :2]
        material = getattr(visual, "material", None)
        mat_name = getattr(material, "name", None) or "default"
        parts.append({
            "name": str(node), "positions": pos, "faces": faces, "uvs": uv, "normals": normals,
            "geometry": str(geom_name), "transform": transform,  # the node tree's source (castex.mesh.nodes)
            "material": mat_name, "material_info": {"name": mat_name, "faces": int(len(faces))},
            # trimesh gives the primitives of one glTF material the same object: the slot's identity
            # (names may repeat or be missing, e.g. two unnamed materials are both "default")
            "material_key": id(material) if material is not None else mat_name,
            "textures": _pbr_textures(material, gltf_textures),
            **(matcher.extras(geom.vertices, geom.faces) if matcher else {"uv_sets": {}, "colors": None}),
        })
    # one name per distinct material: a repeated name gets a suffix (`default`, `default_1`)
    named: dict[Any, str] = {}
    for p in parts:
        if p["material_key"] not in named:
            base, k = p["material"], 1
            name = base
            while name in named.values():
                name, k = f"{base}_{k}", k + 1
            named[p["material_key"]] = name
        p["material"] = p["material_info"]["name"] = named[p["material_key"]]
    if not parts:
        if saw_points or _looks_like_point_cloud(scene):
            raise InputError("has vertices but no faces (a point cloud)", path=path,
                             hint="castex textures surfaces: reconstruct a triangle mesh first (e.g. Poisson in MeshLab)")
        raise InputError("contains no triangle mesh", path=path,
                         hint="the file is empty, truncated or not a mesh; re-export it")
    return parts


def _obj_smooth_groups(path: Path) -> dict[frozenset, int] | None:
    """An OBJ's smoothing group per triangle: ``{frozenset of the 3 corner positions: group}``, None without ``s`` lines.

    Hand-written because trimesh ignores ``s``. ``s off`` / ``s 0`` is group 0 (flat); the faces
    before the first ``s`` line are smooth (group 1, what Blender's importer does). Polygons are
    fan-triangulated as trimesh does, and triangles are matched to trimesh's by their corner
    positions (parsed with the same ``float``), whatever order trimesh puts the faces in.
    """
    verts: list[tuple[float, float, float]] = []
    out: dict[frozenset, int] = {}
    group, seen = 1, False
    with open(path, "rb") as f:
        for line in f:
            if line.startswith(b"v "):
                tok = line.split()
                verts.append((float(tok[1]), float(tok[2]), float(tok[3])))
            elif line.startswith(b"s ") or line.strip() == b"s":
                seen = True
                arg = line[1:].strip().lower()
                group = 0 if arg in (b"", b"off", b"0") else (int(arg) if arg.isdigit() else 1)
            elif line.startswith(b"f "):
                for key in nodes_mod.obj_face_triangles(line, verts):
                    out[key] = group
    return out if seen else None


def _attach_smooth_groups(parts: list[dict[str, Any]], path: Path) -> None:
    """Set each part's ``smooth_groups`` ``[F]`` from the OBJ's ``s`` lines (unmatched faces: smooth)."""
    try:
        table = _obj_smooth_groups(path)
    except (ValueError, IndexError):  # malformed lines: trimesh's own reading stands, smooth by angle
        return
    if table is None:
        return
    for p in parts:
        tri = p["positions"][p["faces"]]
        p["smooth_groups"] = np.array([table.get(frozenset(map(tuple, t.tolist())), 1) for t in tri], dtype=np.int64)


def _has_file_normals(geom) -> bool:
    # trimesh keeps normals read from the file in its cache; computed ones appear only on access
    cache = getattr(geom, "_cache", None)
    return cache is not None and "vertex_normals" in cache


def _looks_like_point_cloud(scene) -> bool:
    import trimesh

    return any(isinstance(g, trimesh.PointCloud) for g in scene.geometry.values())


def _pbr_textures(material, gltf_textures: dict[str, dict[str, np.ndarray]] | None = None) -> dict[str, np.ndarray]:
    """glTF PBR material images → texture slots (``[H, W, C]`` in the file's precision, see
    :func:`castex.images.read_image`).

    ``gltf_textures`` (from :func:`_gltf_material_textures`) holds the file's images
    decoded by castex's reader; trimesh's own copies (PIL, 8 bits) are used only for
    a material that cannot be matched to the file by name.
    """
    out: dict[str, np.ndarray] = {}
    if material is None:
        return out
    name = getattr(material, "name", None)
    if gltf_textures is not None:
        key = name if name in gltf_textures else ("" if "" in gltf_textures and len(gltf_textures) == 1 else None)
        if key is not None:
            return dict(gltf_textures[key])
    for slot, attr in (("base_color", "baseColorTexture"), ("metallic_roughness", "metallicRoughnessTexture"),
                       ("normal", "normalTexture")):
        img = getattr(material, attr, None)
        if img is not None:
            out[slot] = _pil_to_array(img)
    if "base_color" not in out and getattr(material, "image", None) is not None:  # SimpleMaterial
        out["base_color"] = _pil_to_array(material.image)
    return out


def _pil_to_array(img) -> np.ndarray:
    """PIL image (trimesh's decoded copy) → ``[H, W, 3|4]`` uint8 (grey expanded to RGB; 16-bit scaled)."""
    if img.mode in ("I;16", "I;16B", "I"):
        arr = np.asarray(img, dtype=np.float64)
        arr = np.clip(arr / 257.0, 0, 255).astype(np.uint8)[..., None].repeat(3, axis=2)
        return arr
    if img.mode not in ("RGB", "RGBA"):
        img = img.convert("RGBA" if "A" in img.getbands() else "RGB")
    return np.ascontiguousarray(np.asarray(img, dtype=np.uint8))


def _texture_array(pixels: np.ndarray) -> np.ndarray:
    """Decoded pixels → a texture slot ``[H, W, 3|4]``: grey (+ alpha) expanded to RGB (+ alpha), dtype kept."""
    if pixels.shape[2] == 1:
        return np.repeat(pixels, 3, axis=2)
    if pixels.shape[2] == 2:
        return np.concatenate([np.repeat(pixels[..., :1], 3, axis=2), pixels[..., 1:2]], axis=2)
    return np.ascontiguousarray(pixels[..., :4])


def _gltf_image_bytes(path: Path, doc: dict[str, Any], index: int) -> bytes | Path:
    """The encoded bytes of glTF image ``index`` (embedded or ``data:`` URI), or its file."""
    import base64
    from urllib.parse import unquote

    img = doc["images"][index]
    uri = img.get("uri")
    if uri is not None:
        if str(uri).startswith("data:"):
            return base64.b64decode(str(uri).split(",", 1)[1])
        return resolve_inside(path.parent, unquote(str(uri)), referrer=path, what="image")
    view = doc["bufferViews"][img["bufferView"]]
    buffer = doc["buffers"][view["buffer"]]
    start, length = int(view.get("byteOffset", 0)), int(view["byteLength"])
    buri = buffer.get("uri")
    if buri is None:  # the GLB's BIN chunk, right after the (4-byte padded) JSON chunk
        raw = path.read_bytes()
        json_len = struct.unpack_from("<I", raw, 12)[0]
        data = raw[20 + json_len + (-json_len % 4) + 8:]
    elif str(buri).startswith("data:"):
        data = base64.b64decode(str(buri).split(",", 1)[1])
    else:
        data = resolve_inside(path.parent, unquote(str(buri)), referrer=path, what="buffer").read_bytes()
    return data[start:start + length]


def _gltf_material_textures(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """``{material name: {slot: [H, W, C]}}`` of a glTF's materials, images decoded by :func:`castex.images.read_image`
    (trimesh decodes them through PIL at 8 bits). An unnamed material is keyed ``""``; a name (or no name) shared by
    several materials cannot be matched to trimesh's materials, so those are left out and the loader uses
    trimesh's 8-bit copies for them. An image that cannot be read is left out (the loader then warns that the
    declared texture could not be loaded)."""
    doc = _gltf_json(path)
    decoded: dict[int, np.ndarray | None] = {}

    def image(ref) -> np.ndarray | None:
        try:
            src = int(doc["textures"][ref["index"]]["source"])
        except (KeyError, IndexError, TypeError, ValueError):
            return None
        if src not in decoded:
            try:
                data = _gltf_image_bytes(path, doc, src)
                decoded[src] = _texture_array(read_image(data, name=path.parent / f"{path.name} image {src}"))
            except (InputError, KeyError, IndexError, TypeError, ValueError, OSError) as exc:
                log.debug("%s: image %d: %s", path, src, exc)
                decoded[src] = None
        return decoded[src]

    out: dict[str, dict[str, np.ndarray]] = {}
    materials = [mat for mat in doc.get("materials", []) or [] if isinstance(mat, dict)]
    names = [str(mat.get("name") or "") for mat in materials]
    for name, mat in zip(names, materials):
        if names.count(name) > 1:  # unnamed or same-named materials: ambiguous, trimesh's own copy is used
            continue
        pbr = mat.get("pbrMetallicRoughness", {}) or {}
        slots = {}
        for slot, ref in (("base_color", pbr.get("baseColorTexture")),
                          ("metallic_roughness", pbr.get("metallicRoughnessTexture")),
                          ("normal", mat.get("normalTexture")), ("emissive", mat.get("emissiveTexture")),
                          ("occlusion", mat.get("occlusionTexture"))):
            if isinstance(ref, dict) and (img := image(ref)) is not None:
                slots[slot] = img
        out[name] = slots
    return out


# --------------------------------------------------------------------------- material parameters
# What castex keeps of a material besides its images (castex.materials.MaterialParams documents the fields).
_GLTF_KEPT_EXTENSIONS = ("KHR_texture_transform",)


def _material_params(path: Path, ext: str, names: list[str], warn_list: list[str]) -> list[dict[str, Any]]:
    """One :func:`castex.materials.default_params`-shaped dict per slot ``names[m]``: the file's factors, flags,
    texture transform and the features castex ignores (all of them named in ONE warning appended to ``warn_list``)."""
    if ext in (".gltf", ".glb"):
        params, ignored = _gltf_material_params(path, names)
    elif ext == ".obj":
        params, ignored = _obj_material_params(path, names)
    else:
        params, ignored = [default_params(n, declared=False) for n in names], []
    if ignored:
        warn_list.append("material features castex cannot represent: " + "; ".join(ignored))
    return params


def _number(value, default: float) -> float:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value) \
        else default


def _numbers(value, default: list[float]) -> list[float]:
    if isinstance(value, list) and len(value) == len(default):
        return [_number(v, d) for v, d in zip(value, default)]
    return list(default)


def _gltf_material_params(path: Path, names: list[str]) -> tuple[list[dict[str, Any]], list[str]]:
    """glTF materials → params per slot (matched by unique name, or the only material), + what is ignored."""
    doc = _gltf_json(path)
    materials = [m for m in doc.get("materials", []) or [] if isinstance(m, dict)]
    file_names = [str(m.get("name") or "") for m in materials]
    ignored: list[str] = []
    out = []
    for name in names:
        if file_names.count(name) == 1:
            mat = materials[file_names.index(name)]
        elif len(materials) == 1:
            mat = materials[0]
        else:  # no material (glTF's default material) or an ambiguous name
            out.append(default_params(name, declared=bool(materials)))
            continue
        p = default_params(name)
        pbr = mat.get("pbrMetallicRoughness", {}) or {}
        p["base_color_factor"] = _numbers(pbr.get("baseColorFactor"), p["base_color_factor"])
        p["metallic_factor"] = _number(pbr.get("metallicFactor"), 1.0)
        p["roughness_factor"] = _number(pbr.get("roughnessFactor"), 1.0)
        p["emissive_factor"] = _numbers(mat.get("emissiveFactor"), p["emissive_factor"])
        if mat.get("alphaMode") in ("OPAQUE", "MASK", "BLEND"):
            p["alpha_mode"] = mat["alphaMode"]
        p["alpha_cutoff"] = _number(mat.get("alphaCutoff"), 0.5)
        p["double_sided"] = mat.get("doubleSided") is True
        refs = {"base_color": pbr.get("baseColorTexture"), "metallic_roughness": pbr.get("metallicRoughnessTexture"),
                "normal": mat.get("normalTexture"), "emissive": mat.get("emissiveTexture"),
                "occlusion": mat.get("occlusionTexture")}
        refs = {k: r for k, r in refs.items() if isinstance(r, dict)}
        p["textures"] = sorted(refs)
        if "normal" in refs:
            p["normal_scale"] = _number(refs["normal"].get("scale"), 1.0)
        if "occlusion" in refs:
            p["occlusion_strength"] = _number(refs["occlusion"].get("strength"), 1.0)
        transforms = {k: (r.get("extensions") or {}).get("KHR_texture_transform") for k, r in refs.items()}
        transforms = {k: t for k, t in transforms.items() if isinstance(t, dict)}
        sets = {k: int(_number(r.get("texCoord"), 0)) for k, r in refs.items()}
        # the extension's own texCoord overrides the textureInfo's (KHR_texture_transform spec): it names the set
        # the texture is sampled with. Both are written back as they came (castex.export.glb._kept_material).
        overrides = {k: int(_number(t["texCoord"], 0)) for k, t in transforms.items() if "texCoord" in t}
        if overrides:
            p["info_tex_coords"], p["transform_tex_coords"] = dict(sets), overrides
            sets.update(overrides)
        p["tex_coords"], p["uv_set"] = sets, train_uv_set({"tex_coords": sets})
        if len(set(sets.values())) > 1:  # castex trains one UV set per material
            ignored.append(f"material {name!r}: its textures use UV sets {sorted(set(sets.values()))}; castex trains "
                           f"on TEXCOORD_{p['uv_set']} (a trained map is written on it, untrained ones keep theirs)")
        if transforms:
            first = transforms.get("base_color", next(iter(transforms.values())))
            t = {"offset": _numbers(first.get("offset"), [0.0, 0.0]), "rotation": _number(first.get("rotation"), 0.0),
                 "scale": _numbers(first.get("scale"), [1.0, 1.0])}
            shape = ("offset", "rotation", "scale")  # a differing texCoord is the UV-set warning's above
            if len(transforms) < len(refs) or any({k: x.get(k) for k in shape} != {k: first.get(k) for k in shape}
                                                  for x in transforms.values()):
                ignored.append(f"material {name!r}: KHR_texture_transform differs between its textures (the "
                               f"{next(k for k, x in transforms.items() if x is first)} texture's is used for all)")
            p["texture_transform"] = t
        for ext_name in sorted((mat.get("extensions") or {})):
            ignored.append(f"material {name!r}: {ext_name} ignored")
        out.append(p)
    attributes = {a for mesh in doc.get("meshes", []) or [] if isinstance(mesh, dict)
                  for prim in mesh.get("primitives", []) or [] if isinstance(prim, dict)
                  for a in (prim.get("attributes") or {})}
    for a in sorted(attributes):
        if a.startswith("COLOR_") and a != "COLOR_0":  # glTF PBR uses COLOR_0 only; castex keeps that one
            ignored.append(f"{a} vertex colours ignored")
    return out, ignored


def _obj_material_params(path: Path, names: list[str]) -> tuple[list[dict[str, Any]], list[str]]:
    """MTL ``Kd`` / ``Ks`` / ``Pr`` / ``Pm`` / ``d`` (``Tr`` = 1 - d) constants → params per slot."""
    found: dict[str, dict[str, Any]] = {}
    ignored: list[str] = []
    root = path.parent
    for mtl_name in _mtllib_names(path):
        mtl_path = resolve_inside(root, mtl_name, referrer=path, what="material library")
        if not mtl_path.is_file():
            continue
        for mat, slots in _mtl_maps(mtl_path).items():
            found.setdefault(mat, {})["maps"] = slots
        for mat, key, tokens in _mtl_statements(mtl_path):
            current = found.setdefault(mat, {})
            if key in ("kd", "ks", "pr", "pm", "d", "tr", "ke") and len(tokens) > 1:
                values = [float(t) for t in tokens[1:4] if _is_number(t)]
                if values:
                    current[key] = values
            elif key in ("map_ke", "map_d", "map_ks", "pc", "ps", "map_ps", "aniso"):
                ignored.append(f"MTL {tokens[0]} ignored")
    out = []
    for name in names:
        mtl = found.get(name)
        if mtl is None:
            out.append(default_params(name, declared=False))
            continue
        # MTL constants stand for a map only where the MTL has no map for it (a map_Kd is not multiplied by Kd:
        # Blender's importer and most exporters, which write `Kd 0.8` beside a map, mean it so); a map with
        # neither starts from texture.init_* as before
        p = default_params(name)
        maps = mtl.get("maps", {})
        p["metallic_factor"] = p["roughness_factor"] = None
        kd = mtl.get("kd")
        if kd is not None or "base_color" in maps:
            rgb = [1.0, 1.0, 1.0] if "base_color" in maps or kd is None else ((kd * 3)[:3] if len(kd) == 1 else kd[:3])
            alpha = mtl["d"][0] if "d" in mtl else (1.0 - mtl["tr"][0] if "tr" in mtl else 1.0)
            p["base_color_factor"] = [*map(float, rgb), float(np.clip(alpha, 0.0, 1.0))]
            if p["base_color_factor"][3] < 1.0:
                p["alpha_mode"] = "BLEND"
        else:
            p["base_color_factor"] = None
        if "pr" in mtl or "roughness" in maps:
            p["roughness_factor"] = 1.0 if "roughness" in maps else float(np.clip(mtl["pr"][0], 0.0, 1.0))
        if "pm" in mtl or "metallic" in maps:
            p["metallic_factor"] = 1.0 if "metallic" in maps else float(np.clip(mtl["pm"][0], 0.0, 1.0))
        if "ks" in mtl:
            ks = mtl["ks"]
            p["specular"] = (ks * 3)[:3] if len(ks) == 1 else ks[:3]
        if "ke" in mtl:
            ke = mtl["ke"]
            p["emissive_factor"] = (ke * 3)[:3] if len(ke) == 1 else ke[:3]
        p["mtl_keys"] = sorted(k for k in mtl if k != "maps")
        out.append(p)
    return out, sorted(set(ignored))


def _apply_texture_transforms(uvs: np.ndarray | None, faces: np.ndarray, ranges: list[dict[str, Any]],
                              names: list[str], params: list[dict[str, Any]]) -> np.ndarray | None:
    """UVs ``[V, 2]`` (OBJ convention) with each material's ``KHR_texture_transform`` applied to its vertices, so
    castex trains on the UVs the textures are sampled at; the GLB export writes the inverse back with the
    extension (:func:`castex.materials.texture_transform_matrix`)."""
    if uvs is None or not any(p.get("texture_transform") for p in params):
        return uvs
    out = uvs.copy()
    for r in ranges:
        t = params[names.index(r["material"])].get("texture_transform") if r["material"] in names else None
        if t:
            idx = np.unique(faces[r["start"]:r["start"] + r["count"]].reshape(-1))
            out[idx] = apply_uv_transform(uvs[idx], t)
    return out


def _merge_parts(parts: list[dict[str, Any]], path: Path, warn_list: list[str]) -> MeshData:
    positions, faces, uvs, normals, ranges = [], [], [], [], []
    offset = 0
    face_start = 0
    all_uv = all(p["uvs"] is not None for p in parts)
    any_uv = any(p["uvs"] is not None for p in parts)
    all_n = all(p["normals"] is not None for p in parts)
    groups = [p.get("smooth_groups") for p in parts]
    if not all_n and any(p["normals"] is not None for p in parts):
        warn_list.append("only some primitives have normals; the file's normals cannot be kept: all are computed "
                         "(flat where the file gives none, smooth elsewhere)")
    uv_faces = 0
    for p in parts:
        positions.append(p["positions"])
        faces.append(p["faces"] + offset)
        if p["uvs"] is not None:
            uv_faces += len(p["faces"])
        if any_uv:  # a part without UVs gets NaN rows: the unwrap stage decides per material
            uvs.append(p["uvs"] if p["uvs"] is not None else np.full((len(p["positions"]), 2), np.nan))
        if all_n:
            normals.append(p["normals"])
        ranges.append({"material": p["material"], "start": face_start, "count": int(len(p["faces"]))})
        offset += len(p["positions"])
        face_start += len(p["faces"])
    if any_uv and not all_uv:
        missing = sorted({p["material"] for p in parts if p["uvs"] is None})
        warn_list.append(f"only {uv_faces} of {face_start} faces have UVs (none on material(s) "
                         f"{', '.join(map(repr, missing))}); faces without UVs are unwrapped")
    pos = np.concatenate(positions)
    fac = np.concatenate(faces)
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        raise InputError(f"{int(bad.sum())} of {len(pos)} vertices have NaN/inf coordinates", path=path,
                         hint="fix or remove those vertices in your modelling tool and re-export")
    if fac.min() < 0 or fac.max() >= len(pos):
        raise InputError("faces reference vertices that do not exist", path=path, hint="the file is corrupt; re-export it")
    area2 = np.linalg.norm(np.cross(pos[fac[:, 1]] - pos[fac[:, 0]], pos[fac[:, 2]] - pos[fac[:, 0]]), axis=1)
    scale = max(float(np.ptp(pos, axis=0).max()), 1e-300)
    if not (area2 > 1e-14 * scale * scale).any():
        raise InputError(f"all {len(fac)} triangles are degenerate (zero area)", path=path,
                         hint="the mesh has no surface to texture; check the export (collapsed or flattened geometry)")
    mesh = MeshData(
        positions=pos, faces=fac,
        uvs=np.concatenate(uvs) if any_uv else None,
        normals=np.concatenate(normals) if all_n else None,
        smooth_groups=None if all(g is None for g in groups) else np.concatenate(
            [g if g is not None else np.ones(len(p["faces"]), dtype=np.int64) for g, p in zip(groups, parts)]),
    )
    if any_uv and not all_uv:
        mesh.meta["uvs_partial"] = True  # NaN rows mark vertices without UVs (not bad input UVs)
    mesh.meta["material_ranges"] = ranges
    mesh.meta["uv_faces"] = int(uv_faces)
    return mesh


def referenced_files(path: str | Path) -> list[Path]:
    """Files the loader reads besides ``path`` itself, missing ones included (cache keys hash them);
    each resolved inside the mesh's folder (:func:`castex.io.resolve_inside`), else an InputError.

    OBJ: its ``mtllib`` files and every map they name; glTF: external buffers and
    images (``data:`` URIs are inside the file). Anything else: none.
    """
    from urllib.parse import unquote

    path = Path(path)
    ext = path.suffix.lower()
    out: list[Path] = []
    root = path.parent
    if ext == ".obj":
        for mtl_name in _mtllib_names(path):
            mtl_path = resolve_inside(root, mtl_name, referrer=path, what="material library")
            out.append(mtl_path)
            if mtl_path.is_file():
                out += [resolve_inside(root, mtl_path.parent.relative_to(root.resolve()) / rel, referrer=mtl_path,
                                       what=f"{slot} map")
                        for maps in _mtl_maps(mtl_path).values() for slot, rel in maps.items()]
    elif ext in (".gltf", ".glb"):
        doc = _gltf_json(path)
        for entry in [*doc.get("buffers", []), *doc.get("images", [])]:
            uri = entry.get("uri") if isinstance(entry, dict) else None
            if isinstance(uri, str) and not uri.startswith("data:"):
                out.append(resolve_inside(root, unquote(uri), referrer=path, what="glTF URI"))
    return list(dict.fromkeys(out))


def _gltf_declared_textures(path: Path) -> dict[str, str]:
    """Texture slots the glTF's materials declare → image name (uri or "image N").

    trimesh silently drops images it cannot load; this lets the loader say so.
    """
    doc = _gltf_json(path)
    images, textures = doc.get("images", []), doc.get("textures", [])
    out: dict[str, str] = {}

    def name(ref) -> str:
        try:
            src = textures[ref["index"]]["source"]
            img = images[src]
            return img.get("uri", f"image {src}") if not str(img.get("uri", "")).startswith("data:") else f"image {src}"
        except (KeyError, IndexError, TypeError):
            return "?"

    for mat in doc.get("materials", []):
        pbr = mat.get("pbrMetallicRoughness", {})
        for slot, ref in (("base_color", pbr.get("baseColorTexture")),
                          ("metallic_roughness", pbr.get("metallicRoughnessTexture")),
                          ("normal", mat.get("normalTexture")), ("emissive", mat.get("emissiveTexture")),
                          ("occlusion", mat.get("occlusionTexture"))):
            if ref is not None:
                out.setdefault(slot, name(ref))
    return out


def _file_counts(path: Path, ext: str) -> dict[str, int]:
    """The file's own element counts (OBJ line counts; otherwise the stored vertex count)."""
    if ext != ".obj":
        return {}
    counts = {"v": 0, "vt": 0, "vn": 0, "f": 0, "f_non_triangle": 0}
    with open(path, "rb") as f:
        for line in f:
            head = line[:3]
            if head.startswith(b"v "):
                counts["v"] += 1
            elif head.startswith(b"vt "):
                counts["vt"] += 1
            elif head.startswith(b"vn "):
                counts["vn"] += 1
            elif head.startswith(b"f "):
                counts["f"] += 1
                if len(line.split()) != 4:
                    counts["f_non_triangle"] += 1
    return counts


# --------------------------------------------------------------------------- structural checks
# Run before trimesh parses anything (and by castex.validate before a run starts): a
# header that claims more data than the file holds, a reference out of the mesh's
# folder or an image over the pixel budget is refused here, naming the byte or line.
_GLTF_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_GLTF_TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_PLY_TYPE_BYTES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
                   "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_MAX_UNBACKED_ACCESSOR_BYTES = 1 << 30  # an accessor without data is zeros trimesh would allocate


def check_mesh_file(path: str | Path) -> list[str]:
    """Cheap structural checks of a mesh file and the files it names → warnings; raises :class:`InputError`.

    OBJ: face indices in range (line number), ``mtllib``/map paths inside the mesh's
    folder, map images within the pixel budget, a cut last line (warning with counts).
    GLB/glTF: chunk, buffer, bufferView and accessor sizes against what the file
    holds, URIs inside the mesh's folder, image headers within the budget.
    PLY: the header's element counts against the file size.
    """
    path = Path(path)
    ext = _check_path(path)
    if ext == ".obj":
        warn_list = _check_obj(path)
    elif ext == ".ply":
        warn_list = _check_ply(path)
    else:
        warn_list = _check_gltf(path, binary=ext == ".glb")
    for ref in referenced_files(path):  # trimesh opens these itself: a FIFO there would block it for ever
        check_regular_if_present(ref, what="referenced file", referrer=path)
    return warn_list


def obj_without_uv_token(path: str | Path) -> bool:
    """True when the OBJ file ``path`` holds the bytes ``vt`` nowhere, so no loader can find a UV in it; False
    otherwise (a ``vt`` even in a comment or a name: only a load decides). Lets ``--uv keep`` be refused before
    the mesh is loaded: trimesh's import alone is ≈ 1.6 CPU-s on the slow 2-core box, most of the 2 s a refusal
    may take (castex.validate). Reads in 1 MiB chunks (only a regular file: :func:`~castex.io.open_regular`)."""
    with os.fdopen(open_regular(path, what="mesh"), "rb") as fh:
        last = b""
        while chunk := fh.read(1 << 20):
            if b"vt" in last + chunk[:1] or b"vt" in chunk:
                return False
            last = chunk[-1:]
    return True


def _check_obj(path: Path) -> list[str]:
    warn_list: list[str] = []
    data = path.read_bytes()
    n_v = n_f = 0
    max_ref, max_line = 0, 0
    mtl_names: list[str] = []
    if b"\t" in data:  # trimesh splits OBJ statements on spaces: a tab-separated v/f line would be dropped silently
        for line_no, line in enumerate(data.split(b"\n"), start=1):
            if b"\t" in line and line.split(None, 1)[:1] in ([b"v"], [b"vt"], [b"vn"], [b"f"], [b"l"]):
                raise InputError(f"could not read the file as OBJ: line {line_no} separates its values with tabs, "
                                 "which the OBJ reader would drop", path=path,
                                 hint="replace the tabs with spaces (e.g. sed -i 's/\\t/ /g' FILE) or re-export it")
    for line_no, line in enumerate(data.split(b"\n"), start=1):
        if line.startswith(b"v "):
            n_v += 1
        elif line.startswith(b"f "):
            n_f += 1
            for corner in line.split()[1:]:
                head = corner.split(b"/", 1)[0]
                try:
                    idx = int(head)
                except ValueError:
                    raise InputError(f"could not read the file as OBJ: line {line_no}: face corner {corner[:40].decode('utf-8', 'replace')!r} is not a vertex index",
                                     path=path, hint="the file is corrupt; re-export it") from None
                idx = n_v + 1 + idx if idx < 0 else idx  # negative indices count back from the last vertex
                if idx < 1:
                    raise InputError(f"could not read the file as OBJ: line {line_no}: face references vertex {int(head)} (out of bounds), before the first vertex",
                                     path=path, hint="the file is corrupt; re-export it")
                if idx > max_ref:
                    max_ref, max_line = idx, line_no
        elif line.startswith(b"mtllib"):
            mtl_names.append(line[6:].decode("utf-8", "replace").strip())
    if max_ref > n_v:
        raise InputError(f"could not read the file as OBJ: line {max_line}: face references vertex {max_ref}, out of bounds "
                         f"(the file has only {n_v} vertices)",
                         path=path, hint="the file is corrupt or truncated; re-export it")
    if data and not data.endswith(b"\n"):
        last = data.rsplit(b"\n", 1)[-1]
        n_lines = data.count(b"\n") + 1
        if last.split()[:1] in ([b"v"], [b"vt"], [b"vn"], [b"f"]):
            warn_list.append(f"the file ends mid-line (line {n_lines}, byte {len(data)}) and looks truncated: "
                             f"{n_v} vertices and {n_f} faces were read up to there")
    root = path.parent
    for name in mtl_names:
        mtl = resolve_inside(root, name, referrer=path, what="material library")
        if not mtl.is_file():
            continue  # the loader warns: a missing MTL is not fatal
        for key, rel in _mtl_map_statements(mtl):
            image = resolve_inside(root, mtl.parent.relative_to(root.resolve()) / rel, referrer=mtl, what=f"{key} map")
            if image.is_file():
                check_image(image)
    return warn_list


def _mtl_map_statements(mtl_path: Path) -> list[tuple[str, str]]:
    """(key, file name) of every texture-map statement castex reads from an MTL file."""
    out = []
    for line in mtl_path.read_text(encoding="utf-8", errors="replace").splitlines():
        tokens = line.strip().split()
        if len(tokens) > 1 and tokens[0].lower() in _MTL_MAPS:
            out.append((tokens[0], _mtl_filename(tokens[1:])))
    return out


def _check_ply(path: Path) -> list[str]:
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InputError("could not read the file as PLY (no 'ply' … 'end_header' header in its first 64 KB)", path=path,
                         hint="the file is truncated or not a PLY; re-export it")
    header_end = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
    fmt, elements = "ascii", []  # [(name, count, fixed bytes, [list (count bytes, item bytes)])]
    for line_no, raw in enumerate(head[:end].split(b"\n"), start=1):
        tok = raw.decode("ascii", "replace").split()
        try:
            if tok[:1] == ["format"]:
                fmt = tok[1]
            elif tok[:1] == ["element"]:
                count = int(tok[2])
                if count < 0:
                    raise ValueError
                elements.append([tok[1], count, 0, []])
            elif tok[:1] == ["property"] and elements:
                if tok[1] == "list":
                    elements[-1][3].append((_PLY_TYPE_BYTES[tok[2]], _PLY_TYPE_BYTES[tok[3]]))
                else:
                    elements[-1][2] += _PLY_TYPE_BYTES[tok[1]]
        except (IndexError, KeyError, ValueError):
            raise InputError(f"could not read the file as PLY: header line {line_no} ({raw[:60].decode('ascii', 'replace')!r}) is malformed", path=path,
                             hint="re-export the mesh") from None
    claims = ", ".join(f"{count} {name}" for name, count, _, _ in elements)
    if fmt.startswith("binary"):
        # a list (a face's vertex indices) holds at least 3 items for faces, 0 otherwise
        need = sum(count * (fixed + sum(c + (3 * i if name == "face" else 0) for c, i in lists))
                   for name, count, fixed, lists in elements)
        if header_end + need > size:
            raise InputError(f"could not read the file as PLY: header claims {claims}: at least {header_end + need} bytes, but the file ends at byte {size}",
                             path=path, hint="the file is truncated or its header is wrong; re-export it")
    else:
        lines = 0
        with open(path, "rb") as f:
            f.seek(header_end)
            while block := f.read(1 << 20):
                lines += block.count(b"\n")
        need = sum(count for _, count, _, _ in elements)
        if lines + 1 < need:
            raise InputError(f"could not read the file as PLY: header claims {claims} ({need} lines) but the file has {lines} lines after its header",
                             path=path, hint="the file is truncated; re-export it")
    return []


def _check_gltf(path: Path, binary: bool) -> list[str]:
    import base64
    import json
    from urllib.parse import unquote

    size = path.stat().st_size
    bin_start, bin_len = 0, 0
    with open(path, "rb") as f:
        if binary:
            head = f.read(20)
            if len(head) < 20 or head[:4] != b"glTF":
                raise InputError("could not read the file as GLB (no 'glTF' magic in its first bytes)", path=path,
                                 hint="the file is truncated or not a GLB; re-export it")
            version, length, json_len, json_type = struct.unpack("<IIII", head[4:20])
            if version != 2:
                raise InputError(f"could not read the file as GLB: version {version}; castex reads glTF 2.0", path=path, hint="re-export as glTF 2.0")
            if length > size:
                raise InputError(f"could not read the file as GLB: its header says {length} bytes, but the file ends at byte {size}", path=path,
                                 hint="the file is truncated; re-export it")
            if json_type != 0x4E4F534A or 20 + json_len > size:
                raise InputError(f"could not read the file as GLB: its JSON chunk claims {json_len} bytes at byte 20, but the file ends at byte {size}",
                                 path=path, hint="the file is truncated or corrupt; re-export it")
            raw = f.read(json_len)
            pos = 20 + json_len + (-json_len % 4)
            f.seek(pos)
            bin_head = f.read(8)
            if len(bin_head) == 8:
                bin_len, bin_type = struct.unpack("<II", bin_head)
                if bin_type == 0x004E4942:  # "BIN"
                    bin_start = pos + 8
                    if bin_start + bin_len > size:
                        raise InputError(f"could not read the file as GLB: its BIN chunk claims {bin_len} bytes at byte {bin_start}, but the file ends "
                                         f"at byte {size}", path=path, hint="the file is truncated; re-export it")
                else:
                    bin_len = 0
        else:
            raw = f.read()
    try:
        doc = loads_json(raw, path)  # depth-limited: a 100 000-deep JSON chunk is bad input, not a RecursionError
        if not isinstance(doc, dict):
            raise ValueError("the top level is not an object")
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"could not read the file as glTF: its JSON cannot be parsed ({exc})", path=path, hint="the file is corrupt; re-export it") from None
    root = path.parent

    def bad(what: str) -> InputError:
        return InputError(f"could not read the file as {path.suffix.lstrip('.').upper()}: {what}", path=path, hint="the file is truncated or corrupt; re-export it")

    def num(obj: dict, key: str, default: int | None = None) -> int:
        value = obj.get(key, default)
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise bad(f"{key} {value!r} is not a non-negative integer")
        return value

    def data_uri(uri: str) -> bytes:
        try:
            return base64.b64decode(uri.split(",", 1)[1], validate=False)
        except (IndexError, ValueError):
            raise bad("a data: URI is not valid base64") from None

    # buffers: how many bytes each really holds
    held: list[int] = []
    external: dict[int, Path] = {}
    for i, buf in enumerate(doc.get("buffers", []) or []):
        claim = num(buf, "byteLength")
        uri = buf.get("uri")
        if uri is None:
            have = bin_len
        elif str(uri).startswith("data:"):
            have = len(data_uri(uri))
        else:
            target = resolve_inside(root, unquote(str(uri)), referrer=path, what="buffer")
            if target.exists() and not target.is_dir():  # a FIFO/device/socket: say so, never open it
                check_regular(target, what=f"buffer {i} file", referrer=path)
            if not target.is_file():
                raise InputError(f"buffer {i} file {uri!r} not found next to the mesh", path=path,
                                 hint="copy the .bin file next to the .gltf")
            external[i], have = target, target.stat().st_size
        if claim > have:
            raise bad(f"buffer {i} claims {claim} bytes but holds {have}")
        held.append(claim)
    views = doc.get("bufferViews", []) or []
    for i, view in enumerate(views):
        b = num(view, "buffer")
        if b >= len(held):
            raise bad(f"bufferView {i} names buffer {b}, which does not exist")
        if num(view, "byteOffset", 0) + num(view, "byteLength") > held[b]:
            raise bad(f"bufferView {i} ends at byte {view.get('byteOffset', 0) + view['byteLength']} "
                      f"of buffer {b}, which holds {held[b]}")
    for i, acc in enumerate(doc.get("accessors", []) or []):
        count = num(acc, "count")
        elem = _GLTF_COMPONENT_BYTES.get(acc.get("componentType"), 0) * _GLTF_TYPE_COMPONENTS.get(acc.get("type"), 0)
        if not elem:
            raise bad(f"accessor {i} has an unknown componentType/type")
        if "bufferView" not in acc:
            if count * elem > _MAX_UNBACKED_ACCESSOR_BYTES:
                raise bad(f"accessor {i} claims {count} elements with no data behind them")
            continue
        v = num(acc, "bufferView")
        if v >= len(views):
            raise bad(f"accessor {i} names bufferView {v}, which does not exist")
        stride = views[v].get("byteStride") or elem
        need = num(acc, "byteOffset", 0) + (stride * (count - 1) + elem if count else 0)
        if need > views[v]["byteLength"]:
            raise bad(f"accessor {i} claims {count} elements ({need} bytes) but bufferView {v} holds "
                      f"{views[v]['byteLength']} bytes")

    def view_bytes(v: int) -> bytes:
        view = views[v]
        b, off, n = view["buffer"], view.get("byteOffset", 0), view["byteLength"]
        uri = doc["buffers"][b].get("uri")
        if uri is None:
            src, off = path, bin_start + off
        elif str(uri).startswith("data:"):
            return data_uri(uri)[off:off + n]
        else:
            src = external[b]
        with open(src, "rb") as f:
            f.seek(off)
            return f.read(n)

    for i, img in enumerate(doc.get("images", []) or []):
        name = f"{path.name} image {i}"
        uri = img.get("uri")
        if uri is None and "bufferView" in img:
            v = num(img, "bufferView")
            if v >= len(views):
                raise bad(f"image {i} names bufferView {v}, which does not exist")
            check_image(view_bytes(v), name=path.parent / name)
        elif uri is not None and str(uri).startswith("data:"):
            check_image(data_uri(str(uri)), name=path.parent / name)
        elif uri is not None:
            target = resolve_inside(root, unquote(str(uri)), referrer=path, what="image")
            if target.is_file():
                check_image(target)
    return []


# --------------------------------------------------------------------------- OBJ materials
# MTL keys (lower-case) -> castex slot. map_Pr/map_Pm are the PBR extension of MTL;
# `norm` is its normal map; `map_bump`/`bump` is a normal map only if it looks like one.
_MTL_MAPS = {"map_kd": "base_color", "map_pr": "roughness", "map_pm": "metallic",
             "norm": "normal", "map_bump": "bump", "bump": "bump"}


def _mtl_filename(tokens: list[str]) -> str:
    """The file name of an MTL map statement, skipping ``-option value(s)``."""
    # options with their number of arguments (MTL spec); the rest of the line is the file
    nargs = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1,
             "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1, "-type": 1}
    i = 0
    while i < len(tokens) and tokens[i].startswith("-") and tokens[i].lower() in nargs:
        opt = tokens[i].lower()
        i += 1
        n = nargs[opt]
        if opt in ("-o", "-s", "-t"):  # 1 to 3 numbers
            while n and i < len(tokens) and _is_number(tokens[i]):
                i += 1
                n -= 1
        else:
            i += n
    return " ".join(tokens[i:])


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _mtllib_names(path: Path) -> list[str]:
    """The ``mtllib`` file names an OBJ names."""
    names: list[str] = []
    with open(path, "rb") as f:
        for line in f:
            if line.startswith(b"mtllib"):
                names.append(line[6:].decode("utf-8", "replace").strip())
    return names


def _mtl_statements(mtl_path: Path):
    """``(material, lower-case key, tokens)`` for every statement of an MTL file inside a ``newmtl`` block;
    a ``newmtl`` itself yields ``(material, "newmtl", tokens)``."""
    current = None
    for line in mtl_path.read_text(encoding="utf-8", errors="replace").splitlines():
        tokens = line.strip().split()
        if not tokens or tokens[0].startswith("#"):
            continue
        key = tokens[0].lower()
        if key == "newmtl":
            current = " ".join(tokens[1:])
        if current is not None:
            yield current, key, tokens


def _mtl_maps(mtl_path: Path) -> dict[str, dict[str, str]]:
    """``{material: {slot: relative file}}`` of an MTL file's map statements."""
    raw: dict[str, dict[str, str]] = {}
    for mat, key, tokens in _mtl_statements(mtl_path):
        slots = raw.setdefault(mat, {})
        if key in _MTL_MAPS and len(tokens) > 1:
            slots[_MTL_MAPS[key]] = _mtl_filename(tokens[1:])
    return raw


def _obj_material_maps(path: Path, warn_list: list[str]) -> dict[str, dict[str, Any]]:
    """Parse the OBJ's ``mtllib`` files for texture maps; missing files are warnings.

    Written by hand because trimesh's MTL reader keeps only ``map_Kd``.
    Returns ``{material: {"files": {slot: relative path}, "images": {slot: [H, W, C]}}}`` (file precision).
    """
    out: dict[str, dict[str, Any]] = {}
    root = path.parent
    for mtl_name in _mtllib_names(path):
        mtl_path = resolve_inside(root, mtl_name, referrer=path, what="material library")
        if not mtl_path.is_file():
            warn_list.append(f"material library {mtl_name!r} not found next to the mesh; continuing without its materials")
            continue
        for mat, maps in _mtl_maps(mtl_path).items():
            images: dict[str, np.ndarray] = {}
            files: dict[str, str] = {}
            loaded: dict[str, np.ndarray] = {}
            for slot, rel in maps.items():
                img_path = resolve_inside(root, mtl_path.parent.relative_to(root.resolve()) / rel, referrer=mtl_path,
                                          what=f"{slot} map")
                try:
                    loaded[slot] = _read_image(img_path)
                    files[slot] = rel
                except InputError as exc:
                    warn_list.append(f"material {mat!r}: {slot} map {rel!r} {exc.what}; continuing without it")
            if "base_color" in loaded:
                images["base_color"] = loaded["base_color"]
            if "normal" in loaded:
                images["normal"] = loaded["normal"]
            elif "bump" in loaded:
                img = loaded["bump"]
                if _looks_like_normal_map(img):
                    images["normal"] = img
                    files["normal"] = files.pop("bump")
                else:
                    warn_list.append(f"material {mat!r}: bump map {maps['bump']!r} is a height map, not a normal map; ignored")
            if "roughness" in loaded or "metallic" in loaded:
                images["metallic_roughness"] = _pack_metallic_roughness(loaded.get("roughness"), loaded.get("metallic"))
            out[mat] = {"files": files, "images": images}
    return out


def _read_image(path: Path) -> np.ndarray:
    """An MTL map → ``[H, W, 3|4]`` in the file's precision (:func:`castex.images.read_image`)."""
    if not path.is_file():
        raise InputError("not found", path=path)
    return _texture_array(read_image(path))


def _looks_like_normal_map(img: np.ndarray) -> bool:
    """Tangent-space normal maps are bluish (z ≥ 0 → B ≥ 128) and colourful; height maps are grey."""
    if img.shape[2] < 3:
        return False
    rgb = to_unit(img[..., :3]).astype(np.float64)
    return bool(rgb[..., 2].mean() > 0.6 and np.abs(rgb[..., 0] - rgb[..., 2]).mean() > 0.1)


def _pack_metallic_roughness(rough: np.ndarray | None, metal: np.ndarray | None) -> np.ndarray:
    """glTF packing: roughness in G, metallic in B, R = 1 (no occlusion) → ``[H, W, 3]``.

    The dtype is the finer of the two files' (uint8 < uint16 < float32), so a 16-bit
    map keeps its precision; a map of another size is resized (in float) to the other's.
    """
    given = [x for x in (rough, metal) if x is not None]
    ref = rough if rough is not None else metal
    h, w = ref.shape[:2]
    kinds = [x.dtype for x in given]
    dtype = np.float32 if any(k.kind == "f" for k in kinds) else (np.uint16 if np.uint16 in kinds else np.uint8)
    top = 1.0 if dtype == np.float32 else float(np.iinfo(dtype).max)

    def channel(img: np.ndarray | None, default: float) -> np.ndarray:
        if img is None:
            return np.full((h, w), default * top, dtype)
        c = img[..., :1]
        if c.shape[:2] == (h, w) and c.dtype == dtype:
            return c[..., 0]
        unit = to_unit(c)
        if c.shape[:2] != (h, w):
            unit = resize(unit, (h, w))
        return (unit[..., 0] if dtype == np.float32 else np.rint(np.clip(unit[..., 0], 0, 1) * top)).astype(dtype)

    return np.stack([np.full((h, w), top, dtype), channel(rough, 1.0), channel(metal, 0.0)], axis=2)
