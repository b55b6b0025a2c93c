"""The run manifest: everything needed to reproduce and to audit one run.

``manifest.json`` (schema ``castex.manifest/2``), written only through this module
(:func:`write_manifest` at the end of a run, failed or not; :func:`mark_status` when a
signal stops it)::

    {
      "schema": "castex.manifest/2",
      "created": "2026-...Z",             # UTC, ISO 8601
      "status": "ok" | "failed" | "interrupted",
      "castex_version": "0.1.0",
      "preset": "smoke",                  # config.preset
      "seed": 0,                          # config.seed (an int)
      "platform": {"python": ..., "system": ..., "machine": ...},
      "libraries": {"torch": "2.13.0", "diffusers": ..., ...},   # null = not installed
      "inputs":  {"mesh": {"path": ..., "sha256": ..., "bytes": ...},
                  "diffuse": {...},                            # refine only
                  "prompt": {"text": "a cow"},
                  "light": {"envmap": "builtin:mud_road_puresky", "name": "mud_road_puresky_1k",
                            "scale": 2.0, "path": ..., "sha256": ..., "bytes": ...}},
      "config":  {...},                   # the resolved config
      "stages":  {"load": {"status": "completed", "seconds": 0.4, "cost_seconds": 0.4, ...}, ...},
      "timing":  {"this_run_s": 12.3, "cost_s": 12.3},   # sums over the stages
      "outputs": {"glb": {"path": "asset.glb", "sha256": ..., "bytes": ...}, ...},
      "metrics": {...} | null
    }

Every value has its JSON type (numbers are numbers, booleans booleans, a missing
value ``null``), never a string spelling one: tests walk the manifests of real runs
for stringified values. ``stages.<stage>.seconds`` is the stage's wall time as the
flow measured it in *this run* (a cached stage: the cache lookup); ``cost_seconds`` is the
*cost of the result*: the seconds of the run that produced the stage's outputs (kept in its
stage record, so a fully cached rerun still shows what the work cost; null if unknown).
``timing`` sums both over the stages; reports, the library index and ``castex eval``'s runtime
use the cost (:func:`stage_cost`). The light is the one
``config.render.envmap`` names; the procedural studio has ``"path": null,
"sha256": null`` (it is code, covered by the stage's key).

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
from ..data import resolve_envmap
from ..errors import one_line
from ..io import read_json, sha256_file, write_json_atomic

MANIFEST_NAME = "manifest.json"
SCHEMA = "castex.manifest/2"
# distributions whose versions decide what a run produces
LIBRARIES = ("castex", "torch", "numpy", "diffusers", "transformers", "accelerate", "sentencepiece",
             "prefect", "trimesh", "xatlas", "pymeshlab", "embreex", "nvdiffrast", "OpenImageIO",
             "scipy", "pillow", "imageio", "pydantic")


def library_versions(names: tuple[str, ...] = LIBRARIES) -> dict[str, str | None]:
    """``{distribution: version or None}`` from the installed package metadata; torch as it names itself where this
    process imported it (``torch.__version__`` names the build: PyPI's CUDA wheel says ``2.13.0`` in its metadata and
    ``2.13.0+cu130`` there, so the metadata alone could not tell a CUDA result from a CPU one)."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = None
    torch = sys.modules.get("torch")
    if "torch" in out and out["torch"] is not None and isinstance(getattr(torch, "__version__", None), str):
        out["torch"] = str(torch.__version__)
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


def light_record(envmap: str | None, scale: float, run_dir: Path) -> dict[str, Any]:
    """The training light as a manifest input: the config's value, its name, scale and file record."""
    path = resolve_envmap(envmap)
    if path is None:  # the procedural studio (or None, which means it): code, no file
        return {"envmap": envmap or "builtin:studio", "name": "studio", "scale": float(scale),
                "path": None, "sha256": None, "bytes": None}
    return {"envmap": str(envmap), "name": Path(path).stem, "scale": float(scale), **file_record(path, run_dir)}


def _input_record(name: str, value: Any, run_dir: Path) -> dict[str, Any]:
    if isinstance(value, dict):  # a non-file input (already a record)
        return value
    if isinstance(value, (str, Path)):
        return file_record(value, run_dir)
    raise TypeError(f"manifest input {name!r}: expected a path or a record, got {type(value).__name__}")


