"""The mesh data every stage passes around, and its on-disk form.

Conventions (DESIGN §5), stated once here:

- right-handed, +Y up; after the preprocess stage positions are in the
  normalized frame (centred, largest extent ``target_extent`` = 2) and
  ``to_original`` maps them back to the artist's coordinates;
- ``uvs`` follow the OBJ / trimesh convention: origin at the bottom-left of the
  image, v up, so texel row ``(1 - v) * H`` (glTF's top-left origin is converted on
  load and on export);
- attributes are per vertex: a UV seam is two vertices at the same position, and so
  is a hard edge (two vertices at one position with different normals). ``normals``
  are the file's own (OBJ ``vn``, glTF ``NORMAL``) wherever the file has them; only a
  file without normals gets computed ones (preprocess, ``mesh.smooth_angle_deg`` and
  OBJ smoothing groups ``smooth_groups``);
- ``tangents`` are ``[V, 4]``: xyz tangent and w = ±1 handedness, bitangent =
  w · cross(normal, tangent), as glTF specifies (MikkTSpace-compatible);
- materials: ``face_materials`` ``[F]`` gives each face's material slot, an index
  into ``meta["material_names"]``; None means one material. Each slot has its own
  texture set and its UVs are in that set's own [0, 1]² (see
  :mod:`castex.materials` for how the training packs the sets side by side);
- source textures: ``textures`` is the material of a single-material mesh (other
  code reads it); a mesh with several slots keeps ``textures`` empty and holds
  slot ``m``'s images in ``material_textures[m]``. :meth:`MeshData.texture_sets`
  reads either form as one list.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io import loads_json, save_npz_atomic, _json_default

# texture slots a loaded mesh may carry (the artist's own material)
TEXTURE_SLOTS = ("base_color", "metallic_roughness", "normal")


@dataclass
class MeshData:
    """A triangle mesh with optional per-vertex UVs, normals and tangents.

    positions: ``[V, 3]`` float64; faces: ``[F, 3]`` int64 (counter-clockwise front);
    uvs: ``[V, 2]`` float64 or None; normals: ``[V, 3]`` unit or None;
    tangents: ``[V, 4]`` or None; to_original: ``[4, 4]`` affine mapping these
    positions to the input file's coordinates (identity until normalized);
    textures: the source material's images by slot (``[H, W, C]`` pixels as stored
    in the file: uint8, uint16 or float32, see :func:`castex.images.read_image`;
    base colour sRGB-encoded unless float) of a single-material mesh; face_materials:
    ``[F]`` material slot per face or None (one material); material_textures: one
    dict like ``textures`` per slot when there are several slots (else empty);
    smooth_groups: ``[F]`` int64 OBJ smoothing group per face as the file's ``s`` lines
    give it (0 = ``s off`` / ``s 0``: flat; k = ``s k``), None when the file has no ``s``
    line (glTF, PLY); it only matters when the file has no normals. meta: free-form provenance.
    uv_sets: every UV set of the input file as it came, ``{k: [V, 2]}`` for glTF ``TEXCOORD_k`` (OBJ
    convention, NaN rows where a primitive lacks set k; empty for OBJ/PLY). ``uvs`` is the set castex trains
    on (per material: the set its textures name, ``material_params[m]["uv_set"]``); the export writes every
    other set back from here. colors: ``[V, 4]`` linear RGBA of glTF ``COLOR_0`` (normalized integers read as
    [0, 1]; RGB gets alpha 1) or None. Both follow the vertices through every stage that keeps an index map
    to the input (:meth:`carry_attributes`) and are dropped (with a warning) where none exists (decimation).
    face_sources: ``[F]`` int64 per face, the index into ``meta["scene_tree"]["sources"]`` of the input
    (node, mesh, primitive) it came from (:mod:`castex.mesh.nodes`), so the export can write the surface
    back under the input's nodes; None when the input's node tree is not kept.
    """

    positions: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None = None
    normals: np.ndarray | None = None
    tangents: np.ndarray | None = None
    to_original: np.ndarray = field(default_factory=lambda: np.eye(4))
    textures: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    face_materials: np.ndarray | None = None
    material_textures: list[dict[str, np.ndarray]] = field(default_factory=list)
    smooth_groups: np.ndarray | None = None
    uv_sets: dict[int, np.ndarray] = field(default_factory=dict)
    colors: np.ndarray | None = None
    face_sources: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.positions = np.ascontiguousarray(self.positions, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        if self.positions.ndim != 2 or self.positions.shape[1] != 3:
            raise ValueError(f"positions must be [V, 3], got {self.positions.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must be [F, 3], got {self.faces.shape}")
        for name, width in (("uvs", 2), ("normals", 3), ("tangents", 4)):
            value = getattr(self, name)
            if value is not None:
                value = np.ascontiguousarray(value, dtype=np.float64)
                if value.shape != (len(self.positions), width):
                    raise ValueError(f"{name} must be [V={len(self.positions)}, {width}], got {value.shape}")
                setattr(self, name, value)
        self.to_original = np.asarray(self.to_original, dtype=np.float64).reshape(4, 4)
        if self.face_materials is not None:
            self.face_materials = np.ascontiguousarray(self.face_materials, dtype=np.int64).reshape(-1)
            if len(self.face_materials) != len(self.faces):
                raise ValueError(f"face_materials must be [F={len(self.faces)}], got {self.face_materials.shape}")
            if len(self.face_materials) and self.face_materials.min() < 0:
                raise ValueError("face_materials must be non-negative material slot indices")
        if self.smooth_groups is not None:
            self.smooth_groups = np.ascontiguousarray(self.smooth_groups, dtype=np.int64).reshape(-1)
            if len(self.smooth_groups) != len(self.faces):
                raise ValueError(f"smooth_groups must be [F={len(self.faces)}], got {self.smooth_groups.shape}")
        if self.face_sources is not None:
            self.face_sources = np.ascontiguousarray(self.face_sources, dtype=np.int64).reshape(-1)
            if len(self.face_sources) != len(self.faces):
                raise ValueError(f"face_sources must be [F={len(self.faces)}], got {self.face_sources.shape}")
        self.uv_sets = {int(k): np.ascontiguousarray(v, dtype=np.float64) for k, v in (self.uv_sets or {}).items()}
        for k, v in self.uv_sets.items():
            if v.shape != (len(self.positions), 2):
                raise ValueError(f"uv_sets[{k}] must be [V={len(self.positions)}, 2], got {v.shape}")
        if self.colors is not None:
            self.colors = np.ascontiguousarray(self.colors, dtype=np.float64)
            if self.colors.shape != (len(self.positions), 4):
                raise ValueError(f"colors must be [V={len(self.positions)}, 4], got {self.colors.shape}")

    def carry_attributes(self, source: "MeshData", index: np.ndarray | None = None) -> "MeshData":
        """Copy ``source``'s :attr:`uv_sets` and :attr:`colors` onto this mesh, whose vertex ``i`` is
        ``source``'s vertex ``index[i]`` (``index`` None: the same vertices). Returns self."""
        pick = (lambda a: a.copy()) if index is None else (lambda a: a[np.asarray(index, dtype=np.int64)])
        self.uv_sets = {k: pick(v) for k, v in source.uv_sets.items()}
        self.colors = None if source.colors is None else pick(source.colors)
        self.__post_init__()
        return self

    def has_extra_attributes(self) -> bool:
        """Whether the mesh carries input vertex attributes besides ``uvs``/``normals`` (UV sets, colours)."""
        return bool(self.uv_sets) or self.colors is not None

    def texture_sets(self) -> list[dict[str, np.ndarray]]:
        """The source images of every material slot (``num_materials`` dicts, slot → ``[H, W, C]`` uint8)."""
        count = self.num_materials
        if count == 1 and not self.material_textures:
            return [self.textures]
        sets = list(self.material_textures)
        return sets[:count] + [{} for _ in range(count - len(sets))]

    @property
    def num_materials(self) -> int:
        """Number of material slots (texture sets): 1 when ``face_materials`` is None."""
        if self.face_materials is None or not len(self.face_materials):
            return 1
        return max(int(self.face_materials.max()) + 1, len(self.meta.get("material_names") or []))

    @property
    def num_vertices(self) -> int:
        return int(len(self.positions))

    @property
    def num_faces(self) -> int:
        return int(len(self.faces))

    def original_positions(self) -> np.ndarray:
        """``[V, 3]`` positions in the input file's coordinates."""
        homo = np.concatenate([self.positions, np.ones((self.num_vertices, 1))], axis=1)
        return (homo @ self.to_original.T)[:, :3]

    # --- on-disk form: one .npz, exact round trip ---------------------------
    def save(self, path: str | Path) -> Path:
        arrays: dict[str, np.ndarray] = {
            "positions": self.positions,
            "faces": self.faces,
            "to_original": self.to_original,
            "meta_json": np.frombuffer(_dump_meta(self.meta), dtype=np.uint8),
        }
        for name in ("uvs", "normals", "tangents", "face_materials", "smooth_groups", "colors", "face_sources"):
            if getattr(self, name) is not None:
                arrays[name] = getattr(self, name)
        for k, v in self.uv_sets.items():
            arrays[f"uvset_{k}"] = v
        for slot, image in self.textures.items():
            arrays[f"texture_{slot}"] = image
        for m, images in enumerate(self.material_textures):
            for slot, image in images.items():
                arrays[f"material{m}_texture_{slot}"] = image
        if self.material_textures:
            arrays["material_texture_count"] = np.array(len(self.material_textures), dtype=np.int64)
        return save_npz_atomic(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "MeshData":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                kw: dict[str, Any] = {k: data[k] for k in ("positions", "faces", "to_original")}
                for name in ("uvs", "normals", "tangents", "face_materials", "smooth_groups", "colors", "face_sources"):
                    kw[name] = data[name] if name in data else None
                kw["uv_sets"] = {int(k[len("uvset_"):]): data[k] for k in data.files if k.startswith("uvset_")}
                kw["textures"] = {k[len("texture_"):]: data[k] for k in data.files if k.startswith("texture_")}
                count = int(data["material_texture_count"]) if "material_texture_count" in data else 0
                kw["material_textures"] = [
                    {k[len(f"material{m}_texture_"):]: data[k] for k in data.files if k.startswith(f"material{m}_texture_")}
                    for m in range(count)]
                kw["meta"] = _load_meta(data["meta_json"].tobytes()) if "meta_json" in data else {}
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"not a castex mesh file ({exc})", path=path,
                             hint="rerun the stage that writes it (e.g. `castex texture ... --no-resume`)") from exc
        return cls(**kw)


def _dump_meta(meta: dict[str, Any]) -> bytes:
    import json

    return json.dumps(meta, default=_json_default).encode()


def _load_meta(raw: bytes) -> dict[str, Any]:

    return loads_json(raw.decode()) if raw else {}
