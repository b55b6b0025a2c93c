"""The identity round-trip corpus (issue #21): small assets built here with pygltflib (glTF) and by hand (OBJ).

Each builder writes one asset into a folder and returns its path. Meshes are tiny (a cube, a quad grid) so
the whole corpus loads, exports and is checked in seconds. Images are generated PNGs (OpenImageIO writer).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

_FLOAT, _UINT, _USHORT = 5126, 5125, 5123


def _png(pixels: np.ndarray) -> bytes:
    import tempfile

    from castex.images import write_image

    with tempfile.TemporaryDirectory() as tmp:
        return Path(write_image(Path(tmp) / "t.png", pixels)).read_bytes()


def _image(h: int, w: int, channels: int, seed: int) -> np.ndarray:
    """A smooth uint8 test image ``[h, w, channels]`` (a gradient plus noise: every texel distinct-ish)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h - 1, 1)
    base = np.stack([x, y, 1 - x, 0.5 + 0.5 * y][:channels], axis=-1)
    return np.clip(np.rint((0.8 * base + 0.2 * rng.random((h, w, channels))) * 255), 0, 255).astype(np.uint8)


def cube(hard: bool = True) -> dict[str, np.ndarray]:
    """A unit cube: 24 vertices (4 per face) with per-face normals and per-face UVs in [0, 1]²."""
    pos, nrm, uv, faces = [], [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            u, v = np.roll(np.eye(3), 2, axis=0)[axis], np.roll(np.eye(3), 1, axis=0)[axis]  # u × v = n
            if sign < 0:
                u = -u
            base = len(pos)
            for a, b in ((0, 0), (1, 0), (1, 1), (0, 1)):
                pos.append(0.5 * n + (a - 0.5) * u + (b - 0.5) * v)
                nrm.append(n)
                uv.append([0.05 + 0.9 * a, 0.05 + 0.9 * b])
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    out = {"positions": np.array(pos), "normals": np.array(nrm), "uvs": np.array(uv), "faces": np.array(faces)}
    if not hard:
        out["normals"] = out["positions"] / np.linalg.norm(out["positions"], axis=1, keepdims=True)
    return out


def grid(n: int = 4) -> dict[str, np.ndarray]:
    """An open, gently curved quad grid (a sheet: no back side) with planar UVs and smooth normals."""
    y, x = np.mgrid[0:n + 1, 0:n + 1] / n
    z = 0.1 * np.sin(np.pi * x)
    pos = np.stack([x - 0.5, y - 0.5, z], axis=-1).reshape(-1, 3)
    dzdx = 0.1 * np.pi * np.cos(np.pi * x).reshape(-1)
    nrm = np.stack([-dzdx, np.zeros_like(dzdx), np.ones_like(dzdx)], axis=1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    uv = np.stack([x, y], axis=-1).reshape(-1, 2)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return {"positions": pos, "normals": nrm, "uvs": uv, "faces": faces}


class _Doc:
    """A pygltflib document being built: one binary blob, accessors, images."""

    def __init__(self) -> None:
        import pygltflib as g

        self.g = g
        self.doc = g.GLTF2(asset=g.Asset(version="2.0", generator="castex tests"), scene=0, scenes=[g.Scene(nodes=[])])
        self.blob = bytearray()

    def _view(self, data: bytes, target: int | None = None) -> int:
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.doc.bufferViews.append(self.g.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data),
                                                      target=target))
        self.blob += data
        return len(self.doc.bufferViews) - 1

    def accessor(self, arr: np.ndarray, kind: str, indices: bool = False) -> int:
        g = self.g
        if indices:
            arr = np.ascontiguousarray(arr, dtype=np.uint32).reshape(-1)
            view = self._view(arr.tobytes(), g.ELEMENT_ARRAY_BUFFER)
            self.doc.accessors.append(g.Accessor(bufferView=view, componentType=_UINT, count=len(arr), type=kind))
        else:
            arr = np.ascontiguousarray(arr, dtype=np.float32)
            view = self._view(arr.tobytes(), g.ARRAY_BUFFER)
            acc = g.Accessor(bufferView=view, componentType=_FLOAT, count=len(arr), type=kind)
            if kind == "VEC3":
                acc.min, acc.max = arr.min(0).tolist(), arr.max(0).tolist()
            self.doc.accessors.append(acc)
        return len(self.doc.accessors) - 1

    def texture(self, pixels: np.ndarray, name: str) -> int:
        g = self.g
        if not self.doc.samplers:
            self.doc.samplers.append(g.Sampler(magFilter=9729, minFilter=9987, wrapS=10497, wrapT=10497))
        view = self._view(_png(pixels))
        self.doc.images.append(g.Image(name=name, mimeType="image/png", bufferView=view))
        self.doc.textures.append(g.Texture(sampler=0, source=len(self.doc.images) - 1))
        return len(self.doc.textures) - 1

    def mesh(self, geo: dict[str, np.ndarray], material: int | None, name: str, extra: dict | None = None) -> int:
        g = self.g
        uv = geo["uvs"].copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # castex/OBJ v-up -> glTF v-down
        attrs = g.Attributes(POSITION=self.accessor(geo["positions"], "VEC3"),
                             NORMAL=self.accessor(geo["normals"], "VEC3"), TEXCOORD_0=self.accessor(uv, "VEC2"))
        for key, (arr, kind) in (extra or {}).items():
            setattr(attrs, key, self.accessor(arr, kind))
        prim = g.Primitive(attributes=attrs, indices=self.accessor(geo["faces"], "SCALAR", indices=True),
                           material=material, mode=4)
        self.doc.meshes.append(g.Mesh(name=name, primitives=[prim]))
        return len(self.doc.meshes) - 1

    def node(self, name: str, mesh: int | None = None, children: list[int] | None = None, root: bool = True,
             **trs) -> int:
        self.doc.nodes.append(self.g.Node(name=name, mesh=mesh, children=children or [], **trs))
        i = len(self.doc.nodes) - 1
        if root:
            self.doc.scenes[0].nodes.append(i)
        return i

    def material(self, **kw) -> int:
        self.doc.materials.append(self.g.Material(**kw))
        return len(self.doc.materials) - 1

    def save(self, path: Path) -> Path:
        self.doc.buffers = [self.g.Buffer(byteLength=len(self.blob))]
        self.doc.set_binary_blob(bytes(self.blob))
        self.doc.save_binary(str(path))
        return path