def stage_cost(info: Any) -> float | None:
    """The cost of one stage's result in seconds: its ``cost_seconds`` (None: unknown, e.g. a cache hit on
    a record written before records kept seconds; never the lookup time), else (a manifest written before
    the field existed) its ``seconds``."""
    if not isinstance(info, dict):
        return None
    value = info["cost_seconds"] if "cost_seconds" in info else info.get("seconds")
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def timing(stages: dict[str, Any], exclude: tuple[str, ...] = ()) -> dict[str, float | None]:
    """``{"this_run_s", "cost_s"}``: this run's stage seconds and the cost of the result, summed over the
    stages not in ``exclude`` (None when no stage has a number)."""
    picked = [s for n, s in stages.items() if n not in exclude and isinstance(s, dict)]
    run = [float(s["seconds"]) for s in picked if isinstance(s.get("seconds"), (int, float))]
    cost = [c for c in (stage_cost(s) for s in picked) if c is not None]
    return {"this_run_s": round(sum(run), 3) if run else None, "cost_s": round(sum(cost), 3) if cost else None}


def write_manifest(
    run_dir: Path,
    *,
    inputs: dict[str, Path | dict],
    config: dict,
    stages: dict[str, dict],
    outputs: dict[str, Path],
    metrics: dict | None = None,
    prompt: str | None = None,
    preset: str | None = None,
    seed: int | None = None,
) -> Path:
    """Write ``run_dir/manifest.json`` atomically and return its path.

    ``inputs``: ``{name: path}`` (relative paths are taken relative to ``run_dir``)
    or ``{name: record dict}`` for an input that is not a file; ``prompt`` is stored
    as ``inputs.prompt.text``, and the light ``config.render`` names as
    ``inputs.light`` (:func:`light_record`). ``outputs``: ``{name: path}``.
    ``config``: the resolved config as a dict; ``preset``/``seed`` default to its
    ``preset``/``seed``. ``stages``: ``{stage: {"status": "completed" | "cached" |
    "failed" | "ok", "seconds": float, ...}}`` (anything JSON-able is kept); the
    manifest's ``status`` is ``"failed"`` when a stage failed, else ``"ok"``.
    ``metrics``: free-form numbers (FID, PSNR, ...).
    """
    run_dir = Path(run_dir)
    recorded = {k: _input_record(k, v, run_dir) for k, v in inputs.items()}
    if prompt is not None:
        recorded["prompt"] = {"text": str(prompt)}
    render = config.get("render") if isinstance(config, dict) else None
    if isinstance(render, dict) and "envmap" in render:
        recorded["light"] = light_record(render["envmap"], render.get("envmap_scale", 1.0), run_dir)
    failed = any(isinstance(s, dict) and s.get("status") == "failed" for s in stages.values())
    doc = {
        "schema": SCHEMA,
        "created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "status": "failed" if failed else "ok",
        "castex_version": __version__,
        "preset": preset if preset is not None else config.get("preset"),
        "seed": seed if seed is not None else config.get("seed"),
        "platform": {"python": sys.version.split()[0], "system": platform.system(),
                     "release": platform.release(), "machine": platform.machine()},
        "libraries": library_versions(),
        "inputs": recorded,
        "config": config,
        "stages": stages,
        "timing": timing(stages),
        "outputs": {k: file_record(v, run_dir) for k, v in outputs.items()},
        "metrics": metrics,
    }
    return write_json_atomic(run_dir / MANIFEST_NAME, doc)


def mark_status(run_dir: Path, status: str, **fields: Any) -> Path:
    """Set ``status`` (and ``fields``) in ``run_dir/manifest.json``, written with just the schema if absent
    (a run stopped before it had one)."""
    path = Path(run_dir) / MANIFEST_NAME
    try:
        doc = read_json(path) if path.is_file() else {"schema": SCHEMA}
    except (OSError, ValueError):
        doc = {"schema": SCHEMA}
    doc.update(status=status, **fields)
    return write_json_atomic(path, doc)


def mark_interrupted(out: str | Path, exc: BaseException) -> None:
    """Set ``"status": "interrupted"`` in ``out/manifest.json`` (written if the run had none yet)."""
    mark_status(Path(out), "interrupted", interrupted=one_line(exc).removeprefix("error: ") if str(exc)
                else type(exc).__name__)  # the one line the CLI prints, without "error: "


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
