"""glTF vertex attributes trimesh does not read for castex: every ``TEXCOORD_n`` and ``COLOR_0`` (issue #21).

trimesh reads ``TEXCOORD_0`` only, and ``COLOR_0`` through its 8-bit colour visuals (float colours lose
precision, and a textured primitive keeps them only as an untyped attribute). So castex reads these two
attribute kinds from the file's accessors itself (hand-written: no installed glTF library decodes accessors to
arrays; pygltflib only parses the JSON). Primitives are matched to trimesh's geometries by their data (the
POSITION and index arrays as stored), whatever names and order trimesh gives them.
"""

from __future__ import annotations

import base64
import hashlib
import struct
from pathlib import Path
from typing import Any
from urllib.parse import unquote

import numpy as np

from ..io import resolve_inside
from .unwrap import rasterize_uv

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


class _Reader:
    """Accessors of one glTF document as float64 arrays (normalized integers mapped as glTF §3.11 says)."""

    def __init__(self, path: Path, doc: dict[str, Any]) -> None:
        self.path, self.doc = path, doc
        self._buffers: dict[int, bytes] = {}

    def buffer(self, index: int) -> bytes:
        if index not in self._buffers:
            buf = self.doc["buffers"][index]
            uri = buf.get("uri")
            if uri is None:  # the GLB's BIN chunk, right after the (4-byte padded) JSON chunk
                raw = self.path.read_bytes()
                json_len = struct.unpack_from("<I", raw, 12)[0]
                start = 20 + json_len + (-json_len % 4)
                bin_len = struct.unpack_from("<I", raw, start)[0]
                data = raw[start + 8:start + 8 + bin_len]
            elif str(uri).startswith("data:"):
                data = base64.b64decode(str(uri).split(",", 1)[1])
            else:
                data = resolve_inside(self.path.parent, unquote(str(uri)), referrer=self.path,
                                      what="buffer").read_bytes()
            self._buffers[index] = data
        return self._buffers[index]

    def accessor(self, index: int, *, raw: bool = False) -> np.ndarray:
        """``[count, width]`` float64 (``raw``: the stored values, not normalized). Sparse accessors: ValueError."""
        acc = self.doc["accessors"][index]
        if acc.get("sparse") is not None:
            raise ValueError(f"accessor {index} is sparse")
        dtype = np.dtype(_COMPONENTS[int(acc["componentType"])]).newbyteorder("<")
        width, count = _WIDTH[acc["type"]], int(acc["count"])
        if acc.get("bufferView") is None:
            out = np.zeros((count, width))
        else:
            view = self.doc["bufferViews"][acc["bufferView"]]
            data = self.buffer(int(view["buffer"]))
            start = int(view.get("byteOffset", 0)) + int(acc.get("byteOffset", 0))
            stride = int(view.get("byteStride") or dtype.itemsize * width)
            need = stride * (count - 1) + dtype.itemsize * width if count else 0
            chunk = np.frombuffer(data, dtype=np.uint8, count=need, offset=start)
            full = np.zeros(stride * count, dtype=np.uint8)
            full[:need] = chunk
            out = full.reshape(count, stride)[:, :dtype.itemsize * width].copy().view(dtype).reshape(count, width)
            out = out.astype(np.float64)
        if not raw and acc.get("normalized") and dtype.kind in "iu":
            top = float(np.iinfo(dtype).max)
            out = np.maximum(out / top, -1.0)  # glTF: signed c / max(c / (2^(n-1) - 1), -1); unsigned c / (2^n - 1)
        return out


def gltf_primitive_attributes(path: str | Path, doc: dict[str, Any]) -> list[dict[str, Any]]:
    """Every triangle primitive of ``doc`` (the file's JSON): its POSITION / indices (to match trimesh's geometry) and its extra attributes.

    → one ``{"mesh", "primitive", "positions" [N, 3], "indices" [K], "uv_sets" {k: [N, 2] glTF v-down},
    "colors" [N, 4] or None, "errors": [str]}`` per primitive of the document's meshes.
    """
    path = Path(path)
    reader = _Reader(path, doc)
    out: list[dict[str, Any]] = []
    for mi, mesh in enumerate(doc.get("meshes", []) or []):
        for pi, prim in enumerate((mesh or {}).get("primitives", []) or []):
            attrs = (prim or {}).get("attributes") or {}
            if int(prim.get("mode", 4)) != 4 or "POSITION" not in attrs:
                continue
            entry: dict[str, Any] = {"mesh": mi, "primitive": pi, "uv_sets": {}, "colors": None, "errors": []}
            try:
                entry["positions"] = reader.accessor(int(attrs["POSITION"])).astype(np.float32)
                entry["indices"] = (reader.accessor(int(prim["indices"]), raw=True).reshape(-1).astype(np.int64)
                                    if prim.get("indices") is not None else None)
            except (KeyError, IndexError, ValueError, TypeError, OSError) as exc:
                entry["errors"].append(f"POSITION: {exc}")
                continue
            for name, acc in attrs.items():
                try:
                    if name.startswith("TEXCOORD_") and name[9:].isdigit():
                        entry["uv_sets"][int(name[9:])] = reader.accessor(int(acc))[:, :2]
                    elif name == "COLOR_0":
                        c = reader.accessor(int(acc))
                        entry["colors"] = c if c.shape[1] == 4 else np.concatenate([c[:, :3], np.ones((len(c), 1))],
                                                                                   axis=1)
                except (KeyError, IndexError, ValueError, TypeError, OSError) as exc:
                    entry["errors"].append(f"{name}: {exc}")
            out.append(entry)
    return out