def _pbr(**kw):
    import pygltflib as g

    return g.PbrMetallicRoughness(**kw)


def _tex(index: int, **kw):
    import pygltflib as g

    return g.TextureInfo(index=index, **kw)


# ----------------------------------------------------------------- the cases
def hard_cube(folder: Path) -> Path:
    d = _Doc()
    t = d.texture(_image(16, 16, 3, 1), "cube_base")
    m = d.material(name="Painted", pbrMetallicRoughness=_pbr(baseColorTexture=_tex(t), metallicFactor=0.0,
                                                            roughnessFactor=0.7))
    d.node("Cube", d.mesh(cube(), m, "CubeMesh"))
    return d.save(folder / "hard_cube.glb")


def factors_only(folder: Path) -> Path:
    d = _Doc()
    m = d.material(name="Sneaker", pbrMetallicRoughness=_pbr(baseColorFactor=[0.8, 0.3, 0.1, 1.0],
                                                            metallicFactor=0.0, roughnessFactor=0.5))
    d.node("Shoe", d.mesh(cube(), m, "ShoeMesh"))
    return d.save(folder / "factors_only.glb")


def factors_times_textures(folder: Path) -> Path:
    d = _Doc()
    base, mr = d.texture(_image(16, 16, 3, 2), "base"), d.texture(_image(16, 16, 3, 3), "orm")
    m = d.material(name="Tinted", pbrMetallicRoughness=_pbr(
        baseColorTexture=_tex(base), baseColorFactor=[0.5, 0.75, 1.0, 1.0], metallicRoughnessTexture=_tex(mr),
        metallicFactor=0.25, roughnessFactor=0.8))
    d.node("Box", d.mesh(cube(), m, "BoxMesh"))
    return d.save(folder / "factors_x_textures.glb")


