"""Binary glTF 2.0 (GLB) with a metallic-roughness material and tangents.

Written by hand (``json`` + ``struct``): a GLB is a 12-byte header, a JSON chunk
and a binary chunk, and the writers we could lean on do not fit — trimesh's glTF
exporter writes no TANGENT attribute and pygltflib would only wrap the same JSON
in dataclasses. Writing it ourselves keeps every field the Khronos validator
checks under our control (the tests require 0 errors and 0 warnings).

What the file holds (DESIGN §5):

- the input's node tree when it has one (:mod:`castex.export.nodes`: its nodes, meshes and primitives, each
  primitive with its own mesh-local accessors), else one node, one mesh and one triangle primitive per
  material slot, all sharing one set of vertex accessors POSITION, NORMAL, TANGENT (xyz unit, w = ±1 handedness)
  and TEXCOORD_0 (glTF's top-left UV origin: ``(u, 1 - v)`` of castex's
  OBJ-convention UVs, each slot's UVs in its own texture's [0, 1]²), uint32 indices
  per primitive (the slot's faces, in the mesh's face order);
- positions, normals and tangents in the *artist's* coordinates: the
  normalization of the preprocess stage (``MeshData.to_original``) is undone
  here, vertex order and faces untouched (:func:`to_original_frame`);
- one material per slot, each with its own three images: baseColorTexture (sRGB PNG), metallicRoughnessTexture
  (R = occlusion 1.0, G = roughness, B = metallic; linear), normalTexture
  (tangent space, OpenGL/+Y convention as glTF requires, linear), all through one
  sampler (LINEAR / LINEAR_MIPMAP_LINEAR, REPEAT);
- names from the asset's templates (:mod:`castex.names`): node ``<id>`` and
  mesh ``SM_<id>`` (only without an input tree: else the input's), materials ``M_<id>[_<slot>]``, images ``T_<id>[_<slot>]_<Map>``;
- ``asset.generator`` = ``castex <version>`` and ``asset.extras`` = the run's
  metadata (prompt, seed, castex version, ...).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..images import write_image
from ..io import _json_default, read_glb_json, write_bytes_atomic  # noqa: F401  (read_glb_json: tests read it from here)
from ..mesh import MeshData
from ..mesh.process import vertex_normals, vertex_slots
from ..mesh.unwrap import compute_tangents
from ..mesh.material_params import apply_uv_transform
from .nodes import node_layout, node_warning
from ..materials import export_sources, vertex_materials
from .profiles import channel_sources, file_pixels, gltf_profile

# glTF enums
_FLOAT, _UINT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_LINEAR, _LINEAR_MIPMAP_LINEAR, _REPEAT = 9729, 9987, 10497
_TRIANGLES = 4
_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942

TEXTURE_SLOTS = ("base_color", "metallic_roughness", "normal")


# ----------------------------------------------------------------- geometry
def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Rows of ``v`` ``[N, 3]`` normalized; rows of (near) zero length take ``fallback``."""
    n = np.linalg.norm(v, axis=1, keepdims=True)
    bad = n[:, 0] < 1e-12
    out = v / np.where(bad[:, None], 1.0, n)
    out[bad] = fallback[bad]
    return out


