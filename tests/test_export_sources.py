"""castex.materials.export_sources decodes only the input images that can decide its answer.

Known answer: the previous implementation (decode every input image at the texture's size, then compare
encodings), kept here as ``reference``. The faster one must give the same ``{map: source}`` for untrained
maps (their encodings equal the import's), trained ones, images at and off the texture's size, 8/16-bit and
float pixels, factors of one and not. It fails if an image at the texture's size is left out (an untrained
map would become ``"map"``) or if an off-size image could change the answer.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch

import castex.textures as textures
from castex.materials import IMAGE_OF, apply_factors, export_sources
from castex.textures import PBRMaps, maps_from_images


def reference(maps: PBRMaps, images: dict, params: dict | None) -> dict[str, str]:
    """export_sources as it was before it skipped off-size images (castex 6b036ba)."""
    out = {n: "map" for n in textures.MAP_NAMES}
    if not params or not params.get("declared", True):
        return out
    have = {k: v for k, v in images.items() if k in ("base_color", "metallic_roughness", "normal")}
    if have:
        ref, _ = maps_from_images(have.get("base_color"), have.get("metallic_roughness"), have.get("normal"),
                                  size=maps.size)
    else:
        ref = PBRMaps.constant(maps.size)
    ref, _ = apply_factors(ref, have, params)
    for name in textures.MAP_NAMES:
        mine, theirs = maps.encoded.get(name), ref.encoded.get(name)
        if mine is not None and theirs is not None and mine.dtype == theirs.dtype and torch.equal(mine, theirs):
            out[name] = "file" if IMAGE_OF[name] in have else "factor"
    if "normal" not in have and bool((maps.normal == torch.tensor([0.0, 0.0, 1.0])).all()):
        out["normal"] = "none"
    return out


def _image(rng: np.random.Generator, size: int, kind: str) -> np.ndarray:
    if kind == "u8":
        return rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    if kind == "u16":
        return rng.integers(0, 65536, (size, size, 3), dtype=np.uint16)
    return rng.random((size, size, 3), dtype=np.float32)


def test_export_sources_equals_decoding_every_image():
    rng = np.random.default_rng(7)
    S = 16
    seen = set()
    for (bc_size, mr_size, n_size), kind, factors, trained in itertools.product(
            [(S, S, S), (32, S, None), (S, 8, 32), (32, 32, 32), (None, S, None)], ["u8", "u16", "f32"],
            [None, {"base_color_factor": [0.5, 0.25, 1.0, 1.0], "roughness_factor": 0.5}, {"metallic_factor": 1.0}],
            [False, True]):
        images = {k: _image(rng, s, kind) for k, s in
                  (("base_color", bc_size), ("metallic_roughness", mr_size), ("normal", n_size)) if s is not None}
        params = {"declared": True, **(factors or {})}
        # what the import makes of the input at the texture's size (castex.materials.material_maps' path)
        maps, _ = maps_from_images(images.get("base_color"), images.get("metallic_roughness"), images.get("normal"),
                                   size=S)
        maps, _ = apply_factors(maps, images, params)
        if trained:  # the optimizer changed the maps: their encodings are dropped
            maps = PBRMaps(**{k: v + 0.01 for k, v in maps.tensors().items()}, encoded={})
        expected = reference(maps, images, params)
        assert export_sources(maps, images, params) == expected, (bc_size, mr_size, n_size, kind, factors, trained)
        seen.add(tuple(sorted(set(expected.values()))))
    # the cases reach every answer (else this test could not tell a wrong "map" from a right one)
    assert {"file", "map"} <= set().union(*seen), seen


def test_export_sources_decodes_no_off_size_image(monkeypatch):
    """A 64² base colour for a 16² texture: never decoded (it was, at ≈ 0.5 CPU-s for 1024² → 64²)."""
    rng = np.random.default_rng(3)
    images = {"base_color": _image(rng, 64, "u8")}
    maps, _ = maps_from_images(images["base_color"], size=16)
    expected = reference(maps, images, {"declared": True})
    calls = []
    real = textures.kd_from_srgb
    monkeypatch.setattr(textures, "kd_from_srgb", lambda *a, **k: calls.append(a) or real(*a, **k))
    assert export_sources(maps, images, {"declared": True}) == expected
    assert expected["kd"] == "map"
    assert calls == []
    same = {"base_color": _image(rng, 16, "u8")}
    maps, _ = maps_from_images(same["base_color"], size=16)
    calls.clear()
    assert export_sources(maps, same, {"declared": True})["kd"] == "file"
    assert len(calls) == 1  # an image at the texture's size is decoded: it decides "file"
