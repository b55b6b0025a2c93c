"""Hostile and broken input (issue #12): one table of cases across every command.

Each case builds its inputs in a fresh folder, runs the command in-process
(typer's CliRunner, so no interpreter start-up) and asserts: the exit code, a
single ``error:`` line on stderr naming the file or setting, no traceback,
nothing written anywhere (input errors are caught before anything is created)
and that it took < 3 s (the checks run before Prefect starts; an embedded
Prefect server alone takes 10–20 s to start; torch and trimesh are imported
once with this module, as the CLI's start-up is not what is timed). Measured on
the 2-core CPU box under load: the 83 fast tests take 7.2 s (pytest --durations:
the slowest table case 0.18 s); the slow test below 406 s.

The slow test at the end runs the real pipeline in a subprocess: Ctrl-C to the
process group, the lock against a second run, the resume, a 10 000-character prompt.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import pytest
import torch  # noqa: F401  imported once here: the < 3 s bound times castex's checks, not this process's torch import
import trimesh  # noqa: F401
from typer.testing import CliRunner

import castex.api  # noqa: F401,E402  the checks' own modules too: the bounds time the checks, not first imports
import castex.manifest  # noqa: F401
import castex.validate  # noqa: F401
import OpenImageIO  # noqa: F401
from castex.cli import app
from castex.device import no_gpu_device_node
from cli_helpers import cli_env, run_cli

runner = CliRunner()

QUAD_OBJ = """v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
f 1/1 2/2 3/3
f 1/1 3/3 4/4
"""


def bomb_png(w: int = 60000, h: int = 60000) -> bytes:
    """A valid ~100-byte PNG whose header claims w×h RGB pixels (10 GB decoded at 60000²)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def small_png() -> bytes:
    from io import BytesIO

    from PIL import Image

    buf = BytesIO()
    Image.new("RGB", (8, 8), (200, 100, 50)).save(buf, format="PNG")
    return buf.getvalue()


def gltf_doc(count: int = 3, byte_length: int = 36, buffer_uri: str | None = None) -> dict:
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
           "buffers": [{"byteLength": byte_length}], "bufferViews": [{"buffer": 0, "byteLength": byte_length}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": count, "type": "VEC3",
                          "min": [0, 0, 0], "max": [1, 1, 0]}]}
    if buffer_uri is not None:
        doc["buffers"][0]["uri"] = buffer_uri
    return doc


def glb_bytes(doc: dict, binary: bytes, claimed_length: int | None = None) -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
    total = 12 + len(body)
    return struct.pack("<4sII", b"glTF", 2, claimed_length or total) + body


def ply_binary(n_vertices: int, n_faces: int, rows: int) -> bytes:
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n_vertices}\nproperty float x\n"
              f"property float y\nproperty float z\nelement face {n_faces}\nproperty list uchar int vertex_indices\n"
              "end_header\n").encode()
    return header + struct.pack("<3f", 0, 0, 0) * rows


