"""A material's parameters besides its images, as :mod:`castex.mesh.load` reads them (``meta["material_params"]``).

NumPy only (the loading stages must not depend on the renderer); the export side and the meaning of the
fields are in :mod:`castex.materials`.
"""

from __future__ import annotations

import numpy as np


def default_params(name: str, declared: bool = True) -> dict:
    """glTF's default material (spec values) for slot ``name``; ``declared`` False: the file has no material
    (then the factors are None and the maps start from ``texture.init_*``)."""
    unknown = None if not declared else 1.0
    return {"name": name, "declared": declared,
            "base_color_factor": [1.0, 1.0, 1.0, 1.0] if declared else None,
            "metallic_factor": unknown, "roughness_factor": unknown, "emissive_factor": [0.0, 0.0, 0.0],
            "alpha_mode": "OPAQUE", "alpha_cutoff": 0.5, "double_sided": False, "normal_scale": 1.0,
            "occlusion_strength": 1.0, "texture_transform": None, "textures": []}


def texture_transform_matrix(t: dict) -> np.ndarray:
    """``[3, 3]`` KHR_texture_transform matrix ``T · R · S`` acting on glTF UVs (origin top-left), as the
    extension's spec defines it; ``t``: ``{"offset": [2], "rotation": rad, "scale": [2]}``."""
    (ox, oy), r, (sx, sy) = t.get("offset", [0, 0]), float(t.get("rotation", 0.0)), t.get("scale", [1, 1])
    c, s = np.cos(r), np.sin(r)
    translation = np.array([[1, 0, ox], [0, 1, oy], [0, 0, 1]], dtype=np.float64)
    rotation = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]], dtype=np.float64)
    scale = np.array([[sx, 0, 0], [0, sy, 0], [0, 0, 1]], dtype=np.float64)
    return translation @ rotation @ scale


def apply_uv_transform(uvs: np.ndarray, t: dict, inverse: bool = False) -> np.ndarray:
    """``[N, 2]`` UVs (castex/OBJ convention, v up) through ``t`` (:func:`texture_transform_matrix`, which acts in
    glTF's v-down frame), or through its inverse."""
    m = texture_transform_matrix(t)
    if inverse:
        m = np.linalg.inv(m)
    g = np.stack([uvs[:, 0], 1.0 - uvs[:, 1], np.ones(len(uvs))], axis=1) @ m.T
    return np.stack([g[:, 0], 1.0 - g[:, 1]], axis=1)
