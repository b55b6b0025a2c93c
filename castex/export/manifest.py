"""The run manifest: everything needed to reproduce and to audit one run.

``manifest.json`` (schema ``castex.manifest/1``)::

    {
      "schema": "castex.manifest/1",
      "created": "2026-...Z",             # UTC, ISO 8601
      "castex_version": "0.1.0",
      "platform": {"python": ..., "system": ..., "machine": ...},
      "libraries": {"torch": "2.13.0", "diffusers": ..., ...},   # null = not installed
      "inputs":  {"mesh": {"path": ..., "sha256": ..., "bytes": ...}, ...},
      "config":  {...},                   # the resolved config
      "stages":  {"load": {"status": "ok", "seconds": 0.4, ...}, ...},
      "outputs": {"glb": {"path": "asset.glb", "sha256": ..., "bytes": ...}, ...},
      "metrics": {...} | null
    }

Paths inside the run folder are stored relative to it (the folder can be moved);
others absolute. A missing file is recorded with ``"sha256": null, "missing": true``
rather than failing: an audit of a failed run is still useful.
"""

from __future__ import annotations

import platform
import sys
from datetime import datetime, timezone
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from .. import __version__
from ..io import read_json, sha256_file, write_json_atomic

MANIFEST_NAME = "manifest.json"
SCHEMA = "castex.manifest/1"
# distributions whose versions decide what a run produces
LIBRARIES = ("castex", "torch", "numpy", "diffusers", "transformers", "accelerate", "sentencepiece",
             "prefect", "trimesh", "xatlas", "pymeshlab", "embreex", "nvdiffrast", "OpenImageIO",
             "scipy", "pillow", "imageio", "pydantic")


def library_versions(names: tuple[str, ...] = LIBRARIES) -> dict[str, str | None]:
    """``{distribution: version or None}`` from the installed package metadata."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = None
    return out


def file_record(path: str | Path, run_dir: Path) -> dict[str, Any]:
    """``{"path", "sha256", "bytes"}`` for one file (``missing: true`` when absent)."""
    path = Path(path)
    full = path if path.is_absolute() else run_dir / path
    try:
        shown = full.resolve().relative_to(run_dir.resolve()).as_posix()
    except ValueError:
        shown = str(full.resolve())
    if not full.is_file():
        return {"path": shown, "sha256": None, "bytes": None, "missing": True}
    return {"path": shown, "sha256": sha256_file(full), "bytes": full.stat().st_size}


def write_manifest(
    run_dir: Path,
    *,
    inputs: dict[str, Path],
    config: dict,
    stages: dict[str, dict],
    outputs: dict[str, Path],
    metrics: dict | None = None,
) -> Path:
    """Write ``run_dir/manifest.json`` atomically and return its path.

    ``inputs``/``outputs``: ``{name: path}`` (relative paths are taken relative to
    ``run_dir``); ``config``: the resolved config as a dict; ``stages``:
    ``{stage: {"status": "ok" | "failed" | "skipped" | "cached", "seconds": float, ...}}``
    (anything JSON-able is kept); ``metrics``: free-form numbers (FID, PSNR, ...).
    """
    run_dir = Path(run_dir)
    doc = {
        "schema": SCHEMA,
        "created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "castex_version": __version__,
        "platform": {"python": sys.version.split()[0], "system": platform.system(),
                     "release": platform.release(), "machine": platform.machine()},
        "libraries": library_versions(),
        "inputs": {k: file_record(v, run_dir) for k, v in inputs.items()},
        "config": config,
        "stages": stages,
        "outputs": {k: file_record(v, run_dir) for k, v in outputs.items()},
        "metrics": metrics,
    }
    return write_json_atomic(run_dir / MANIFEST_NAME, doc)


def read_manifest(run_dir: Path) -> dict[str, Any] | None:
    """The manifest of ``run_dir``, or None when it has none."""
    path = Path(run_dir) / MANIFEST_NAME
    return read_json(path) if path.is_file() else None


def verify_manifest(run_dir: Path) -> list[str]:
    """Outputs whose file no longer matches the recorded hash (empty list = all intact)."""
    doc = read_manifest(run_dir) or {}
    bad = []
    for name, rec in (doc.get("outputs") or {}).items():
        now = file_record(rec["path"], Path(run_dir))
        if now["sha256"] != rec["sha256"]:
            bad.append(name)
    return bad