def _any_perpendicular(n: np.ndarray) -> np.ndarray:
    """``[N, 3]`` unit vectors perpendicular to unit ``n`` ``[N, 3]``."""
    axis = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t = np.cross(n, axis)
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def to_original_frame(
    positions: np.ndarray, normals: np.ndarray, tangents: np.ndarray | None, to_original: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Map positions ``[V, 3]``, normals ``[V, 3]``, tangents ``[V, 4]`` through the affine ``to_original``.

    Positions: ``A p + t``. Normals: by the cofactor matrix ``det(A) A^-T`` (what
    an edge cross product maps by, so normals keep agreeing with the face winding
    even under non-uniform scale or a reflection), renormalized. Tangents: ``A t``
    renormalized (a surface direction); the bitangent ``B = w · n × t`` is mapped by
    ``A`` too and the new handedness is the sign of ``(n' × t') · B'``.
    """
    m = np.asarray(to_original, dtype=np.float64)
    a, shift = m[:3, :3], m[:3, 3]
    if abs(np.linalg.det(a)) < 1e-300:
        raise ValueError("to_original is singular")
    pos = positions @ a.T + shift
    cof = np.linalg.det(a) * np.linalg.inv(a).T
    nrm = _unit(normals @ cof.T, np.tile([0.0, 1.0, 0.0], (len(normals), 1)))
    if tangents is None:
        return pos, nrm, None
    t_in, w_in = tangents[:, :3], np.where(tangents[:, 3] < 0, -1.0, 1.0)
    b_in = w_in[:, None] * np.cross(normals, t_in)
    t = t_in @ a.T
    t = t - np.sum(t * nrm, axis=1, keepdims=True) * nrm  # Gram-Schmidt: exact ⟂ in float
    t = _unit(t, _any_perpendicular(nrm))
    b = b_in @ a.T
    w = np.where(np.sum(np.cross(nrm, t) * b, axis=1) < 0, -1.0, 1.0)
    return pos, nrm, np.concatenate([t, w[:, None]], axis=1)


def export_geometry(mesh: MeshData) -> dict[str, np.ndarray]:
    """The arrays a GLB/OBJ stores, in the artist's frame.

    Returns positions ``[V, 3]``, normals ``[V, 3]``, tangents ``[V, 4]``, uvs
    ``[V, 2]`` (OBJ convention) and faces ``[F, 3]``. Missing normals are computed
    (:func:`castex.mesh.process.vertex_normals`); missing tangents with
    :func:`castex.mesh.unwrap.compute_tangents`.
    """
    if mesh.uvs is None:
        raise ValueError("the mesh has no UVs: run the unwrap stage before exporting")
    if mesh.normals is not None:
        normals = mesh.normals
    else:
        normals = vertex_normals(mesh.positions, mesh.faces)
    normals = _unit(normals, np.tile([0.0, 1.0, 0.0], (mesh.num_vertices, 1)))
    tangents = mesh.tangents
    if tangents is None:
        tangents = np.asarray(compute_tangents(mesh.positions, mesh.faces, mesh.uvs, normals), dtype=np.float64)
    pos, nrm, tan = to_original_frame(mesh.positions, normals, tangents, mesh.to_original)
    return {"positions": pos, "normals": nrm, "tangents": tan, "uvs": mesh.uvs.copy(), "faces": mesh.faces.copy(),
            "uv_sets": {k: v.copy() for k, v in mesh.uv_sets.items()},
            "colors": None if mesh.colors is None else mesh.colors.copy()}


# ----------------------------------------------------------------- GLB
class _Buffer:
    """One binary buffer growing by 4-byte-aligned buffer views."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict[str, Any]] = []

    def add(self, blob: bytes, target: int | None = None) -> int:
        self.data += b"\0" * (-len(self.data) % 4)
        view: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(blob)}
        if target is not None:
            view["target"] = target
        self.data += blob
        self.views.append(view)
        return len(self.views) - 1