# --------------------------------------------------------------------------- builders
# Each builder gets the case folder (inputs go to d/"in", the run folder is d/"out")
# and returns the command line. Paths are strings.
def w(path: Path, data: str | bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    (path.write_bytes if isinstance(data, bytes) else path.write_text)(data)
    return path


def quad(d: Path, name: str = "m.obj", text: str = QUAD_OBJ) -> str:
    return str(w(d / "in" / name, text))


def texture(mesh: str, d: Path, *extra: str, prompt: str = "a cow") -> list[str]:
    return ["texture", mesh, prompt, "-o", str(d / "out"), "--preset", "smoke", *extra]


def inspect(mesh: str) -> list[str]:
    return ["inspect", mesh]


def manifest(d: Path, text: str | bytes, name: str = "lib.csv", mesh: bool = True) -> list[str]:
    if mesh:
        quad(d, "cow.obj")
    return ["batch", str(w(d / "in" / name, text)), "-o", str(d / "out"), "--preset", "smoke"]


def _symlink_loop(d: Path) -> str:
    (d / "in").mkdir(parents=True)
    a, b = d / "in" / "a.obj", d / "in" / "b.obj"
    a.symlink_to(b)
    b.symlink_to(a)
    return str(a)


def _unreadable(d: Path) -> str:
    if os.geteuid() == 0:
        pytest.skip("root reads files without read permission")  # runs as a non-root user (the fresh-account make test)
    p = Path(quad(d))
    p.chmod(0)
    return str(p)


def _mtl(d: Path, mtllib: str, mtl_text: str | None = None, extra: dict[str, bytes] | None = None) -> str:
    for rel, data in (extra or {}).items():
        w(d / rel, data)
    if mtl_text is not None:
        w(d / "in" / "m.mtl", mtl_text)
    return quad(d, text=f"mtllib {mtllib}\nusemtl mat\n" + QUAD_OBJ)


def _gltf_external(d: Path) -> str:
    w(d / "in" / "buf.bin", b"\0" * 36)
    return str(w(d / "in" / "m.gltf", json.dumps(gltf_doc(buffer_uri="buf.bin", byte_length=3600))))


def _gltf_traversal(d: Path) -> str:
    w(d / "secret.bin", b"\0" * 36)
    return str(w(d / "in" / "m.gltf", json.dumps(gltf_doc(buffer_uri="../secret.bin"))))


def _glb_bomb_image(d: Path) -> str:
    doc = gltf_doc()
    img = bomb_png()
    doc["bufferViews"].append({"buffer": 0, "byteOffset": 36, "byteLength": len(img)})
    doc["buffers"][0]["byteLength"] = 36 + len(img)
    doc["images"] = [{"bufferView": 1, "mimeType": "image/png"}]
    return str(w(d / "in" / "m.glb", glb_bytes(doc, b"\0" * 36 + img)))


def _gltf_data_uri(d: Path) -> str:
    data = "data:application/octet-stream;base64," + base64.b64encode(b"\0" * 12).decode()
    return str(w(d / "in" / "m.gltf", json.dumps(gltf_doc(buffer_uri=data))))


def _outside_folder(d: Path) -> str:
    return str(w(d / "in" / "file.txt", "x") / "run")


def _refine(d: Path, diffuse: bytes | None, mesh_text: str = QUAD_OBJ) -> list[str]:
    mesh = quad(d, text=mesh_text)
    dif = str(d / "in" / "d.png") if diffuse is None else str(w(d / "in" / "d.png", diffuse))
    return ["refine", mesh, "a cow", "--diffuse", dif, "-o", str(d / "out"), "--preset", "smoke"]


TWO_MATERIAL_MTL = "newmtl a\nmap_Kd a.png\nnewmtl b\nmap_Kd b.png\n"


def _refine_asset(d: Path, mesh_text: str, mtl: str | None = None) -> list[str]:
    """``castex refine`` from the asset's own maps (no --diffuse)."""
    mesh = quad(d, text=mesh_text)
    if mtl is not None:
        w(d / "in" / "m.mtl", mtl)
        w(d / "in" / "a.png", small_png())
        w(d / "in" / "b.png", small_png())
    return ["refine", mesh, "a cow", "-o", str(d / "out"), "--preset", "smoke"]


def _batch_outside_manifest(d: Path) -> list[str]:
    w(d / "elsewhere" / "cow.obj", QUAD_OBJ)
    return manifest(d, "id,mesh,prompt\ncow,../elsewhere/cow.obj,a cow\n", mesh=False)


def _batch_out_is_manifest_folder(d: Path) -> list[str]:
    args = manifest(d, "mesh,prompt\ncow.obj,a cow\n")
    args[args.index("-o") + 1] = str(d / "in")
    return args


NO_UV_OBJ = "v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\n"
TWO_MATERIAL_OBJ = ("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                    "usemtl a\nf 1/1 2/2 3/3\nusemtl b\nf 1/1 3/3 4/4\n")
CASES = {
    # ---- texture: prompt
    "empty prompt": (lambda d: texture(quad(d), d, prompt=""), 2, "prompt"),
    "whitespace prompt": (lambda d: texture(quad(d), d, prompt=" \t\n "), 2, "prompt"),
    "control character in prompt": (lambda d: texture(quad(d), d, prompt="a \x07cow"), 2, "U+0007"),
    "NUL in prompt": (lambda d: texture(quad(d), d, prompt="a\x00cow"), 2, "U+0000"),
    "non-UTF-8 prompt (surrogate-escaped argv)": (lambda d: texture(quad(d), d, prompt="a \udcff cow"), 2, "UTF-8"),
    # ---- texture: config
    "bad --set syntax (no =)": (lambda d: texture(quad(d), d, "--set", "seed"), 2, "KEY=VALUE"),
    "bad --set YAML": (lambda d: texture(quad(d), d, "--set", "seed=[1"), 2, "seed"),
    "bad --set value": (lambda d: texture(quad(d), d, "--set", "stage_1.steps=0"), 2, "stage_1.steps"),
    "unknown --set key": (lambda d: texture(quad(d), d, "--set", "stage_1.stepz=3"), 2, "stage_1.stepz"),
    "seed overflow": (lambda d: texture(quad(d), d, "--seed", str(2**64)), 2, "seed"),
    "negative seed": (lambda d: texture(quad(d), d, "--set", "seed=-1"), 2, "seed"),
    "texture size 0": (lambda d: texture(quad(d), d, "--texture-size", "0"), 2, "texture.size"),
    "both stages disabled": (lambda d: texture(quad(d), d, "--set", "stage_1.enabled=false", "--set",
                                               "stage_2.enabled=false"), 2, "stage_1.enabled"),
    "envmap missing": (lambda d: texture(quad(d), d, "--set", "render.envmap=/nonexistent.hdr"), 2, "render.envmap"),
    "unknown export profile": (lambda d: texture(quad(d), d, "--export-profile", "cryengine"), 2, "export.profile"),
    "name template without {map}": (lambda d: texture(quad(d), d, "--set", "export.names.texture=T_{id}"), 2,
                                    "export.names.texture"),
    "folded export.normal_convention": (lambda d: texture(quad(d), d, "--set", "export.normal_convention=directx"), 2,
                                        "export.profile=unreal"),
    # ---- texture: output folder
    "-o under a file": (lambda d: texture(quad(d), d)[:3] + ["-o", _outside_folder(d), "--preset", "smoke"], 2, "is a file"),
    "-o equal to the mesh folder": (lambda d: texture(quad(d), d)[:3] + ["-o", str(d / "in"), "--preset", "smoke"], 2,
                                    "folder of the input"),
    "-o is a file": (lambda d: texture(quad(d), d)[:3] + ["-o", str(w(d / "in" / "f.txt", "x")), "--preset", "smoke"], 2,
                     "not a folder"),
    # ---- texture: meshes
    "mesh does not exist": (lambda d: texture(str(d / "in" / "nope.obj"), d), 2, "does not exist"),
    "directory as mesh": (lambda d: texture(str((d / "in" / "x.obj").mkdir(parents=True) or d / "in" / "x.obj"), d), 2, "not a file"),
    "symlink loop": (lambda d: texture(_symlink_loop(d), d), 2, "symlink loop"),
    "unreadable file": (lambda d: texture(_unreadable(d), d), 2, "cannot be read"),
    "empty file": (lambda d: texture(quad(d, text=""), d), 2, "empty"),
    "wrong extension (.fbx)": (lambda d: texture(quad(d, "m.fbx"), d), 2, "unsupported mesh format"),
    "OBJ text named .glb": (lambda d: texture(quad(d, "m.glb"), d), 2, "GLB"),
    "NaN/inf vertices": (lambda d: texture(quad(d, text=QUAD_OBJ.replace("v 1 1 0", "v nan inf 0")), d), 2, "NaN/inf"),
    "out-of-range faces": (lambda d: texture(quad(d, text=QUAD_OBJ + "f 1 2 99\n"), d), 2, "line 11"),
    "zero faces": (lambda d: texture(quad(d, text="v 0 0 0\nv 1 0 0\nv 0 1 0\n"), d), 2, "no faces"),
    "degenerate-only faces": (lambda d: texture(quad(d, text="v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n"), d), 2, "degenerate"),
    "GLB header claims more bytes than the file": (lambda d: texture(str(w(d / "in" / "m.glb", glb_bytes(
        gltf_doc(), b"\0" * 36, claimed_length=10**9))), d), 2, "header says 1000000000 bytes"),
    "GLB accessor claims 10^9 vertices": (lambda d: texture(str(w(d / "in" / "m.glb", glb_bytes(
        gltf_doc(count=10**9), b"\0" * 36))), d), 2, "accessor 0 claims 1000000000"),
    "glTF buffer claims more than its .bin holds": (lambda d: texture(_gltf_external(d), d), 2, "buffer 0 claims 3600"),
    "glTF buffer URI outside the mesh folder": (lambda d: texture(_gltf_traversal(d), d), 2, "outside"),
    "glTF data: URI shorter than claimed": (lambda d: texture(_gltf_data_uri(d), d), 2, "buffer 0 claims 36"),
    "GLB embedded decompression-bomb image": (lambda d: texture(_glb_bomb_image(d), d), 2, "refused before decoding"),
    "PLY header claims 10^9 vertices": (lambda d: texture(str(w(d / "in" / "m.ply", ply_binary(10**9, 1, 3))), d), 2,
                                        "header claims 1000000000 vertex"),
    "PLY truncated body": (lambda d: texture(str(w(d / "in" / "m.ply", ply_binary(4, 2, 2))), d), 2, "header claims 4 vertex"),
    "MTL path traversal": (lambda d: texture(_mtl(d, "../../../../etc/m.mtl"), d), 2, "outside"),
    "MTL absolute path": (lambda d: texture(_mtl(d, str(w(d / "elsewhere" / "m.mtl", "newmtl mat\n"))), d), 2, "outside"),
    "map_Kd traversal": (lambda d: texture(_mtl(d, "m.mtl", "newmtl mat\nmap_Kd ../secret.png\n",
                                               {"secret.png": small_png()}), d), 2, "outside"),
    "map_Kd absolute path": (lambda d: texture(_mtl(d, "m.mtl", f"newmtl mat\nmap_Kd {d / 'secret.png'}\n",
                                                   {"secret.png": small_png()}), d), 2, "outside"),
    "map_Kd decompression bomb": (lambda d: texture(_mtl(d, "m.mtl", "newmtl mat\nmap_Kd bomb.png\n",
                                                        {"in/bomb.png": bomb_png()}), d), 2, "over the decoding budget"),
    # ---- refine
    "refine: bomb PNG as --diffuse": (lambda d: _refine(d, bomb_png()), 2, "refused before decoding"),
    "refine: --diffuse missing": (lambda d: _refine(d, None), 2, "--diffuse"),
    "refine: --diffuse not an image": (lambda d: _refine(d, b"not a png"), 2, "not a readable image"),
    "refine: mesh without UVs": (lambda d: _refine(d, small_png(), NO_UV_OBJ), 2, "no UVs"),
    "refine: one diffuse map, two materials": (
        lambda d: (w(d / "in" / "m.mtl", "newmtl a\nnewmtl b\n"), _refine(d, small_png(), TWO_MATERIAL_OBJ))[1], 2,
        "--merge-materials"),
    "refine: asset without textures (no --diffuse)": (lambda d: _refine_asset(d, QUAD_OBJ), 2, "has no textures"),
    "refine: asset without UVs": (lambda d: _refine_asset(d, NO_UV_OBJ), 2, "has no UVs"),
    "refine: asset with two materials, --merge-materials": (
        lambda d: _refine_asset(d, TWO_MATERIAL_OBJ, TWO_MATERIAL_MTL) + ["--merge-materials"], 2,
        "--merge-materials cannot lay them onto one atlas"),
    "refine: unknown --train map": (lambda d: _refine_asset(d, QUAD_OBJ) + ["--train", "albedo,shininess"], 2,
                                    "--train: unknown map name(s) 'shininess'"),
    "refine: --train with --freeze-diffuse": (lambda d: _refine_asset(d, QUAD_OBJ) + ["--train", "albedo",
                                              "--freeze-diffuse"], 2, "exclude each other"),
    "refine: empty prompt": (lambda d: _refine(d, small_png())[:2] + [""] + _refine(d, small_png())[3:], 2, "prompt"),
    # ---- batch
    "batch: --concurrency 0": (lambda d: manifest(d, "mesh,prompt\ncow.obj,a cow\n") + ["--concurrency", "0"], 2, "--concurrency"),
    "batch: unknown runner": (lambda d: manifest(d, "mesh,prompt\ncow.obj,a cow\n") + ["--runner", "ray"], 2, "--runner"),
    "batch: manifest missing column": (lambda d: manifest(d, "mesh,description\ncow.obj,a cow\n"), 2, "lacks column 'prompt'"),
    "batch: empty manifest": (lambda d: manifest(d, ""), 2, "no assets"),
    "batch: header only": (lambda d: manifest(d, "mesh,prompt\n"), 2, "no assets"),
    "batch: duplicate column": (lambda d: manifest(d, "mesh,prompt,mesh\ncow.obj,a cow,x.obj\n"), 2, "'mesh' twice"),
    "batch: non-UTF-8 manifest": (lambda d: manifest(d, "mesh,prompt\ncow.obj,une vache \xe9\n".encode("latin-1")), 2, "UTF-8"),
    "batch: BOM manifest is read (then the missing mesh is named)": (
        lambda d: manifest(d, "\ufeffmesh,prompt\nmissing.obj,a cow\n".encode("utf-8")), 2, "'missing.obj' not found"),
    "batch: directory as manifest": (lambda d: ["batch", str((d / "in").mkdir(parents=True) or d / "in"), "-o",
                                                 str(d / "out"), "--preset", "smoke"], 2, "is a folder"),
    "batch: manifest not found": (lambda d: ["batch", str(d / "nope.csv"), "-o", str(d / "out"), "--preset", "smoke"], 2,
                                  "not found"),
    "batch: JSON manifest not a list": (lambda d: manifest(d, '{"mesh": 1}', "lib.json"), 2, "no assets"),
    "batch: YAML row with unknown field": (lambda d: manifest(d, "- {mesh: cow.obj, prompt: a cow, program: rm}\n",
                                                              "lib.yaml"), 2, "unknown field 'program'"),
    "batch: row with empty prompt": (lambda d: manifest(d, "mesh,prompt\ncow.obj,  \n"), 2, "prompt"),
    "batch: forbidden override eval.blender_python": (
        lambda d: manifest(d, "mesh,prompt,overrides\ncow.obj,a cow,eval.blender_python=/bin/sh\n"), 2, "command line"),
    "batch: forbidden nested override model_path": (lambda d: manifest(d, json.dumps(
        [{"mesh": "cow.obj", "prompt": "a cow", "overrides": {"stage_1": {"guidance": {"model_path": "/x"}}}}]),
        "lib.json"), 2, "stage_1.guidance.model_path"),
    "batch: forbidden override render.envmap": (lambda d: manifest(d, json.dumps(
        [{"mesh": "cow.obj", "prompt": "a cow", "overrides": ["render.envmap=/etc/passwd"]}]), "lib.json"), 2, "render.envmap"),
    "batch: bad override value": (lambda d: manifest(d, "mesh,prompt,overrides\ncow.obj,a cow,seed=-1\n"), 2, "seed"),
    "batch: mesh path traversal": (_batch_outside_manifest, 2, "outside"),
    "batch: -o equal to the manifest folder": (_batch_out_is_manifest_folder, 2, "folder of the input"),
    "batch: bad --set": (lambda d: manifest(d, "mesh,prompt\ncow.obj,a cow\n") + ["--set", "seed=[1"], 2, "seed"),
    # ---- render / export / inspect
    "render: directory as mesh": (lambda d: ["render", str((d / "in").mkdir(parents=True) or d / "in"), "-o",
                                             str(d / "out")], 2, "not a file"),
    "render: -o under a file": (lambda d: ["render", quad(d), "-o", _outside_folder(d)], 2, "is a file"),
    "render: --resolution 0": (lambda d: ["render", quad(d), "-o", str(d / "out"), "--resolution", "0"], 2, "--resolution"),
    "render: GLB accessor claims": (lambda d: ["render", str(w(d / "in" / "m.glb", glb_bytes(gltf_doc(count=10**9), b"\0" * 36))),
                                               "-o", str(d / "out")], 2, "accessor 0"),
    "export: -o under a file": (lambda d: ["export", str(w(d / "in" / "run" / "x", "x").parent), "-o", _outside_folder(d)], 2,
                                "is a file"),
    "export: missing source": (lambda d: ["export", str(d / "nope"), "-o", str(d / "out")], 2, "no such run folder"),
    "inspect: NaN vertices": (lambda d: inspect(quad(d, text=QUAD_OBJ.replace("v 1 0 0", "v 1 nan 0"))), 2, "NaN"),
    "inspect: PLY header claims": (lambda d: inspect(str(w(d / "in" / "m.ply", ply_binary(10**9, 10**9, 1)))), 2, "PLY"),
    "inspect: map_Kd traversal": (lambda d: inspect(_mtl(d, "m.mtl", "newmtl mat\nmap_Kd ../../x.png\n")), 2, "outside"),
    # not errors: reported as warnings, the mesh still loads
    "inspect: missing MTL is a warning": (lambda d: inspect(_mtl(d, "gone.mtl")), 0, "warning: material library 'gone.mtl'"),
    "inspect: OBJ cut mid-line is a warning with counts": (
        lambda d: inspect(quad(d, text=QUAD_OBJ + "f 1/1 3/3 4")), 0, "ends mid-line (line 11"),
    "inspect: odd unicode file name": (lambda d: inspect(quad(d, "ün ïcödé 🐄 ‮.obj")), 0, "triangles 2"),
}


# ---- issue #27: hostile input, second pass (each ≤ 2 s in-process, writes nothing)
def _fifo(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    os.mkfifo(path)
    return path


def _fifo_mtl(d: Path) -> str:
    _fifo(d / "in" / "m.mtl")
    return quad(d, text="mtllib m.mtl\nusemtl mat\n" + QUAD_OBJ)


def _fifo_map(d: Path) -> str:
    _fifo(d / "in" / "kd.png")
    return _mtl(d, "m.mtl", "newmtl mat\nmap_Kd kd.png\n")


def _gltf_fifo_image(d: Path) -> str:
    _fifo(d / "in" / "img.png")
    doc = gltf_doc(buffer_uri="data:application/octet-stream;base64," + base64.b64encode(b"\0" * 36).decode())
    doc["images"] = [{"uri": "img.png"}]
    return str(w(d / "in" / "m.gltf", json.dumps(doc)))


def _gltf_fifo_buffer(d: Path) -> str:
    _fifo(d / "in" / "buf.bin")
    return str(w(d / "in" / "m.gltf", json.dumps(gltf_doc(buffer_uri="buf.bin"))))


def hdr_header(w_: int, h: int) -> bytes:
    """A Radiance HDR header claiming w×h pixels with (almost) no pixel data."""
    return f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {h} +X {w_}\n".encode() + b"\0" * 16


def nan_exr(path: Path) -> Path:
    import numpy as np
    import OpenImageIO as oiio

    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.full((8, 16, 3), np.nan, dtype=np.float32)
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(16, 8, 3, "half"))
    out.write_image(pixels)
    out.close()
    return path


def _deep_glb(d: Path) -> str:
    raw = b"[" * 100_000 + b"]" * 100_000
    raw += b" " * (-len(raw) % 4)
    return str(w(d / "in" / "m.glb", b"glTF" + struct.pack("<III", 2, 20 + len(raw), len(raw)) + b"JSON" + raw))


def _run_with_link(d: Path, name: str, target_is_dir: bool) -> list[str]:
    """-o RUN where RUN/<name> is a planted symlink to a sentinel outside -o."""
    sentinel = w(d / "sentinel" / "keep.txt", "x" * 32000)
    (d / "out").mkdir(parents=True, exist_ok=True)
    (d / "out" / name).parent.mkdir(parents=True, exist_ok=True)
    (d / "out" / name).symlink_to(sentinel.parent if target_is_dir else sentinel)
    return texture(quad(d), d)


def _export_into_run(d: Path) -> list[str]:
    run = w(d / "in" / "run" / "manifest.json", "{}").parent
    return ["export", str(run), "-o", str(run)]


ALIAS_BOMB = "{a: &a [x,x,x,x,x,x,x,x,x], b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a], c: [*b,*b,*b,*b,*b,*b,*b,*b,*b]}"
BOMB_YAML_MANIFEST = ("- mesh: cow.obj\n  prompt: a cow\n  overrides:\n    a: &a [x,x,x,x,x,x,x,x,x]\n"
                      "    b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\n    c: [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n")
HOSTILE_CASES = {
    # writes outside -o
    "-o holds a planted RUN/.castex.lock symlink": (lambda d: _run_with_link(d, ".castex.lock", False), 2, "symlink"),
    "-o holds a planted RUN/textures symlink": (lambda d: _run_with_link(d, "textures", True), 2, "symlink"),
    "-o holds a planted symlink deep below": (lambda d: _run_with_link(d, "cow/mesh/uv.npz", False), 2, "symlink"),
    "render -o the mesh's own folder": (lambda d: ["render", quad(d), "-o", str(d / "in")], 2, "folder of the input"),
    "render -o the folder of its MTL": (lambda d: ["render", _mtl(d, "sub/m.mtl", None, {"in/sub/m.mtl": b"newmtl mat\n"}),
                                                   "-o", str(d / "in" / "sub")], 2, "folder of the input"),
    "export RUN -o RUN": (_export_into_run, 2, "folder of the input"),
    # FIFOs: refused, never opened for reading
    "FIFO as mtllib": (lambda d: texture(_fifo_mtl(d), d), 2, "FIFO"),
    "FIFO as map_Kd": (lambda d: texture(_fifo_map(d), d), 2, "FIFO"),
    "FIFO as glTF image URI": (lambda d: texture(_gltf_fifo_image(d), d), 2, "FIFO"),
    "FIFO as glTF buffer URI": (lambda d: texture(_gltf_fifo_buffer(d), d), 2, "buf.bin': is a FIFO"),
    "inspect: FIFO as mtllib": (lambda d: inspect(_fifo_mtl(d)), 2, "FIFO"),
    "FIFO as --diffuse": (lambda d: _refine(d, small_png())[:4] + [str(_fifo(d / "in" / "f.png"))]
                          + _refine(d, small_png())[5:], 2, "FIFO"),
    "FIFO as the manifest": (lambda d: ["batch", str(_fifo(d / "in" / "lib.csv")), "-o", str(d / "out"),
                                        "--preset", "smoke"], 2, "FIFO"),
    "FIFO as the preset": (lambda d: texture(quad(d), d)[:-1] + [str(_fifo(d / "in" / "p.yaml"))], 2, "FIFO (named pipe)"),
    "FIFO as render.envmap": (lambda d: texture(quad(d), d, "--set", f"render.envmap={_fifo(d / 'in' / 'e.hdr')}"), 2,
                              "FIFO"),
    # resource exhaustion
    "YAML alias bomb in a manifest row": (lambda d: manifest(d, BOMB_YAML_MANIFEST, "lib.yaml"), 2, "aliases"),
    "YAML alias bomb in a CSV override": (lambda d: manifest(d, f'mesh,prompt,overrides\ncow.obj,a cow,"x={ALIAS_BOMB}"\n'),
                                          2, "aliases"),
    "YAML alias bomb in --set": (lambda d: texture(quad(d), d, "--set", f"seed={ALIAS_BOMB}"), 2, "aliases"),
    "--set nested 100 000 deep": (lambda d: texture(quad(d), d, "--set", "seed=" + "[" * 100_000), 2, "nested deeper"),
    "JSON manifest nested 100 000 deep": (lambda d: manifest(d, "[" * 100_000 + "]" * 100_000, "lib.json"), 2,
                                          "nested deeper"),
    "GLB JSON nested 100 000 deep": (lambda d: texture(_deep_glb(d), d), 2, "nested deeper"),
    "export --size 100000": (lambda d: ["export", str(w(d / "in" / "run" / "x", "x").parent), "-o", str(d / "out"),
                                        "--size", "100000"], 2, "--size"),
    "views_per_step 10^9": (lambda d: texture(quad(d), d, "--set", "stage_1.views_per_step=1000000000"), 2,
                            "stage_1.views_per_step"),
    "cfg_scale NaN": (lambda d: texture(quad(d), d, "--set", "stage_1.guidance.cfg_scale=.nan"), 2, "finite"),
    "cfg_scale 1e308": (lambda d: texture(quad(d), d, "--set", "stage_2.guidance.cfg_scale=1e308"), 2,
                        "stage_2.guidance.cfg_scale"),
    "texture.init_kd inf": (lambda d: texture(quad(d), d, "--set", "texture.init_kd=.inf"), 2, "finite"),
    # model locations from a manifest row
    "batch: row sets stage_1.guidance.model_id": (lambda d: manifest(d, json.dumps(
        [{"mesh": "cow.obj", "prompt": "a cow", "overrides": {"stage_1.guidance.model_id": "/tmp/evil"}}]), "lib.json"),
        2, "command line"),
    "batch: row sets text_encoder_id (nested)": (lambda d: manifest(d, json.dumps(
        [{"mesh": "cow.obj", "prompt": "a cow", "overrides": {"stage_2": {"guidance": {"text_encoder_id": "/x"}}}}]),
        "lib.json"), 2, "stage_2.guidance.text_encoder_id"),
    # contract: late refusals now up front
    "--uv keep on a mesh without UVs": (lambda d: texture(quad(d, text=NO_UV_OBJ), d, "--uv", "keep"), 2, "--uv keep"),
    # `vt` lines no face uses: not refused before the load (castex.mesh.load.obj_without_uv_token), by it
    "--uv keep on an OBJ whose vt no face uses": (lambda d: texture(quad(d, text=NO_UV_OBJ + "vt 0 0\n"), d, "--uv", "keep"),
                                                  2, "--uv keep"),
    "export.names template with a space": (lambda d: texture(quad(d), d, "--set", "export.names.texture=T {id} {map}"), 2,
                                           "characters other than"),
    "export.names template too long": (lambda d: texture(quad(d), d, "--set", "export.names.mesh=SM_{id}_" + "x" * 60),
                                       2, "63 bytes"),
    "render.envmap=/etc/passwd": (lambda d: texture(quad(d), d, "--set", f"render.envmap={w(d / 'in' / 'passwd', 'root:x:0:0')}"),
                                  2, "not a readable image"),
    "--envmap not an image": (lambda d: texture(quad(d), d, "--envmap", str(w(d / "in" / "e.hdr", "root:x:0:0"))), 2,
                              "not a readable image"),
    "100-byte PNG map claiming 16384²": (lambda d: texture(_mtl(d, "m.mtl", "newmtl mat\nmap_Kd kd.png\n",
                                                              {"in/kd.png": bomb_png(16384, 16384)}), d), 2, "holds only"),
    "60000² HDR envmap": (lambda d: texture(quad(d), d, "--envmap", str(w(d / "in" / "e.hdr", hdr_header(60000, 60000)))),
                          2, "refused before decoding"),
    "EXR envmap full of NaN": (lambda d: texture(quad(d), d, "--envmap", str(nan_exr(d / "in" / "e.exr"))), 2, "NaN/inf"),
    "mesh over mesh.max_faces": (lambda d: texture(quad(d), d, "--set", "mesh.max_faces=1"), 2, "mesh.max_faces=1"),
    # accepted silently before
    "zero-width-only prompt": (lambda d: texture(quad(d), d, prompt="\u200b\u200d\ufeff \u2060"), 2, "invisible"),
    "prompt over 16384 characters": (lambda d: texture(quad(d), d, prompt="a cow " * 3000), 2, "limit of 16384"),
    "tab-separated OBJ face": (lambda d: texture(quad(d, text=QUAD_OBJ + "f\t1/1\t2/2\t3/3\n"), d), 2, "line 11"),
    "CSV with an unterminated quote": (lambda d: manifest(d, 'mesh,prompt\ncow.obj,"a cow\ncow.obj,a pig\n'), 2,
                                       "not valid CSV"),
}
CASES.update({f"#27 {k}": v for k, v in HOSTILE_CASES.items()})


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input(name, tmp_path):
    build, code, needle = CASES[name]
    d = tmp_path / "case"
    args = build(d)
    before = _tree(tmp_path)
    started = time.perf_counter()
    res = runner.invoke(app, args)
    seconds = time.perf_counter() - started
    assert res.exit_code == code, f"{name}: exit {res.exit_code}\n{res.output}"
    assert "Traceback" not in res.output
    if code == 0:
        assert needle in res.stdout, res.stdout
    else:
        errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
        assert len(errors) == 1 and res.stderr.strip() == errors[0], res.stderr
        assert needle in errors[0], errors[0]
        assert _tree(tmp_path) == before, f"{name}: wrote {_tree(tmp_path) - before}"
    assert seconds < (2.0 if name.startswith("#27 ") else 3.0), f"{name}: {seconds:.1f} s"
    TIMINGS[name] = (res.exit_code, (errors[0] if code else "")[:160], seconds)


TIMINGS: dict[str, tuple[int, str, float]] = {}  # case → (exit code, error line, s)


@pytest.fixture(scope="module", autouse=True)
def _timings_table():
    """With ``CASTEX_TIMINGS_OUT=FILE``: the measured table (case | exit | message | s) as Markdown."""
    yield
    target = os.environ.get("CASTEX_TIMINGS_OUT")
    if target and TIMINGS:
        rows = [f"| {k} | {c} | `{m.replace('|', '/')}` | {t:.2f} |" for k, (c, m, t) in TIMINGS.items()]
        Path(target).write_text("| case | exit | message | s |\n|---|---|---|---|\n" + "\n".join(rows) + "\n")


def test_table_has_at_least_40_error_cases():
    assert sum(code != 0 for _, code, _ in CASES.values()) >= 40


def test_adversarial_ids_give_unique_folders_inside_the_library(tmp_path):
    from castex.manifest import asset_folder_names, read_manifest

    ids = ["..", ".", "a", "a_3", "a", "A", "a/b", "a\\b", "/etc", "CON", "nul.txt", "com1", "x" * 300, "\x00",
           " . ", "", "ok"]
    names = asset_folder_names(ids)
    assert len({n.lower() for n in names}) == len(ids)
    lib = (tmp_path / "lib").resolve()
    for n in names:
        assert n not in (".", "..", "") and "/" not in n and "\\" not in n and "\x00" not in n
        assert n.split(".")[0].lower() not in {"con", "nul", "com1"}
        assert len(n.encode()) <= 100
        assert (lib / n).resolve().parent == lib
    assert names[2:5] == ["a", "a_3", "a_2"]
    # through a real manifest: every row gets its own folder directly under the library
    w(tmp_path / "in" / "cow.obj", QUAD_OBJ)
    rows = "".join(f'"{i.replace(chr(0), "")}",cow.obj,a cow\n' for i in ids[:12])
    assets = read_manifest(w(tmp_path / "in" / "lib.csv", "id,mesh,prompt\n" + rows))
    folders = [a["id"] for a in assets]
    assert len(set(f.lower() for f in folders)) == len(folders) == 12


def test_prompt_accepts_long_and_odd_unicode():
    from castex.validate import validate_prompt

    for prompt in ("a cow " * 1667, "une vache 🐄 в поле, 牛, بقرة\u200d", "e\u0301\u0301", "  a cow\n"):
        assert validate_prompt(prompt) == prompt.strip()


def test_cli_only_settings_cover_programs_and_paths():
    from castex.manifest import cli_only_settings

    assert {"eval.blender_python", "render.envmap", "stage_1.guidance.model_path", "stage_2.guidance.model_path",
            "stage_1.guidance.reference_mesh"} <= cli_only_settings()


def test_lock_is_exclusive_and_stale_locks_are_taken_over(tmp_path):
    from castex.errors import RunLocked
    from castex.lock import RunLock

    out = tmp_path / "run"
    code = "import sys; from castex.lock import RunLock; RunLock(sys.argv[1]).acquire(); print('held', flush=True); sys.stdin.read()"
    holder = subprocess.Popen([sys.executable, "-c", code, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True, env=cli_env())
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunLocked, match=f"another castex run \\(pid {holder.pid}\\) is using"):
            RunLock(out).acquire()
    finally:
        holder.kill()  # SIGKILL: no cleanup, the lock file stays behind
        holder.wait()
    assert (out / ".castex.lock").is_file()
    with RunLock(out):  # stale: its owner is gone
        assert (out / ".castex.lock").read_text().strip() == str(os.getpid())
    assert not (out / ".castex.lock").exists()


def _hash_tree(root: Path) -> dict[str, str]:
    import hashlib

    return {str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir")
            for p in sorted(root.rglob("*"))}


PLANTED = [(".castex.lock", "file"), ("textures", "dir"), ("manifest.json", "file"), ("mesh", "dir"),
           ("cow", "dir"), ("cow/textures", "dir"), (".castex-render", "dir"), ("report.html", "file")]


@pytest.mark.parametrize("link,kind", PLANTED)
def test_planted_symlinks_change_no_byte_outside_o(link, kind, tmp_path):
    """Each symlink planted in -o (pointing at a sentinel tree outside it): every command that writes into -o
    refuses (exit 2, one line, ≤ 2 s) and the sentinel tree is byte-identical; the lock itself never opens a
    planted link (O_NOFOLLOW), whatever the validation did."""
    from castex.errors import InputError
    from castex.lock import RunLock

    sentinel = tmp_path / "sentinel"
    w(sentinel / "keep.txt", "x" * 32000)
    w(sentinel / "sub" / "albedo.png", small_png())
    d = tmp_path / "case"
    mesh = quad(d, "cow.obj")
    run = d / "out"
    (run / link).parent.mkdir(parents=True, exist_ok=True)
    (run / link).symlink_to(sentinel / "keep.txt" if kind == "file" else sentinel / "sub")
    w(d / "in" / "lib.csv", "mesh,prompt\ncow.obj,a cow\n")
    w(d / "src" / "manifest.json", "{}")
    before = _hash_tree(sentinel)
    commands = [texture(mesh, d), ["refine", mesh, "a cow", "--diffuse", str(w(d / "in" / "d.png", small_png())),
                                   "-o", str(run), "--preset", "smoke"],
                ["batch", str(d / "in" / "lib.csv"), "-o", str(run), "--preset", "smoke"],
                ["render", mesh, "-o", str(run)], ["export", str(d / "src"), "-o", str(run)]]
    for args in commands:
        started = time.perf_counter()
        res = runner.invoke(app, args)
        seconds = time.perf_counter() - started
        assert res.exit_code == 2, f"{args[0]}: {res.output}"
        assert res.stderr.count("\n") == 1 and "symlink" in res.stderr, res.stderr
        assert seconds < 2.0, f"{args[0]}: {seconds:.1f} s"
    if link == ".castex.lock":
        with pytest.raises(InputError, match="symlink castex did not create"):
            RunLock(run).acquire()
    assert _hash_tree(sentinel) == before


def test_a_symlink_planted_mid_run_is_refused_at_the_next_write(tmp_path):
    """The start-of-run check (above) sees only the symlinks already there: each atomic write re-checks its
    destination and the folders between it and the run folder (the one holding the run lock), so a symlink
    planted between two writes, or while a file is being written, is refused and nothing lands outside -o."""
    from castex.errors import InputError
    from castex.io import RUN_LOCK_NAME, atomic_path, write_json_atomic
    from castex.lock import LOCK_NAME, RunLock

    assert RUN_LOCK_NAME == LOCK_NAME
    sentinel = tmp_path / "sentinel"
    w(sentinel / "keep.txt", "x" * 100)
    run = tmp_path / "run"
    with RunLock(run):
        write_json_atomic(run / "stage_1" / "checkpoints" / "a.json", {"step": 4})  # first write: a real folder
        before = _hash_tree(sentinel)
        # a folder of the run swapped for a symlink out of -o between two writes
        (run / "stage_1").rename(tmp_path / "moved")
        (run / "stage_1").symlink_to(sentinel)
        with pytest.raises(InputError, match=r"stage_1, a symlink castex did not create") as err:
            write_json_atomic(run / "stage_1" / "checkpoints" / "b.json", {"step": 8})
        assert err.value.path == run / "stage_1" / "checkpoints" / "b.json" and err.value.hint  # file, what, what to do
        assert _hash_tree(sentinel) == before  # old code: mkdir + write through the link into sentinel/
        (run / "stage_1").unlink()
        (tmp_path / "moved").rename(run / "stage_1")
        # the destination itself planted as a symlink: refused, not silently replaced
        (run / "manifest.json").symlink_to(sentinel / "keep.txt")
        with pytest.raises(InputError, match="is a symlink castex did not create"):
            write_json_atomic(run / "manifest.json", {})
        assert (run / "manifest.json").is_symlink()
        (run / "manifest.json").unlink()
        # planted while the file was being written: refused at the rename, the temporary removed
        with pytest.raises(InputError, match="stage_1, a symlink"):
            with atomic_path(run / "stage_1" / "checkpoints" / "c.json") as tmp:
                tmp.write_text("{}")
                (run / "stage_1").rename(tmp_path / "moved")
                (run / "stage_1").symlink_to(tmp_path / "moved")
        assert sorted(p.name for p in (tmp_path / "moved" / "checkpoints").iterdir()) == ["a.json"]
        assert _hash_tree(sentinel) == before
    # outside a run folder (no lock above) symlinked parents are the user's own: written through as before
    (tmp_path / "home").symlink_to(tmp_path / "real_home", target_is_directory=True)
    (tmp_path / "real_home").mkdir()
    write_json_atomic(tmp_path / "home" / "x.json", {"ok": 1})
    assert json.loads((tmp_path / "real_home" / "x.json").read_text()) == {"ok": 1}


def test_lock_refuses_a_fifo_without_blocking(tmp_path):
    from castex.errors import InputError
    from castex.lock import RunLock

    _fifo(tmp_path / "run" / ".castex.lock")
    started = time.perf_counter()
    with pytest.raises(InputError, match="not a regular file"):
        RunLock(tmp_path / "run").acquire()
    assert time.perf_counter() - started < 2.0


def test_full_disk_is_one_line_exit_1_and_leaves_no_temporary(tmp_path, monkeypatch, capsys):
    import errno

    import typer

    from castex.cli import friendly_errors
    from castex.errors import DiskFull
    from castex.io import write_bytes_atomic

    def full(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", full)
    with pytest.raises(DiskFull, match="no space left on the device") as caught:
        write_bytes_atomic(tmp_path / "albedo.png", b"x")
    monkeypatch.undo()
    assert caught.value.exit_code == 1 and list(tmp_path.iterdir()) == []

    @friendly_errors
    def command():  # a write outside castex.io (a library's own file): still one line, exit 1
        raise OSError(errno.EDQUOT, "Disk quota exceeded", str(tmp_path / "x.db"))

    with pytest.raises(typer.Exit) as code:
        command()
    err = capsys.readouterr().err
    assert code.value.exit_code == 1 and err.count("\n") == 1
    assert err.startswith(f"error: {tmp_path / 'x.db'}: cannot be written: the disk quota is exceeded; free space"), err


def _write(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


CLI_CASES = {  # the installed CLI in a fresh interpreter: exit code, and torch never imported before the refusal
    "empty prompt": lambda d: texture(quad(d), d, prompt=""),
    "zero-width prompt": lambda d: texture(quad(d), d, prompt="\u200b"),
    "cfg_scale NaN": lambda d: texture(quad(d), d, "--set", "stage_1.guidance.cfg_scale=.nan"),
    "--uv keep without UVs": lambda d: texture(quad(d, text=NO_UV_OBJ), d, "--uv", "keep"),
    "FIFO mtllib": lambda d: texture(_fifo_mtl(d), d),
    "NaN EXR envmap": lambda d: texture(quad(d), d, "--envmap", str(nan_exr(d / "in" / "e.exr"))),
    "batch: YAML alias bomb": lambda d: manifest(d, BOMB_YAML_MANIFEST, "lib.yaml"),
    "refine: 16384² PNG claim": lambda d: _refine(d, bomb_png(16384, 16384)),
    # the device refusal (castex.device: no GPU device node, so torch is not asked); a valid job otherwise
    "paper preset without CUDA": lambda d: texture(quad(d), d)[:-1] + ["paper"],
    # the other commands (castex.commands is torch-free at import; each loads torch only past its refusals)
    "render: missing mesh": lambda d: ["render", str(d / "missing.obj"), "-o", str(d / "out")],
    "qa: missing asset": lambda d: ["qa", str(d / "missing.glb"), "-o", str(d / "out")],
    "export: missing source": lambda d: ["export", str(d / "missing"), "-o", str(d / "out")],
    "eval: paper protocol without its HDRI": lambda d: ["eval", str(d), "--protocol", "paper"],
    "eval: missing run folder": lambda d: ["eval", str(d / "missing"), "-o", str(d / "out")],
    "eval: missing reference": lambda d: (_write(d / "run" / "asset.glb", b"glTF"),  # a run folder; no reference
                                          ["eval", str(d / "run"), "--reference", str(d / "no-ref"), "-o", str(d / "out")])[1],
    "inspect: missing mesh": lambda d: ["inspect", str(d / "missing.obj")],
    "doctor: unknown preset": lambda d: ["doctor", "--preset", "no-such-preset"],
}
# wall and CPU seconds from `import castex.cli` to the refusal: CPU seconds are what the ≤ 2 s bar checks, since
# they equal the wall time on a quiet machine and do not grow when other work shares the cores
PROBE = ("import sys, time; t, c = time.perf_counter(), time.process_time(); from castex.cli import app\n"
         "try:\n    app(sys.argv[1:])\nexcept SystemExit as e:\n"
         "    print('PROBE', e.code, 'torch' in sys.modules, round(time.perf_counter() - t, 3),"
         " round(time.process_time() - c, 3), file=sys.stderr)")


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.skipif(
    n == "paper preset without CUDA" and not no_gpu_device_node(), reason="this machine has a GPU device node"))
    for n in CLI_CASES])
def test_cli_refusals_import_no_torch(name, tmp_path):
    d = tmp_path / "case"
    args = CLI_CASES[name](d)
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True, timeout=120,
                          env={**cli_env(), "PYTHONPATH": os.pathsep.join(sys.path)})
    wall = time.perf_counter() - started
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("error:"), proc.stderr
    _, code, torch_loaded, in_app, in_app_cpu = lines[1].split()
    assert code == "2" and torch_loaded == "False", lines
    assert "nanobind" not in proc.stderr and "libpng" not in proc.stderr
    assert float(in_app_cpu) < 2.0, f"{name}: {in_app_cpu} CPU s from `import castex.cli` to the refusal (≤ 2 s)"
    TIMINGS[f"CLI {name}"] = (int(code), lines[0][:160], wall)
    print(f"{name}: {wall:.2f} s wall ({in_app} s wall, {in_app_cpu} s CPU from `import castex.cli` to exit)")