def texture_transform(folder: Path) -> Path:
    d = _Doc()
    t = d.texture(_image(16, 16, 3, 4), "tiled")
    tt = {"KHR_texture_transform": {"offset": [0.25, 0.5], "rotation": 0.3, "scale": [2.0, 0.5]}}
    m = d.material(name="Tiled", pbrMetallicRoughness=_pbr(baseColorTexture=_tex(t, extensions=tt),
                                                          metallicFactor=0.0))
    d.doc.extensionsUsed = ["KHR_texture_transform"]
    d.node("Sheet", d.mesh(grid(), m, "SheetMesh"))
    return d.save(folder / "texture_transform.glb")


def second_uv_set(folder: Path) -> Path:
    d = _Doc()
    t = d.texture(_image(16, 16, 3, 5), "lightmapped")
    geo = grid()
    uv1 = geo["uvs"][:, ::-1] * 0.5 + 0.25
    m = d.material(name="SecondSet", pbrMetallicRoughness=_pbr(baseColorTexture=_tex(t, texCoord=1),
                                                              metallicFactor=0.0))
    d.node("Sheet", d.mesh(geo, m, "SheetMesh", extra={"TEXCOORD_1": (uv1, "VEC2")}))
    return d.save(folder / "second_uv.glb")


def transform_texcoord(folder: Path) -> Path:
    """A base-colour texture whose textureInfo names TEXCOORD_0 (no texCoord) but whose KHR_texture_transform names
    TEXCOORD_1 (``texCoord: 1``, which overrides it, per the extension's spec): it is sampled with set 1."""
    d = _Doc()
    t = d.texture(_image(16, 16, 3, 6), "decal")
    geo = grid()
    uv1 = geo["uvs"][:, ::-1] * 0.5 + 0.25  # glTF convention as stored; a different layout than TEXCOORD_0
    tt = {"KHR_texture_transform": {"offset": [0.1, 0.2], "rotation": 0.25, "scale": [1.5, 0.75], "texCoord": 1}}
    m = d.material(name="Decal", pbrMetallicRoughness=_pbr(baseColorTexture=_tex(t, extensions=tt),
                                                          metallicFactor=0.0))
    d.doc.extensionsUsed = ["KHR_texture_transform"]
    d.node("Sheet", d.mesh(geo, m, "SheetMesh", extra={"TEXCOORD_1": (uv1, "VEC2")}))
    return d.save(folder / "transform_texcoord.glb")


def vertex_colours(folder: Path) -> Path:
    d = _Doc()
    geo = cube()
    colours = np.concatenate([np.abs(geo["positions"]) + 0.25, np.ones((len(geo["positions"]), 1))], axis=1)
    m = d.material(name="Vcol", pbrMetallicRoughness=_pbr(metallicFactor=0.0, roughnessFactor=0.6))
    d.node("Cube", d.mesh(geo, m, "CubeMesh", extra={"COLOR_0": (np.clip(colours, 0, 1), "VEC4")}))
    return d.save(folder / "vertex_colours.glb")


def instancing(folder: Path) -> Path:
    d = _Doc()
    m = d.material(name="Shared", pbrMetallicRoughness=_pbr(baseColorFactor=[0.2, 0.6, 0.2, 1.0],
                                                           metallicFactor=0.0, roughnessFactor=0.4))
    mesh = d.mesh(cube(), m, "SharedCube")
    d.node("Left", mesh, translation=[-1.0, 0.0, 0.0])
    d.node("Right", mesh, translation=[1.0, 0.0, 0.0], scale=[0.5, 0.5, 0.5])
    return d.save(folder / "instancing.glb")


def parent_child(folder: Path) -> Path:
    d = _Doc()
    m = d.material(name="Body", pbrMetallicRoughness=_pbr(baseColorFactor=[0.6, 0.6, 0.7, 1.0],
                                                         metallicFactor=1.0, roughnessFactor=0.3))
    child = d.node("Wheel", d.mesh(cube(), m, "WheelMesh"), root=False, translation=[0.0, 1.0, 0.0],
                   rotation=[0.0, 0.0, 0.3826834, 0.9238795])
    d.node("Car", children=[child], translation=[2.0, 0.0, 0.0])
    return d.save(folder / "parent_child.glb")