def build_glb(
    geometry: dict[str, np.ndarray],
    materials: list[dict[str, bytes]],
    names,
    *,
    face_materials: np.ndarray | None = None,
    metadata: dict[str, Any] | None = None,
    params: list[dict[str, Any] | None] | None = None,
    layout: dict[str, Any] | None = None,
) -> bytes:
    """GLB bytes for ``geometry`` (from :func:`export_geometry`) and one PNG texture set per material slot.

    ``materials[m]`` maps ``base_color`` / ``metallic_roughness`` / ``normal`` to PNG
    file bytes (8-bit; base colour sRGB, the others linear; normal in glTF's +Y
    convention). ``face_materials`` ``[F]``: each face's slot (None: all slot 0).
    ``names``: :class:`castex.names.AssetNames`. A slot without faces keeps its
    material but gets no primitive (glTF forbids empty index accessors).

    ``params[m]``: the input material's kept parameters (:func:`castex.materials.default_params` fields, the
    factors already chosen by :func:`glb_materials`): then a slot may lack textures (a factor alone, no normal
    map), ``emissive`` / ``occlusion`` images may be given, and the flags (``doubleSided``, ``alphaMode``,
    ``alphaCutoff``), ``emissiveFactor`` and ``KHR_texture_transform`` (UVs written through its inverse) are
    written. None: castex's own material (all three textures, factors 1, single-sided).

    ``layout`` (:func:`castex.export.nodes.node_layout`): the input's nodes and meshes, each primitive with its
    own mesh-local vertex accessors; None: one node ``names.node`` and one mesh ``names.mesh``.
    """

    params = list(params or [None] * len(materials))
    for m, textures in enumerate(materials):
        missing = [s for s in TEXTURE_SLOTS if s not in textures]
        if missing and params[m] is None:
            raise ValueError(f"material {m}: missing textures for GLB slots: {missing}")
    pos = geometry["positions"].astype(np.float32)
    nrm = geometry["normals"].astype(np.float32)
    tan = geometry["tangents"].astype(np.float32)
    uv = geometry["uvs"].astype(np.float64).copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # OBJ (v up) -> glTF (origin top-left)
    uv = uv.astype(np.float32)
    faces = geometry["faces"].astype(np.uint32)
    if faces.size and int(faces.max()) >= len(pos):
        raise ValueError("face index out of range")
    slot_of = np.zeros(len(faces), dtype=np.int64) if face_materials is None else np.asarray(face_materials)
    if len(slot_of) != len(faces) or (len(slot_of) and int(slot_of.max()) >= len(materials)):
        raise ValueError(f"face_materials must be [F={len(faces)}] slots < {len(materials)}")
    if any(p and p.get("texture_transform") for p in params):  # the file's UVs: the inverse of the transform
        file_uv = geometry["uvs"].astype(np.float64).copy()
        owner = vertex_materials(faces, slot_of, len(file_uv))
        for m, p in enumerate(params):
            if p and p.get("texture_transform"):
                sel = owner == m
                file_uv[sel] = apply_uv_transform(file_uv[sel], p["texture_transform"], inverse=True)
        uv = file_uv
        uv[:, 1] = 1.0 - uv[:, 1]
        uv = uv.astype(np.float32)

    extra = input_vertex_attributes(geometry, uv, faces, slot_of, params)
    uv = extra.pop("TEXCOORD_0", uv)

    buf = _Buffer()
    accessors: list[dict[str, Any]] = []

    def attribute(arr: np.ndarray, kind: str, with_bounds: bool = False) -> int:
        view = buf.add(np.ascontiguousarray(arr).tobytes(), _ARRAY_BUFFER)
        acc: dict[str, Any] = {"bufferView": view, "componentType": _FLOAT, "count": len(arr), "type": kind}
        if with_bounds:  # required for POSITION; from the float32 values actually stored
            acc["min"] = [float(x) for x in arr.min(axis=0)]
            acc["max"] = [float(x) for x in arr.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    def indices(idx: np.ndarray) -> int:
        view = buf.add(np.ascontiguousarray(idx, dtype=np.uint32).reshape(-1).tobytes(), _ELEMENT_ARRAY_BUFFER)
        accessors.append({"bufferView": view, "componentType": _UINT, "count": int(idx.size), "type": "SCALAR"})
        return len(accessors) - 1

    if layout is not None:
        gltf_meshes = _layout_meshes(layout, uv, attribute, indices, extra)
    else:
        attrs = {
            "POSITION": attribute(pos, "VEC3", with_bounds=True),
            "NORMAL": attribute(nrm, "VEC3"),
            "TANGENT": attribute(tan, "VEC4"),
            "TEXCOORD_0": attribute(uv, "VEC2"),
        }
        for key, arr in extra.items():  # the input's other UV sets and its vertex colours
            attrs[key] = attribute(arr, "VEC4" if key.startswith("COLOR_") else "VEC2")
        primitives = []
        for m in range(len(materials)):
            idx = faces[slot_of == m].reshape(-1)
            if not idx.size:
                continue
            primitives.append({"attributes": attrs, "indices": indices(idx), "material": m, "mode": _TRIANGLES})
        gltf_meshes = [{"name": names.mesh, "primitives": primitives}]

    image_names = {f.key: f.name for f in gltf_profile().files}  # the GLB's images always follow glTF's packing
    slot_image = {"base_color": image_names["albedo"], "metallic_roughness": image_names["orm"],
                  "normal": image_names["normal"]}
    slot_image.update({"emissive": "Emissive", "occlusion": "Occlusion"})
    images, gltf_materials = [], []
    used_extensions: set[str] = set()
    for m, textures in enumerate(materials):
        if params[m] is not None:
            material, slot_images = _kept_material(params[m], textures, len(images), names.material(m))
            for slot in slot_images:
                images.append({"name": names.texture(m, slot_image[slot]), "mimeType": "image/png",
                               "bufferView": buf.add(textures[slot])})
            used_extensions |= set(material.pop("_extensions", ()))
            gltf_materials.append(material)
            continue
        first = len(images)
        for slot in TEXTURE_SLOTS:
            images.append({"name": names.texture(m, slot_image[slot]), "mimeType": "image/png",
                           "bufferView": buf.add(textures[slot])})
        gltf_materials.append({
            "name": names.material(m),
            "pbrMetallicRoughness": {
                "baseColorTexture": {"index": first},
                "metallicRoughnessTexture": {"index": first + 1},
                "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                "metallicFactor": 1.0,
                "roughnessFactor": 1.0,
            },
            "normalTexture": {"index": first + 2, "scale": 1.0},
            "doubleSided": False,
        })

    asset: dict[str, Any] = {"version": "2.0", "generator": f"castex {__version__}"}
    if metadata:
        # round-trip through JSON so numpy scalars / Paths become plain values
        asset["extras"] = json.loads(json.dumps(metadata, default=_json_default))
    doc = {
        "asset": asset,
        "scene": 0,
        "scenes": [{"name": names.node, "nodes": [0]}] if layout is None else [layout["scene"]],
        "nodes": [{"name": names.node, "mesh": 0}] if layout is None else layout["nodes"],
        "meshes": gltf_meshes,
        "materials": gltf_materials,
        "samplers": [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR, "wrapS": _REPEAT, "wrapT": _REPEAT}],
        "images": images,
        "textures": [{"sampler": 0, "source": i} for i in range(len(images))],
        "accessors": accessors,
        "bufferViews": buf.views,
        "buffers": [{"byteLength": len(buf.data)}],
    }
    if not images:  # glTF forbids empty arrays
        for key in ("samplers", "images", "textures"):
            del doc[key]
    if used_extensions:
        doc["extensionsUsed"] = sorted(used_extensions)
    return pack_glb(doc, bytes(buf.data))


