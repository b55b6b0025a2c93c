"""One texture set per material slot, trained as one tensor: the side-by-side layout.

A mesh with ``M`` material slots (:attr:`castex.mesh.MeshData.face_materials`) has
``M`` texture sets of ``S × S`` texels, each addressed by its slot's own UVs in
[0, 1]². Both optimization stages train them *jointly*, as one :class:`PBRMaps` of
``[S, M·S, C]``: set ``m`` occupies columns ``[m·S, (m+1)·S)``. The renderer is
handed a copy of the mesh whose UVs are moved into that strip
(``u' = (m + u) / M``, ``v' = v``), so every face samples its own set and no
renderer code knows about materials. The export splits the strip back
(:func:`split_material_maps`) and writes one material per set, with the mesh's own
per-slot UVs.

Why a strip and not ``[M, S, S, C]`` layers: the rasterizer, the mip-mapped
sampler (:mod:`castex.render.texture_sampling`), the optimizer and every
checkpoint already handle a ``[H, W, C]`` map; the strip changes none of them.
Filtering cannot mix two sets where the UVs keep inside [0, 1]² with the export's
gutter margin: the tile edge is the same kind of boundary as an island edge.
Scaling ``u`` by ``1/M`` keeps tangent directions (``∂P/∂u`` only changes
length), so normal maps mean the same in the strip and in the exported sets.
"""

from __future__ import annotations

import numpy as np
import torch

from .textures import MAP_NAMES, PBRMaps, linear_to_srgb, maps_from_images
from .mesh import MeshData