def world_node(folder: Path) -> Path:
    """A node literally named ``world`` (trimesh's base frame: trimesh renames it ``world_2`` here) sharing its mesh
    with a sibling, both under a scaled parent, as some exporters write a scene's top node."""
    d = _Doc()
    m = d.material(name="Box", pbrMetallicRoughness=_pbr(baseColorFactor=[0.7, 0.3, 0.2, 1.0], metallicFactor=0.0))
    mesh = d.mesh(cube(), m, "BoxMesh")
    a = d.node("world", mesh, root=False, translation=[1.0, 0.0, 0.0])
    b = d.node("Other", mesh, root=False, translation=[-1.0, 0.0, 0.0], rotation=[0.0, 0.7071068, 0.0, 0.7071068])
    d.node("Root", None, children=[a, b], scale=[2.0, 2.0, 2.0])
    return d.save(folder / "world_node.glb")


def matrix_mirror(folder: Path) -> Path:
    """A mesh of two primitives (two materials) used by a node given as a ``matrix`` (rotation, non-uniform scale,
    translation) and by a mirrored node (negative scale: its winding flips), under an empty parent."""
    g = __import__("pygltflib")
    d = _Doc()
    geo = cube()
    red = d.material(name="Red", pbrMetallicRoughness=_pbr(baseColorFactor=[0.8, 0.1, 0.1, 1.0], metallicFactor=0.0,
                                                           roughnessFactor=0.5))
    blue = d.material(name="Blue", pbrMetallicRoughness=_pbr(baseColorFactor=[0.1, 0.1, 0.8, 1.0],
                                                             metallicFactor=0.0, roughnessFactor=0.5))
    uv = geo["uvs"].copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    prims = []
    for faces, mat in ((geo["faces"][:4], red), (geo["faces"][4:], blue)):  # each primitive its own vertices
        used, local = np.unique(faces, return_inverse=True)
        attrs = dict(POSITION=d.accessor(geo["positions"][used], "VEC3"),
                     NORMAL=d.accessor(geo["normals"][used], "VEC3"), TEXCOORD_0=d.accessor(uv[used], "VEC2"))
        prims.append(g.Primitive(attributes=g.Attributes(**attrs), material=mat, mode=4,
                                 indices=d.accessor(local.reshape(-1, 3), "SCALAR", indices=True)))
    d.doc.meshes.append(g.Mesh(name="Panel", primitives=prims))
    c, s_ = np.cos(0.4), np.sin(0.4)
    matrix = np.array([[c * 1.5, -s_, 0, 0.5], [s_ * 1.5, c, 0, 0.0], [0, 0, 0.75, 0.25], [0, 0, 0, 1]])
    plate = d.node("Plate", 0, root=False, matrix=matrix.T.reshape(-1).tolist())  # glTF: column-major
    mirror = d.node("Plate Mirrored", 0, root=False, translation=[-2.0, 0.0, 0.0], scale=[-1.0, 1.0, 1.0])
    d.node("Rig", children=[plate, mirror], rotation=[0.0, 0.0, 0.0, 1.0])
    return d.save(folder / "matrix_mirror.glb")


def obj_groups(folder: Path) -> Path:
    """OBJ with two ``o`` objects (one with a ``g`` inside) sharing one ``v`` list, two materials, ``vn``."""
    geo = cube()
    out = io.StringIO()
    out.write("mtllib groups.mtl\n")
    np.savetxt(out, np.concatenate([geo["positions"], geo["positions"] + [2.0, 0.0, 0.0]]), fmt="v %.6f %.6f %.6f")
    np.savetxt(out, geo["uvs"], fmt="vt %.6f %.6f")
    np.savetxt(out, geo["normals"], fmt="vn %.6f %.6f %.6f")
    f = geo["faces"] + 1
    out.write("o Lid\nusemtl Metal\n")
    for a, b, c in f:
        out.write(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}\n")
    out.write("o Base Box\ng base_group\nusemtl Wood\n")
    for a, b, c in f:
        out.write(f"f {a + 24}/{a}/{a} {b + 24}/{b}/{b} {c + 24}/{c}/{c}\n")
    (folder / "groups.obj").write_text(out.getvalue())
    (folder / "groups.mtl").write_text("newmtl Metal\nKd 0.7 0.7 0.7\nPr 0.3\nPm 1.0\n\n"
                                       "newmtl Wood\nKd 0.6 0.4 0.2\nPr 0.8\nPm 0.0\n")
    return folder / "groups.obj"