def input_vertex_attributes(geometry: dict[str, Any], uv: np.ndarray, faces: np.ndarray, slot_of: np.ndarray,
                            params: list[dict[str, Any] | None]) -> dict[str, np.ndarray]:
    """The vertex attributes besides POSITION/NORMAL/TANGENT that the GLB keeps from the input (issue #21).

    ``uv`` ``[V, 2]`` float32: castex's UVs as written (glTF v-down, texture transform undone). Every material
    ``m`` trains on its UV set ``params[m]["uv_set"]`` (0 for castex's own material): its vertices get ``uv`` in
    ``TEXCOORD_<that set>`` and the input's values in every other set (``geometry["uv_sets"]``); so the
    identity round trip gives every set back as it came. ``COLOR_0`` (``geometry["colors"]`` ``[V, 4]``, linear)
    is written as it came for the vertices of materials whose base colour goes out untrained
    (``params[m]["_colors_absorbed"]`` False); where castex's trained albedo absorbed the colours (its initial
    albedo was the texture/factor × COLOR_0, :mod:`castex.stages.import_asset`) their RGB is written as 1 —
    the "a trained map absorbs its factor" rule of the material factors, since glTF multiplies the base colour by
    COLOR_0 and would otherwise apply it twice. Alpha is kept (castex does not train alpha).
    → ``{"TEXCOORD_k": [V, 2] float32, "COLOR_0": [V, 4] float32}`` (only what differs from castex's plain
    TEXCOORD_0; a returned ``TEXCOORD_0`` replaces ``uv``).
    """
    uv_sets: dict[int, np.ndarray] = geometry.get("uv_sets") or {}
    colors = geometry.get("colors")
    trained_set = [int((p or {}).get("uv_set", 0)) for p in params]
    if not uv_sets and colors is None and not any(trained_set):
        return {}
    count = len(uv)
    owner = vertex_slots(faces, slot_of, count) if len(params) > 1 else np.zeros(count, dtype=np.int64)
    vertex_set = np.asarray(trained_set, dtype=np.int64)[owner] if params else np.zeros(count, dtype=np.int64)
    out: dict[str, np.ndarray] = {}
    keys = sorted(set(uv_sets) | set(trained_set))
    for k in range(max(keys) + 1 if keys else 0):  # glTF: TEXCOORD_n indices are contiguous from 0
        if k in uv_sets:
            arr = np.asarray(uv_sets[k], dtype=np.float64).copy()
            arr[:, 1] = 1.0 - arr[:, 1]  # OBJ (v up) -> glTF (origin top-left)
        else:
            arr = np.zeros((count, 2))
        arr = np.where((vertex_set == k)[:, None], uv.astype(np.float64), np.nan_to_num(arr, nan=0.0))
        out[f"TEXCOORD_{k}"] = arr.astype(np.float32)
    if not (vertex_set != 0).any():  # every vertex trains on set 0: TEXCOORD_0 is castex's ``uv`` itself
        out.pop("TEXCOORD_0", None)
    if colors is not None:
        col = np.asarray(colors, dtype=np.float64).copy()
        absorbed = np.array([(p is None) or bool(p.get("_colors_absorbed", False)) for p in params])[owner] \
            if params else np.ones(count, dtype=bool)
        col[absorbed, :3] = 1.0
        out["COLOR_0"] = np.clip(col, 0.0, 1.0).astype(np.float32)
    return out


