"""Method inputs prepared like Text2Tex's (``castex eval-prepare``): the public code's Objaverse preprocessing.

The public CasTex evaluation textures *preprocessed* meshes, not the raw GLBs
(``objaverse_eval/objaverse_data_utils/download_objaverse_subset.py:169–183``):
Blender imports the GLB and writes an OBJ centred and scaled to unit extent
(``blender_process_glb.py``), the texture references are stripped and all objects
collapsed into one (``remove_tails``, ``collapse_objects``), and xatlas makes new
UVs (``parameterize_mesh.py``: ``trimesh.load_mesh(force="mesh")``, then
``xatlas.parametrize`` / ``xatlas.export``). The result holds positions, xatlas
UVs and triangles only — no normals, no materials.

Here the same result comes from trimesh and xatlas directly (no Blender): the
GLB's scene is flattened into one world-space mesh (``force="mesh"``, which also
drops its materials), centred on its bounding box and scaled to largest extent 1,
and parametrized by xatlas. Blender's glTF → OBJ round trip in the public code is
an axis conversion there and back (+Y up in both files), so the geometry is the
same up to vertex order. Each output is named :data:`PREPARED_NAME`, which is how
``castex eval`` tells (from a run's ``manifest.json``) that a row used these inputs.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import atomic_path, sha256_file, write_json_atomic, write_text_atomic, read_json

PREPARED_NAME = "text2tex_input.obj"


def text2tex_input(mesh_path: str | Path, out_obj: str | Path) -> dict:
    """One mesh → ``out_obj`` (positions + xatlas UVs, unit extent, centred); → a summary dict."""
    import trimesh
    import xatlas

    mesh_path = Path(mesh_path)
    if not mesh_path.is_file():
        raise InputError("mesh to prepare not found", path=mesh_path)
    try:
        mesh = trimesh.load(mesh_path, force="mesh")
    except Exception as exc:  # trimesh raises many types for broken files
        raise InputError(f"not a readable mesh ({type(exc).__name__}: {exc})", path=mesh_path) from exc
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.uint32)
    if len(faces) == 0:
        raise InputError("the mesh has no triangles", path=mesh_path)
    lo, hi = vertices.min(0), vertices.max(0)
    extent = float((hi - lo).max())
    if not extent > 0:
        raise InputError("the mesh has an empty bounding box", path=mesh_path)
    vertices = (vertices - (lo + hi) / 2) / extent  # blender_process_glb.py: centre_and_rescale
    vmapping, indices, uvs = xatlas.parametrize(vertices, faces)
    with atomic_path(out_obj) as tmp:
        xatlas.export(str(tmp), vertices[vmapping], indices, uvs)
    return {"source": str(mesh_path), "source_sha256": sha256_file(mesh_path), "output": str(out_obj),
            "vertices": int(len(vmapping)), "faces": int(len(indices)), "source_extent": extent}


def prepare_manifest(manifest: str | Path, out: str | Path) -> dict:
    """Prepare every mesh of a CSV manifest (``id, mesh, prompt``, as :mod:`castex.eval.objaverse` writes)
    into ``out/<id>/text2tex_input.obj``; writes ``out/manifest.csv`` (same rows, prepared meshes)
    and ``out/prepared.json``. → the summary."""
    manifest, out = Path(manifest), Path(out)
    if not manifest.is_file():
        raise InputError("manifest not found", path=manifest, hint="a CSV with columns id, mesh, prompt")
    rows = list(csv.DictReader(manifest.read_text(encoding="utf-8").splitlines()))
    if not rows or not {"mesh", "prompt"} <= set(rows[0]):
        raise InputError("manifest lacks columns mesh, prompt (or holds no rows)", path=manifest)
    done, out_rows = [], []
    for i, row in enumerate(rows):
        src = Path(row["mesh"])
        src = src if src.is_absolute() else manifest.parent / src
        name = "".join(c if c.isalnum() or c in "._-" else "_" for c in (row.get("id") or src.stem)) or f"asset_{i}"
        target = out / name / PREPARED_NAME
        done.append(text2tex_input(src, target))
        out_rows.append(row | {"mesh": f"{name}/{PREPARED_NAME}"})
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(out_rows)
    write_text_atomic(out / "manifest.csv", buf.getvalue())
    summary = {"method_inputs": "text2tex", "source_manifest": str(manifest), "assets": done}
    write_json_atomic(out / "prepared.json", summary)
    return summary


def method_inputs(run_dir: Path) -> str:
    """Which method inputs a run used, from its ``manifest.json`` (input mesh name) and ``config.yaml``."""
    try:
        mesh = ((read_json(Path(run_dir) / "manifest.json").get("inputs") or {}).get("mesh") or {}).get("path")
    except (OSError, ValueError, AttributeError):
        mesh = None
    if mesh and Path(str(mesh)).name == PREPARED_NAME:
        return "Text2Tex-style (castex eval-prepare: OBJ, no materials, xatlas UVs)"
    if mesh is None:
        return "unknown (no manifest)"
    return "as given (raw mesh)"