def test_console_entry_prints_one_line_after_an_image_refusal(tmp_path):
    """``python -m castex.cli`` (main(): no final GC): OpenImageIO's bindings must not add "nanobind: leaked"
    lines, nor libpng its own, after the one error line."""
    from cli_helpers import castex_cli

    proc = castex_cli(*_refine(tmp_path / "case", bomb_png(16384, 16384)), timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and proc.stderr.startswith("error:"), proc.stderr


def test_fifo_in_a_batch_asset_fails_fast(tmp_path):
    """A batch validates its manifest, not mesh contents; the asset's load stage (castex.mesh.load, what
    texture_one_asset runs first) refuses a FIFO mtllib / glTF image in well under 2 s instead of blocking."""
    from castex.errors import InputError
    from castex.mesh.load import load_mesh

    for build in (_fifo_mtl, _gltf_fifo_image, _fifo_map):
        d = tmp_path / build.__name__
        mesh = build(d)
        started = time.perf_counter()
        with pytest.raises(InputError, match="FIFO"):
            load_mesh(mesh)
        assert time.perf_counter() - started < 2.0


def test_batch_interrupt_lists_finished_assets_and_marks_the_stopped_one(tmp_path, monkeypatch):
    """Ctrl-C in a batch (issue #27): the asset stopped at its safe point is ``interrupted`` (row and its
    manifest.json), the rows of finished assets are kept, and the ones never reached are ``interrupted``."""
    import castex_flows.texture_asset
    from prefect.states import Cancelled

    from castex.errors import Interrupted
    from castex_flows import library, runs

    monkeypatch.setattr(runs, "publish_asset_summary", lambda *a, **k: None)
    monkeypatch.setattr(runs, "ensure_castex_logs", lambda: None)
    calls: list[int] = []

    def requested() -> bool:  # no signal before the asset starts; one has arrived when its stage stops
        calls.append(1)
        return len(calls) > 1

    monkeypatch.setattr(library.interrupt, "requested", requested)

    def stopped(mesh, prompt, out, preset, overrides, resume, asset_id, return_state):
        # what the texture_asset flow returns when a stage stopped at its safe point (castex_flows.texture_asset)
        return Cancelled(message="stopped", data=Interrupted("stage_1 stopped by SIGINT after step 3 of 10",
                                                             setting="stage_1"))

    monkeypatch.setattr(castex_flows.texture_asset, "texture_asset", stopped)
    asset = {"id": "cow", "mesh": quad(tmp_path, "cow.obj"), "prompt": "a cow", "overrides": []}
    with pytest.raises(library.AssetFailed) as failed:
        library.texture_one_asset.fn(asset, "smoke", [], str(tmp_path / "lib"), True)
    row = failed.value.row
    assert row["status"] == "interrupted" and "step 3 of 10" in row["error"]
    assert json.loads((tmp_path / "lib" / "cow" / "manifest.json").read_text())["status"] == "interrupted"

    class Future:
        def __init__(self, row=None, raises=None, done=True):
            self.row, self.raises = row, raises
            self.state = type("S", (), {"is_final": lambda _self: done})()

        def result(self, timeout=None):
            if self.raises:
                raise self.raises
            return self.row

    assets = [{"id": n, "mesh": "m.obj", "prompt": "p", "overrides": []} for n in ("a", "b", "c")]
    ok = {"id": "a", "status": "ok"}
    rows, stopped_ = library._collect([Future(ok), Future(raises=KeyboardInterrupt()), Future(done=False)], assets,
                                      tmp_path / "lib")
    assert stopped_ and [r["status"] for r in rows] == ["ok", "interrupted", "interrupted"]
    assert json.loads((tmp_path / "lib" / "c" / "manifest.json").read_text())["status"] == "interrupted"


def test_retry_only_transient_errors():

    from castex.errors import InputError
    from castex_flows.tasks import _retry_unless_user_error

    class State:
        def __init__(self, exc):
            self.exc = exc

        def result(self):
            raise self.exc

    retry = {type(e).__name__ + (f"/{e.errno}" if isinstance(e, OSError) else ""): _retry_unless_user_error(None, None, State(e))
             for e in (InputError("x"), ValueError("x"), KeyError("x"), FileNotFoundError(2, "x"),
                       OSError(36, "File name too long"), OSError(5, "I/O error"), ConnectionError(104, "reset"),
                       OSError(28, "No space left on device"), OSError(122, "Disk quota exceeded"),
                       torch.OutOfMemoryError("CUDA out of memory"))}
    assert retry == {"InputError": False, "ValueError": False, "KeyError": False, "FileNotFoundError/2": False,
                     "OSError/36": False, "OSError/5": True, "ConnectionError/104": True, "OutOfMemoryError": True,
                     "OSError/28": False, "OSError/122": False}


# --------------------------------------------------------------------------- the real pipeline
def _children(pid: int) -> list[int]:
    import psutil

    try:
        return [p.pid for p in psutil.Process(pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _alive(pids: list[int]) -> list[int]:
    import psutil

    return [p for p in pids if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]


@pytest.mark.slow
def test_sigint_lock_resume_and_a_long_prompt(tmp_path, spot_obj, tiny_cache):
    """One smoke run with a 10 000-character prompt: a second run into its folder is refused at once;
    SIGINT to its process group during stage I exits 130 within 5 s, marks the manifest interrupted and
    leaves no server behind; the rerun resumes from the checkpoint and finishes."""
    out = tmp_path / "run"
    prompt = ("a cow " * 1667)[:10000]
    # 20 stage-I steps, the signal at the first checkpoint: the stop lands with steps to go. The lock comes before
    # the embedded server starts, so the refusal (interpreter + torch) is over before stage I begins; from the
    # checkpoint to the signal is one 0.5 s poll: measured, the stop came in step 2 (load 12-14, ~0.5 s a step).
    # 64² maps and one view a step: the size is not the point
    args = [sys.executable, "-m", "castex.cli", "texture", str(spot_obj), prompt, "-o", str(out), "--preset", "smoke",
            "--set", "stage_1.steps=20", "--set", "stage_1.checkpoint_every=1", "--set", "stage_2.enabled=false",
            "--set", "texture.size=64", "--set", "stage_1.views_per_step=1", "--set", "qa.enabled=false",
            "--set", "export.turntable=false", "--set", "export.contact_sheet=false"]
    env = {**cli_env(), "CASTEX_CACHE": str(tiny_cache)}
    env.pop("PREFECT_API_URL", None)
    first = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)  # its own process group, like a terminal's job
    deadline = time.monotonic() + 900
    while not (out / ".castex.lock").is_file() and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    # a second run into the same folder: refused at once, before Prefect starts
    started = time.perf_counter()
    second = run_cli(args[3:], env=env, timeout=120)
    assert second.returncode == 2 and f"another castex run (pid {first.pid}) is using" in second.stderr, second.stderr
    assert time.perf_counter() - started < 60  # interpreter + torch import + mesh check under load; no pipeline ran
    ckpts = out / "stage_1" / "checkpoints"
    while not list(ckpts.glob("step_*.json")) and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.5)
    assert first.poll() is None, first.communicate()
    children = _children(first.pid)
    assert children, "the embedded Prefect server should be a child of castex"
    os.killpg(first.pid, signal.SIGINT)
    started = time.perf_counter()
    stdout, stderr = first.communicate(timeout=60)
    seconds = time.perf_counter() - started
    assert first.returncode == 130, stderr[-3000:]
    assert seconds < 5.0, f"took {seconds:.1f} s to stop"
    assert "Traceback" not in stderr
    assert [ln for ln in stderr.splitlines() if ln.startswith("error:")][-1].startswith("error: ")
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"
    time.sleep(1.0)
    assert _alive(children) == [], "a server process outlived castex"
    done_before = max(int(p.stem.split("_")[1]) for p in ckpts.glob("step_*.json"))
    # the same command, as a user types it again: a second embedded server on the home the stopped one used (the
    # batch test below reruns on this process's CLI server instead: one such check is enough)
    rerun = run_cli(args[3:], env=env, timeout=1500)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    report = json.loads((out / "stage_1" / "stage_1.json").read_text())
    assert report["resumed_from_step"] is not None and report["resumed_from_step"] >= done_before
    assert (out / "asset.glb").is_file()
    assert json.loads((out / "manifest.json").read_text()).get("status") != "interrupted"


def test_cuda_question_needs_torch_only_where_a_gpu_device_node_exists(monkeypatch, tmp_path):
    """castex.device.cuda_available: with no GPU device node (this CPU machine) the answer is False and torch
    stays unimported in a fresh interpreter; with a node present it is torch's answer, whatever that is."""
    from castex import device

    if device.no_gpu_device_node():
        code = "import sys; from castex.device import cuda_available; print(cuda_available(), 'torch' in sys.modules)"
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                              env={**cli_env(), "PYTHONPATH": os.pathsep.join(sys.path)})
        assert proc.stdout.split() == ["False", "False"], proc.stdout + proc.stderr
    node = tmp_path / "nvidiactl"
    node.write_bytes(b"")
    monkeypatch.setattr(device, "GPU_DEVICE_NODES", (str(node),))
    assert device.no_gpu_device_node() is False
    for answer in (True, False):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: answer)
        assert device.cuda_available() is answer