def _layout_meshes(layout: dict[str, Any], uv: np.ndarray, attribute, indices,
                   extra: dict[str, np.ndarray] | None = None) -> list[dict[str, Any]]:
    """The glTF meshes of a node layout: one set of accessors per piece (shared by its primitives), mesh-local
    positions / normals / tangents, the file UVs ``uv`` ``[V, 2]`` (glTF convention) of the piece's vertices."""
    out = []
    for mesh in layout["meshes"]:
        written: dict[int, dict[str, int]] = {}
        primitives = []
        for prim in mesh["primitives"]:
            piece = prim["piece"]
            if id(piece) not in written:
                written[id(piece)] = {
                    "POSITION": attribute(piece["positions"].astype(np.float32), "VEC3", with_bounds=True),
                    "NORMAL": attribute(piece["normals"].astype(np.float32), "VEC3"),
                    "TANGENT": attribute(piece["tangents"].astype(np.float32), "VEC4"),
                    "TEXCOORD_0": attribute(uv[piece["vertices"]], "VEC2"),
                    # the input's other UV sets and vertex colours (input_vertex_attributes)
                    **{k: attribute(a[piece["vertices"]], "VEC4" if k.startswith("COLOR_") else "VEC2")
                       for k, a in (extra or {}).items()},
                }
            primitives.append({"attributes": written[id(piece)], "indices": indices(prim["faces"]),
                               "material": prim["slot"], "mode": _TRIANGLES})
        out.append({**({"name": mesh["name"]} if "name" in mesh else {}), "primitives": primitives})
    return out


def _kept_material(p: dict[str, Any], textures: dict[str, bytes], first: int, name: str
                   ) -> tuple[dict[str, Any], list[str]]:
    """glTF material JSON for kept params ``p`` with the images ``textures`` has; returns it and the slots whose
    images it references, in order (image ``first + i``, texture ``first + i``)."""
    order = [s for s in ("base_color", "metallic_roughness", "normal", "emissive", "occlusion") if s in textures]
    index = {s: first + i for i, s in enumerate(order)}
    transform = p.get("texture_transform")
    ext = ({"KHR_texture_transform": {k: v for k, v in (("offset", transform["offset"]),
                                                         ("rotation", transform["rotation"]),
                                                         ("scale", transform["scale"]))}} if transform else None)

    overridden = p.get("transform_tex_coords") or {}  # slots whose file transform had its own texCoord

    def ref(slot: str, **extra) -> dict[str, Any]:
        r: dict[str, Any] = {"index": index[slot], **extra}
        tex_coord = int((p.get("_written_tex_coords") or {}).get(slot, 0))  # the UV set it lives on
        # where the file named the set in KHR_texture_transform's texCoord (it overrides the textureInfo's), it
        # is named there again and the textureInfo's stays the file's (what a viewer without the extension reads)
        info = int((p.get("info_tex_coords") or {}).get(slot, tex_coord)) if ext and slot in overridden else tex_coord
        if info:
            r["texCoord"] = info
        if ext:
            r["extensions"] = json.loads(json.dumps(ext))
            if slot in overridden:
                r["extensions"]["KHR_texture_transform"]["texCoord"] = tex_coord
        return r

    pbr: dict[str, Any] = {"baseColorFactor": [float(x) for x in p["base_color_factor"]],
                           "metallicFactor": float(p["metallic_factor"]),
                           "roughnessFactor": float(p["roughness_factor"])}
    if "base_color" in index:
        pbr["baseColorTexture"] = ref("base_color")
    if "metallic_roughness" in index:
        pbr["metallicRoughnessTexture"] = ref("metallic_roughness")
    material: dict[str, Any] = {"name": name, "pbrMetallicRoughness": pbr}
    if "normal" in index:
        material["normalTexture"] = ref("normal", scale=float(p.get("normal_scale", 1.0)))
    if "occlusion" in index:
        material["occlusionTexture"] = ref("occlusion", strength=float(p.get("occlusion_strength", 1.0)))
    if "emissive" in index:
        material["emissiveTexture"] = ref("emissive")
    if any(float(x) for x in p.get("emissive_factor", [0, 0, 0])):
        material["emissiveFactor"] = [float(x) for x in p["emissive_factor"]]
    if p.get("alpha_mode", "OPAQUE") != "OPAQUE":
        material["alphaMode"] = p["alpha_mode"]
        if p["alpha_mode"] == "MASK":
            material["alphaCutoff"] = float(p.get("alpha_cutoff", 0.5))
    material["doubleSided"] = bool(p.get("double_sided", False))
    if ext and index:
        material["_extensions"] = ["KHR_texture_transform"]
    return material, order