class PrimitiveMatcher:
    """Finds the glTF primitive a trimesh geometry came from (same POSITION values and triangle indices)."""

    def __init__(self, path: str | Path, doc: dict[str, Any]) -> None:
        self.prims = gltf_primitive_attributes(path, doc)
        # candidates by a digest of their POSITION bytes: matching stays linear in the scene's size
        self._by_key: dict[tuple, list[dict[str, Any]]] = {}
        for p in self.prims:
            if "positions" in p:
                self._by_key.setdefault(self._key(p["positions"]), []).append(p)

    @staticmethod
    def _key(v32: np.ndarray) -> tuple:
        return v32.shape, hashlib.blake2b(np.ascontiguousarray(v32).tobytes(), digest_size=16).digest()

    def extras(self, vertices: np.ndarray, faces: np.ndarray) -> dict[str, Any]:
        """``{"uv_sets": {k: [V, 2] OBJ convention}, "colors": [V, 4] or None}`` of the geometry (empty when no
        primitive matches)."""
        v32 = np.asarray(vertices, dtype=np.float32)
        f = np.asarray(faces, dtype=np.int64).reshape(-1)
        for p in self._by_key.get(self._key(v32), []):
            if not np.array_equal(p["positions"], v32):
                continue
            idx = p["indices"] if p["indices"] is not None else np.arange(len(v32))
            if len(idx) != len(f) or not np.array_equal(idx, f):
                continue
            uv_sets = {}
            for k, uv in p["uv_sets"].items():
                uv = uv.copy()
                uv[:, 1] = 1.0 - uv[:, 1]  # glTF top-left origin → castex/OBJ bottom-left (as trimesh does)
                uv_sets[k] = uv
            return {"uv_sets": uv_sets, "colors": None if p["colors"] is None else p["colors"].copy()}
        return {"uv_sets": {}, "colors": None}


def train_uv_set(params: dict[str, Any]) -> int:
    """The UV set castex trains material ``params`` on: its base colour texture's ``texCoord``, else the first
    of metallic-roughness, normal, emissive, occlusion that has a texture, else 0."""
    sets = params.get("tex_coords") or {}
    for slot in ("base_color", "metallic_roughness", "normal", "emissive", "occlusion"):
        if slot in sets:
            return int(sets[slot])
    return 0


def bake_vertex_colors(uvs: np.ndarray, faces: np.ndarray, colors: np.ndarray, size: int) -> np.ndarray:
    """Vertex colours laid into texture space: ``[size, size, C]`` float64 (row 0 = top, v = 1).

    uvs ``[V, 2]`` (OBJ convention), faces ``[F, 3]``, colors ``[V, C]``. Each texel whose centre lies in a UV
    triangle (:func:`castex.mesh.unwrap.rasterize_uv`, the rasterization the UV checks and the gutter use) takes
    the barycentric interpolation of its corners' colours, which is what a renderer shows there; the other
    texels take their nearest covered texel's (so filtering at island edges reads no foreign colour), and all
    texels take the mean colour when no triangle covers any.
    """
    from scipy import ndimage

    uvs, colors = np.asarray(uvs, dtype=np.float64), np.asarray(colors, dtype=np.float64)
    fid = rasterize_uv(uvs, faces, size)
    out = np.empty((size, size, colors.shape[1]))
    inside = fid >= 0
    if not inside.any():
        out[:] = colors[np.unique(faces)].mean(axis=0)
        return out
    rows, cols = np.nonzero(inside)
    f = np.asarray(faces, dtype=np.int64)[fid[rows, cols]]  # [T, 3]
    p = np.stack([(cols + 0.5) / size, 1.0 - (rows + 0.5) / size], axis=1)  # texel centres, OBJ convention
    a, b, c = uvs[f[:, 0]], uvs[f[:, 1]], uvs[f[:, 2]]
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    safe = np.where(np.abs(den) > 1e-300, den, 1.0)
    w1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / safe
    w2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / safe
    w = np.clip(np.stack([1.0 - w1 - w2, w1, w2], axis=1), 0.0, 1.0)
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    out[rows, cols] = np.einsum("tk,tkc->tc", w, colors[f])
    _, (ri, ci) = ndimage.distance_transform_edt(~inside, return_indices=True)
    out[~inside] = out[ri[~inside], ci[~inside]]
    return out