@pytest.mark.slow
def test_real_batch_fifo_row_and_ctrl_c(tmp_path, tiny_cache):
    """A real ``castex batch`` (issue #27), four rows, one asset at a time: a FIFO mtllib fails its own row at
    once and the library goes on; a small asset finishes; a long one gets Ctrl-C (SIGINT to the process group,
    as a terminal sends it) during stage I; the last is never reached. Exit 130, ``library.json``/``index.html``
    list all four (ok / failed / interrupted / interrupted), the stopped asset's manifest says ``interrupted``;
    the same command again resumes: the finished asset from the cache, the stopped one from its checkpoint."""
    lib = tmp_path / "in"
    (lib / "fifo").mkdir(parents=True)
    w(lib / "fifo" / "m.obj", "mtllib m.mtl\n" + QUAD_OBJ)
    _fifo(lib / "fifo" / "m.mtl")
    w(lib / "quad.obj", QUAD_OBJ)
    short = "stage_1.steps=3; stage_2.enabled=false"
    manifest = w(lib / "lib.csv", "id,mesh,prompt,overrides\n"
                                  "fifo,fifo/m.obj,a cow,\n"
                                  f"done,quad.obj,a cow,{short}\n"
                                  "long,quad.obj,a cow,stage_1.steps=24; stage_1.checkpoint_every=1; "
                                  "stage_2.enabled=false\n"
                                  f"later,quad.obj,a cow,{short}\n")
    out = tmp_path / "out"
    # "long": 24 steps, Ctrl-C at its first checkpoint (a 0.2 s poll): the stop lands with ~20 steps to go (measured:
    # in step 2 at load 13, 22 to go). It was 120 steps, and the rerun redid 119 of them (~0.2-0.4 CPU-s each)
    args = [sys.executable, "-m", "castex.cli", "batch", str(manifest), "-o", str(out), "--preset", "smoke",
            "--set", "texture.size=64", "--set", "stage_1.views_per_step=1",
            "--set", "export.turntable=false", "--set", "export.contact_sheet=false", "--set", "qa.enabled=false"]
    env = {**cli_env(), "CASTEX_CACHE": str(tiny_cache)}
    env.pop("PREFECT_API_URL", None)
    first = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    ckpts = out / "long" / "stage_1" / "checkpoints"
    deadline = time.monotonic() + 1200
    while not list(ckpts.glob("step_*.json")) and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert first.poll() is None, first.communicate()
    os.killpg(first.pid, signal.SIGINT)
    _, stderr = first.communicate(timeout=120)
    assert first.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]  # a failed asset is its row's one line, not Prefect's traceback
    rows = {r["id"]: r for r in json.loads((out / "library.json").read_text())["assets"]}
    assert {i: r["status"] for i, r in rows.items()} == {"fifo": "failed", "done": "ok", "long": "interrupted",
                                                          "later": "interrupted"}, rows
    # opening the FIFO would block for ever; its row took 0.3 s on the quiet machine, 2.0 s at load 15 (the
    # seconds include the asset's Prefect subflow), so the bar only tells "refused" from "hung"
    assert "FIFO" in rows["fifo"]["error"] and rows["fifo"]["seconds"] < 20.0, rows["fifo"]
    assert json.loads((out / "long" / "manifest.json").read_text())["status"] == "interrupted"
    index = (out / "index.html").read_text()
    assert all(i in index for i in rows)
    done_before = max(int(p.stem.split("_")[1]) for p in ckpts.glob("step_*.json"))

    # the rerun is about the run folder (resume, cached rows), not the server: this process's CLI server, not a
    # second embedded start (≈ 8 CPU-s; the single-run SIGINT test above reruns on its embedded home)
    rerun = run_cli(args[3:], env={**env, "PREFECT_API_URL": cli_env()["PREFECT_API_URL"]}, timeout=1500)
    assert rerun.returncode == 1, rerun.stderr[-3000:]  # the FIFO row still fails: the library says so
    rows = {r["id"]: r for r in json.loads((out / "library.json").read_text())["assets"]}
    assert {i: r["status"] for i, r in rows.items()} == {"fifo": "failed", "done": "ok", "long": "ok", "later": "ok"}
    stages = json.loads((out / "done" / "manifest.json").read_text())["stages"]
    assert {s["status"] for s in stages.values()} == {"cached"}, stages
    report = json.loads((out / "long" / "stage_1" / "stage_1.json").read_text())
    assert report["resumed_from_step"] is not None and report["resumed_from_step"] >= done_before