def pack_glb(doc: dict[str, Any], binary: bytes) -> bytes:
    """GLB container: header + JSON chunk (space-padded) + BIN chunk (zero-padded)."""
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    binary = binary + b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return b"".join([
        struct.pack("<III", _GLB_MAGIC, 2, total),
        struct.pack("<II", len(js), _JSON_CHUNK), js,
        struct.pack("<II", len(binary), _BIN_CHUNK), binary,
    ])


def glb_textures(ctx) -> list[dict[str, bytes]]:
    """8-bit PNG bytes of the GLB slots, per material; normals in glTF's OpenGL convention whatever the map files use.

    With the ``gltf`` profile at 8 bits the map files (when written) hold exactly these bytes: they are embedded.
    """

    cfg = ctx.cfg
    if ctx.profile.name == "gltf" and cfg.bit_depth == 8 and ctx.files_written:  # maps/obj ran first
        files = ctx.map_files()  # identical bytes: embed the files themselves
        return [{"base_color": files[ctx.names.key("albedo", m)].read_bytes(),
                 "metallic_roughness": files[ctx.names.key("orm", m)].read_bytes(),
                 "normal": files[ctx.names.key("normal", m)].read_bytes()} for m in range(len(ctx.names.slots))]
    gltf = {f.key: f for f in gltf_profile().files}
    out = []
    for maps in ctx.sets:  # an imported, untrained map: the input file's own pixels (profiles.file_pixels)
        src = channel_sources(maps, "opengl")
        out.append({"base_color": png_bytes(file_pixels(gltf["albedo"], src, maps, "opengl", 8), color=True),
                    "metallic_roughness": png_bytes(file_pixels(gltf["orm"], src, maps, "opengl", 8)),
                    "normal": png_bytes(file_pixels(gltf["normal"], src, maps, "opengl", 8))})
    return out


def input_material(mesh: MeshData, m: int) -> tuple[dict[str, Any] | None, dict[str, np.ndarray]]:
    """Slot ``m``'s input material: its params (``meta["material_params"]``, None when the mesh has none) and its
    images — only where the export's UVs are the input's (``unwrap`` kept them), else ``{}``."""
    all_params = mesh.meta.get("material_params") or []
    if m >= len(all_params) or not all_params[m]:
        return None, {}
    unwrap = mesh.meta.get("unwrap") or {}
    per = unwrap.get("materials") or []
    source = per[m]["uv_source"] if m < len(per) else unwrap.get("uv_source", "input")
    p = dict(all_params[m])
    if source != "input":
        p["texture_transform"] = None  # the UVs are castex's own
        return p, {}
    return p, dict(mesh.texture_sets()[m]) if m < len(mesh.texture_sets()) else {}