def alpha_mask(folder: Path) -> Path:
    d = _Doc()
    rgba = _image(16, 16, 4, 6)
    rgba[..., 3] = np.where(np.add.outer(np.arange(16), np.arange(16)) % 5 == 0, 0, 255)
    t = d.texture(rgba, "leaf")
    m = d.material(name="Leaf", alphaMode="MASK", alphaCutoff=0.3, doubleSided=True,
                   pbrMetallicRoughness=_pbr(baseColorTexture=_tex(t), metallicFactor=0.0, roughnessFactor=0.9))
    d.node("Leaf", d.mesh(grid(), m, "LeafMesh"))
    return d.save(folder / "alpha_mask.glb")


def emissive(folder: Path) -> Path:
    import pygltflib as g

    d = _Doc()
    base, glow = d.texture(_image(16, 16, 3, 7), "base"), d.texture(_image(16, 16, 3, 8), "glow")
    m = d.material(name="Screen", emissiveFactor=[1.0, 0.5, 0.25], emissiveTexture=g.TextureInfo(index=glow),
                   pbrMetallicRoughness=_pbr(baseColorTexture=_tex(base), metallicFactor=0.0))
    d.node("Screen", d.mesh(cube(), m, "ScreenMesh"))
    return d.save(folder / "emissive.glb")


def double_sided_open(folder: Path) -> Path:
    d = _Doc()
    t = d.texture(_image(16, 16, 3, 9), "cloth")
    m = d.material(name="Cloth", doubleSided=True,
                   pbrMetallicRoughness=_pbr(baseColorTexture=_tex(t), metallicFactor=0.0, roughnessFactor=1.0))
    d.node("Cloth", d.mesh(grid(), m, "ClothMesh"))
    return d.save(folder / "double_sided_open.glb")


def obj_smoothing_kd(folder: Path) -> Path:
    """OBJ without ``vn``: two smoothing groups (the cube's sides ``s off`` = flat) and MTL constants only."""
    geo = cube()
    out = io.StringIO()
    out.write("mtllib smooth.mtl\no Block\n")
    np.savetxt(out, geo["positions"], fmt="v %.6f %.6f %.6f")
    np.savetxt(out, geo["uvs"], fmt="vt %.6f %.6f")
    f = geo["faces"] + 1
    out.write("usemtl Default_OBJ\ns off\n")
    for a, b, c in f:
        out.write(f"f {a}/{a} {b}/{b} {c}/{c}\n")
    (folder / "smooth.obj").write_text(out.getvalue())
    (folder / "smooth.mtl").write_text("newmtl Default_OBJ\nKd 0.8 0.4 0.2\nKs 0.5 0.5 0.5\nPr 0.6\nPm 0.0\n"
                                       "d 1.0\nillum 2\n")
    return folder / "smooth.obj"


def obj_textured(folder: Path) -> Path:
    """OBJ with ``vn`` (hard edges) and a ``map_Kd`` texture."""
    from castex.images import write_image

    geo = cube()
    out = io.StringIO()
    out.write("mtllib tex.mtl\no Crate\n")
    np.savetxt(out, geo["positions"], fmt="v %.6f %.6f %.6f")
    np.savetxt(out, geo["uvs"], fmt="vt %.6f %.6f")
    np.savetxt(out, geo["normals"], fmt="vn %.6f %.6f %.6f")
    out.write("usemtl Wood\n")
    for a, b, c in geo["faces"] + 1:
        out.write(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}\n")
    (folder / "crate.obj").write_text(out.getvalue())
    write_image(folder / "wood.png", _image(16, 16, 3, 10))
    (folder / "tex.mtl").write_text("newmtl Wood\nKd 1 1 1\nPr 0.8\nPm 0\nmap_Kd wood.png\n")
    return folder / "crate.obj"


CASES = {
    "hard_cube": hard_cube, "factors_only": factors_only, "factors_x_textures": factors_times_textures,
    "texture_transform": texture_transform, "second_uv": second_uv_set, "vertex_colours": vertex_colours,
    "instancing": instancing, "parent_child": parent_child, "alpha_mask": alpha_mask, "emissive": emissive,
    "double_sided_open": double_sided_open, "obj_smoothing_kd": obj_smoothing_kd, "obj_textured": obj_textured,
    "matrix_mirror": matrix_mirror, "obj_groups": obj_groups, "transform_texcoord": transform_texcoord,
    "world_node": world_node,
}