def vertex_materials(faces: np.ndarray, face_materials: np.ndarray, num_vertices: int) -> np.ndarray:
    """``[V]`` material slot of every vertex, from faces ``[F, 3]`` and ``face_materials`` ``[F]``.

    Raises ValueError when a vertex is used by faces of two slots (UVs are per
    vertex, so such a vertex must be split first, see
    :func:`castex.mesh.unwrap.split_vertices_by_material`). Unused vertices get 0.
    """
    faces = np.asarray(faces, dtype=np.int64)
    face_materials = np.asarray(face_materials, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or face_materials.shape != (len(faces),):
        raise ValueError(f"faces [F, 3] and face_materials [F] expected, got {faces.shape} and {face_materials.shape}")
    per_corner = np.repeat(face_materials, 3)
    lo = np.full(num_vertices, np.iinfo(np.int64).max)
    hi = np.full(num_vertices, -1)
    np.minimum.at(lo, faces.reshape(-1), per_corner)
    np.maximum.at(hi, faces.reshape(-1), per_corner)
    used = hi >= 0
    shared = used & (lo != hi)
    if shared.any():
        raise ValueError(f"{int(shared.sum())} vertices are shared by faces of different materials")
    return np.where(used, hi, 0)


def strip_uvs(uvs: np.ndarray, faces: np.ndarray, face_materials: np.ndarray | None, count: int) -> np.ndarray:
    """``[V, 2]`` UVs moved into the side-by-side strip of ``count`` sets: ``u' = (m + u) / count``.

    Identity for one set. ``uvs`` ``[V, 2]`` are per-slot UVs (OBJ convention, v up).
    """
    uvs = np.asarray(uvs, dtype=np.float64)
    if count <= 1 or face_materials is None:
        return uvs.copy()
    slot = vertex_materials(faces, face_materials, len(uvs))
    out = uvs.copy()
    out[:, 0] = (slot + uvs[:, 0]) / count
    return out


def strip_mesh(mesh):
    """A copy of ``mesh`` (:class:`castex.mesh.MeshData`) with :func:`strip_uvs` UVs: what the renderer is given."""
    if mesh.num_materials <= 1 or mesh.uvs is None:
        return mesh
    return MeshData(positions=mesh.positions, faces=mesh.faces,
                    uvs=strip_uvs(mesh.uvs, mesh.faces, mesh.face_materials, mesh.num_materials),
                    normals=mesh.normals, tangents=mesh.tangents, to_original=mesh.to_original,
                    textures=mesh.textures, meta=mesh.meta, face_materials=mesh.face_materials)


def strip_size(size: int | tuple[int, int], count: int) -> tuple[int, int]:
    """``(H, W)`` of the strip of ``count`` sets of ``size`` (an int is square)."""
    h, w = (size, size) if isinstance(size, int) else size
    return int(h), int(w) * max(int(count), 1)


def split_material_maps(maps: PBRMaps, count: int) -> list[PBRMaps]:
    """The ``count`` texture sets ``[H, W/count, C]`` of a strip ``[H, W, C]`` (views, not copies)."""
    h, w = maps.size
    if count < 1 or w % count:
        raise ValueError(f"a strip of width {w} does not hold {count} texture sets")
    tile = w // count
    # the input file's pixels of untrained maps (PBRMaps.encoded) are split the same way
    return [PBRMaps(**{n: t[:, m * tile:(m + 1) * tile] for n, t in maps.tensors().items()},
                    encoded={n: p[:, m * tile:(m + 1) * tile] for n, p in maps.encoded.items()}) for m in range(count)]


def join_material_maps(sets: list[PBRMaps]) -> PBRMaps:
    """Inverse of :func:`split_material_maps`: sets of one size side by side."""
    if not sets:
        raise ValueError("no texture sets to join")
    sizes = {s.size for s in sets}
    if len(sizes) != 1:
        raise ValueError(f"texture sets differ in size: {sorted(sizes)}")
    keep = [n for n in sets[0].encoded if all(n in s.encoded and s.encoded[n].dtype == sets[0].encoded[n].dtype
                                              for s in sets)]
    return PBRMaps(**{n: torch.cat([getattr(s, n) for s in sets], dim=1) for n in MAP_NAMES},
                   encoded={n: torch.cat([s.encoded[n] for s in sets], dim=1) for n in keep})


# --------------------------------------------------------------------------- material parameters
# (default_params, apply_uv_transform, texture_transform_matrix live in castex.mesh.material_params, NumPy only)
# What a material holds besides its images, read by castex.mesh.load (``meta["material_params"]``, one dict per
# slot) and written back by the GLB / MTL export. The glTF field names (snake_case); None = "the file does not
# say" (an MTL without Pr: the map starts from texture.init_*). A *trained* map absorbs its factor (the texture
# holds texture × factor, the factor becomes 1); an untrained one is written back as it came: its texture (the
# file's pixels) with its factor, or its factor alone.
FACTOR_OF = {"kd": "base_color_factor", "roughness": "roughness_factor", "metallic": "metallic_factor"}
IMAGE_OF = {"kd": "base_color", "roughness": "metallic_roughness", "metallic": "metallic_roughness",
            "normal": "normal"}


def _is_one(factor) -> bool:
    return factor is None or bool(np.allclose(np.asarray(factor, dtype=np.float64), 1.0, rtol=0, atol=0))


def _encode(name: str, value: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The export encoding of map ``name`` (``[H, W, C]`` float) as integers of ``dtype`` (kd sRGB, others linear)."""
    v = linear_to_srgb(value.clamp(0.0, 1.0)) if name == "kd" else value.clamp(0.0, 1.0)
    top = 255.0 if dtype == torch.uint8 else 65535.0
    return torch.round(v.double() * top).to(torch.int64).clamp(0, int(top)).to(dtype)


def apply_factors(maps: PBRMaps, images: dict, params: dict | None) -> tuple[PBRMaps, list[str]]:
    """Maps of one material (from its images alone, :func:`castex.textures.maps_from_images`) × its factors.

    kd × ``base_color_factor[:3]`` (linear, as glTF multiplies), roughness × ``roughness_factor``, metallic ×
    ``metallic_factor``. A map with no image takes its factor as a constant. The result's
    :attr:`PBRMaps.encoded` holds the export encoding of every map that came from the file (its pixels where the
    factor is 1, the product's 8/16-bit encoding otherwise, the constant's 8-bit one), so an untrained map is
    still recognized at export (:func:`export_sources`). Returns the maps and the names given by a factor alone.
    """
    if not params:
        return maps, []
    out = maps.clone()
    encoded = dict(maps.encoded)
    constants = []
    for name, key in FACTOR_OF.items():
        factor = params.get(key)
        if factor is None:
            continue
        f = torch.tensor(factor[:3] if name == "kd" else [factor], dtype=torch.float32)
        t = getattr(out, name)
        if IMAGE_OF[name] in images:
            if _is_one(f.tolist()):
                continue
            t.mul_(f)
            if name in encoded:  # the product's encoding, at the file's precision
                encoded[name] = _encode(name, t, encoded[name].dtype)
        else:
            t.copy_(f.expand_as(t))
            encoded[name] = _encode(name, t, torch.uint8)
            constants.append(name)
    return PBRMaps(**out.tensors(), encoded=encoded), constants


def export_sources(maps: PBRMaps, images: dict, params: dict | None) -> dict[str, str]:
    """How the export writes each map of one material set ``maps`` (``[S, S, C]``): ``"file"`` (untrained, from
    the input's image: that image and the input's factor), ``"factor"`` (untrained, the input's factor alone, no
    texture), ``"none"`` (a flat normal map the input did not have: no normal texture) or ``"map"`` (castex's
    texture, factor 1). Untrained = its :attr:`PBRMaps.encoded` pixels are exactly what the import made of the
    input (:func:`apply_factors`) at this size."""
    out = {n: "map" for n in MAP_NAMES}
    if not params or not params.get("declared", True):
        return out
    have = {k: v for k, v in images.items() if k in ("base_color", "metallic_roughness", "normal")}
    if have:
        # Only the encodings of ``ref`` are compared below, and maps_from_images keeps an image's encoding only
        # when the image is at ``maps.size``; decoding and resizing the other images (≈ 0.5 CPU-s for a
        # 1024² base colour at a 64² texture, twice per run: GLB and OBJ) made maps nobody reads. Leaving them
        # out gives the same ``ref.encoded`` (apply_factors still sees ``have``), so the same answer.
        same = {k: v for k, v in have.items() if tuple(np.asarray(v).shape[:2]) == tuple(maps.size)}
        ref, _ = maps_from_images(same.get("base_color"), same.get("metallic_roughness"), same.get("normal"),
                                  size=maps.size)
    else:
        ref = PBRMaps.constant(maps.size)
    ref, _ = apply_factors(ref, have, params)
    for name in MAP_NAMES:
        mine, theirs = maps.encoded.get(name), ref.encoded.get(name)
        if mine is not None and theirs is not None and mine.dtype == theirs.dtype and torch.equal(mine, theirs):
            out[name] = "file" if IMAGE_OF[name] in have else "factor"
    if "normal" not in have and bool((maps.normal == torch.tensor([0.0, 0.0, 1.0])).all()):
        out["normal"] = "none"
    return out