def glb_materials(ctx) -> tuple[list[dict[str, bytes]], list[dict[str, Any] | None]]:
    """Per slot: the PNG images and the material params :func:`build_glb` writes.

    Without input params: castex's three textures (:func:`glb_textures`). With them
    (:func:`castex.materials.export_sources`): an untrained map goes out as it came in — the input's image and
    factor, or its factor alone; a trained one as castex's texture with factor 1 (it absorbed the factor); the
    base colour keeps the input image's alpha channel; emissive and occlusion images are the input's.
    """

    base = glb_textures(ctx)
    gltf = {f.key: f for f in gltf_profile().files}
    textures_out, params_out = [], []
    for m, (maps, textures) in enumerate(zip(ctx.sets, base)):
        p, images = input_material(ctx.mesh, m)
        if p is None:
            textures_out.append(textures)
            params_out.append(None)
            continue
        src = export_sources(maps, images, p)
        kept: dict[str, bytes] = {}
        bcf = list(p.get("base_color_factor") or [1.0, 1.0, 1.0, 1.0])
        if src["kd"] == "file":
            kept["base_color"] = png_bytes(images["base_color"], color=True)
        elif src["kd"] == "factor":
            pass
        else:
            bcf[:3] = [1.0, 1.0, 1.0]
            alpha = images.get("base_color")
            if alpha is not None and alpha.shape[2] == 4 and tuple(alpha.shape[:2]) == maps.size:
                rgb = file_pixels(gltf["albedo"], channel_sources(maps, "opengl"), maps, "opengl", 8)
                a = alpha[..., 3:4] if alpha.dtype == np.uint8 else np.rint(alpha[..., 3:4] / 257.0).astype(np.uint8)
                kept["base_color"] = png_bytes(np.concatenate([rgb, a], axis=2), color=True)
            else:
                kept["base_color"] = textures["base_color"]
        rough, metal = p.get("roughness_factor"), p.get("metallic_factor")
        if src["roughness"] == src["metallic"] == "file":
            kept["metallic_roughness"] = png_bytes(images["metallic_roughness"])
        elif not src["roughness"] == src["metallic"] == "factor":
            kept["metallic_roughness"], rough, metal = textures["metallic_roughness"], 1.0, 1.0
        if src["normal"] != "none":
            kept["normal"] = textures["normal"]
        for slot in ("emissive", "occlusion"):
            if slot in images:
                kept[slot] = png_bytes(images[slot], color=slot == "emissive")
        p.update(base_color_factor=bcf, roughness_factor=1.0 if rough is None else rough,
                 metallic_factor=1.0 if metal is None else metal)
        if src["normal"] != "file":
            p["normal_scale"] = 1.0
        # each texture's UV set: an input image keeps the input's texCoord, castex's trained maps live on the
        # material's trained set; COLOR_0 is absorbed where the base colour was trained (input_vertex_attributes)
        own = {"base_color": src["kd"] == "file", "metallic_roughness": src["roughness"] == src["metallic"] == "file",
               "normal": src["normal"] == "file", "emissive": True, "occlusion": True}
        p["_written_tex_coords"] = {s: int((p.get("tex_coords") or {}).get(s, 0)) if own[s] else int(p.get("uv_set", 0))
                                    for s in kept}
        p["_colors_absorbed"] = src["kd"] == "map"
        textures_out.append(kept)
        params_out.append(p)
    return textures_out, params_out


def png_bytes(pixels: np.ndarray, *, color: bool = False) -> bytes:
    """Encode ``[H, W, C]`` uint8/uint16 as PNG bytes (same writer as the map files)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = write_image(Path(tmp) / "t.png", pixels, color=color)
        return path.read_bytes()


def export_glb(ctx) -> dict[str, Path]:
    """Exporter ``glb``: ``asset.glb``, one primitive + material per slot, embedded 8-bit textures, ``asset.extras``."""
    path = Path(ctx.out_dir) / "asset.glb"
    textures, params = glb_materials(ctx)
    layout, notes = node_layout(ctx.mesh, ctx.geometry)  # the input's node tree (castex.export.nodes)
    if (warning := node_warning(notes)) and warning not in ctx.warnings:
        ctx.warnings.append(warning)
    data = build_glb(ctx.geometry, textures, ctx.names,
                     face_materials=ctx.mesh.face_materials, metadata=ctx.metadata, params=params, layout=layout)
    if layout is None:
        ctx.written_names.update(nodes=[ctx.names.node], meshes=[ctx.names.mesh])
    else:  # a nameless input node or mesh stays nameless (None)
        ctx.written_names.update(nodes=[n.get("name") for n in layout["nodes"]],
                                 meshes=[m.get("name") for m in layout["meshes"]])
    return {"glb": write_bytes_atomic(path, data)}
