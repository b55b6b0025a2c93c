"""``castex export SOURCE -o DIR``: re-export an asset from saved maps.

SOURCE is either

- a **run folder**: its ``mesh/uv.npz`` and the newest finished maps,
  ``stage_2/maps.pt`` else ``stage_1/maps.pt``; the export settings start from
  the run's ``config.yaml`` and the GLB metadata (prompt, seed, ...) from the
  run's previous export (``export.json``, else ``asset.glb``'s ``asset.extras``);
- a **maps file** (``maps.pt`` or an optimizer checkpoint ``step_*.safetensors``): the
  UV mesh is ``--mesh`` if given, else the ``mesh/uv.npz`` of the run folder the
  file sits in (found by walking up from it: ``RUN/stage_1/maps.pt``,
  ``RUN/stage_2/checkpoints/step_000500.safetensors``).

DIR receives what the export stage writes plus ``manifest.json`` and
``report.html`` (the same page a run has).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ..config import ExportConfig, config_from_yaml
from ..errors import ConfigError, InputError
from ..io import read_json
from ..io import read_glb_json
from .manifest import read_manifest, write_manifest
from .. import plugins

MAPS_IN_RUN = ("stage_2/maps.pt", "stage_1/maps.pt")
UV_MESH_IN_RUN = "mesh/uv.npz"


def resolve_source(source: Path, mesh: Path | None = None) -> tuple[Path, Path, Path | None]:
    """→ (uv_mesh, maps, run_dir or None) for a run folder or a maps/checkpoint file."""
    source = Path(source)
    if source.is_dir():
        maps = next((source / m for m in MAPS_IN_RUN if (source / m).is_file()), None)
        if maps is None:
            raise InputError("the run folder holds no finished maps (stage_2/maps.pt or stage_1/maps.pt)",
                             path=source, hint="finish stage 1 first, or pass a checkpoint file (…/checkpoints/step_*.safetensors)")
        uv = Path(mesh) if mesh is not None else source / UV_MESH_IN_RUN
        if not uv.is_file():
            raise InputError("UV mesh not found", path=uv, hint="the unwrap stage writes mesh/uv.npz; or pass --mesh")
        return uv, maps, source
    if not source.is_file():
        raise InputError("no such run folder or maps file", path=source)
    if source.suffix not in (".pt", ".safetensors", ".json"):
        raise InputError("not a maps file: expected a run folder, a maps.pt or a checkpoint step_*.safetensors",
                         path=source)
    if mesh is not None:
        if not Path(mesh).is_file():
            raise InputError("UV mesh not found", path=mesh)
        return Path(mesh), source, None
    for parent in list(source.resolve().parents)[:4]:
        if (parent / UV_MESH_IN_RUN).is_file():
            return parent / UV_MESH_IN_RUN, source, parent
    raise InputError("cannot find the UV mesh for this maps file", path=source,
                     hint="pass --mesh RUN/mesh/uv.npz (the unwrap stage's output the maps were trained on)")


def run_export_config(run_dir: Path | None) -> ExportConfig:
    """The run's export section (from its ``config.yaml``), else the defaults."""
    if run_dir is not None and (run_dir / "config.yaml").is_file():
        return config_from_yaml(run_dir / "config.yaml").export
    return ExportConfig()


def run_metadata(run_dir: Path | None) -> dict[str, Any]:
    """GLB metadata of the run's last export (prompt, seed, ...), or {}."""
    if run_dir is None:
        return {}
    report = run_dir / "export.json"
    if report.is_file():
        try:
            meta = read_json(report).get("metadata") or {}
            if meta:
                return dict(meta)
        except (OSError, ValueError):
            pass
    glb = run_dir / "asset.glb"
    if glb.is_file():
        try:
            return dict(read_glb_json(glb).get("asset", {}).get("extras") or {})
        except (OSError, ValueError):
            pass
    return {}


def _source_light(run_dir: Path | None) -> dict[str, Any]:
    """The source run's recorded training light (``inputs.light`` of its manifest), as a manifest input."""
    try:
        light = ((read_manifest(run_dir) or {}).get("inputs") or {}).get("light") if run_dir is not None else None
    except (OSError, ValueError):
        light = None
    return {"light": light} if isinstance(light, dict) else {}


def parse_formats(text: str) -> list[str]:
    """``"glb,obj"`` → ``["glb", "obj"]`` (validated against the installed exporters)."""
    names = [f.strip().lower() for f in text.split(",") if f.strip()]
    known = plugins.names("exporter")
    bad = [n for n in names if n not in known]
    if not names or bad:
        raise ConfigError(f"unknown export format(s): {', '.join(bad) or '(none given)'}",
                          hint=f"choose from {', '.join(known)}, comma-separated")
    return names


def reexport(source: Path, out: Path, *, formats: list[str] | None = None, mesh: Path | None = None,
             overrides: dict[str, Any] | None = None, report: bool = True,
             asset_id: str | None = None) -> dict[str, Path]:
    """Export ``source`` (run folder or maps file) into ``out``; → ``{name: path}`` incl. manifest/report.

    ``asset_id`` names the files and datablocks; None keeps the run's (its last export's id).
    """
    uv_mesh, maps, run_dir = resolve_source(Path(source), mesh)
    base = run_export_config(run_dir).model_dump()
    if formats is not None:
        base["formats"] = formats
    base.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        cfg = ExportConfig.model_validate(base)
    except Exception as exc:  # pydantic ValidationError: say which option
        raise ConfigError(f"invalid export option: {exc}") from exc
    metadata = run_metadata(run_dir)
    metadata["reexported_from"] = str(Path(source).resolve())
    # the names stay the run's: the id its last export used (export.json), else the mesh file's stem (export.run)
    asset_id = asset_id or metadata.pop("asset_id", None)
    from ..stages import export as export_stage  # lazy: imports torch (the export stage); the source and options are checked first
    from .report import write_report  # lazy: imports torch (the export stage); the source and options are checked first

    out = Path(out)
    started = time.perf_counter()
    outputs = export_stage.run(uv_mesh, maps, cfg, out, metadata=metadata, asset_id=asset_id)
    seconds = round(time.perf_counter() - started, 3)
    outputs = dict(outputs)
    outputs["manifest"] = write_manifest(
        out, inputs={"uv_mesh": uv_mesh, "maps": maps, **_source_light(run_dir)}, config={"export": cfg.model_dump(mode="json")},
        stages={"export": {"status": "ok", "seconds": seconds}},
        outputs={k: v for k, v in outputs.items() if Path(v).is_file()},
        prompt=metadata.get("prompt"), preset=metadata.get("preset"), seed=metadata.get("seed"))
    if report:
        outputs["report_html"] = write_report(out)
    return outputs
