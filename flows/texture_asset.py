"""Flows for one asset, built from the stage declarations (castex.stages.dag):
``texture_asset`` and ``refine_texture`` are ``dag.PIPELINES`` run in order.

    load ─► preprocess ─► unwrap ─┬─► stage_1 ─► stage_2 ─► export ─► evaluate
    encode_prompt ────────────────┤
    prepare_light ────────────────┘   (refine: import_diffuse or import_asset replaces stage_1)

Every node runs through the one task :func:`castex_flows.tasks.run_stage` (cached by
its key). The flow records, per stage, whether it ran or came from the cache
and how long it took, writes ``manifest.json`` and ``report.html``, and
publishes Prefect artifacts. Runs are named ``<asset id> · <prompt>``, stage
runs ``<stage> · <asset id>``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from prefect import flow
from prefect.artifacts import create_progress_artifact, update_progress_artifact

from castex.config import CastexConfig, load_config
from castex.errors import CastexError, InputError
from castex.io import write_text_atomic
from castex.stages import dag

from castex_flows import runs, tasks

log = logging.getLogger("castex.flows")


class StageRecorder:
    """Runs nodes through the stage task and records status/timing/key per stage."""

    def __init__(self, out_dir: Path, resume: bool, total: int, asset_id: str):
        self.out_dir = out_dir
        self.resume = resume
        self.asset_id = asset_id
        self.stages: dict[str, dict[str, Any]] = {}
        self.total = total
        self.progress_id = create_progress_artifact(progress=0.0, description=f"castex: {out_dir.name}")

    def run(self, node: dag.Node, inputs: dict[str, str], config: dict, params: dict) -> dict[str, str]:
        name = node.stage.name
        started = time.perf_counter()
        state = tasks.run_stage.with_options(name=name)(
            stage=name, asset_id=self.asset_id, static_key=node.key, sources=node.sources, inputs=inputs,
            config=config, out_dir=str(self.out_dir), params=params, resume=self.resume, return_state=True)
        seconds = round(time.perf_counter() - started, 3)
        try:
            result = state.result()  # raises the stage's exception
        except Exception as exc:
            self.stages[name] = {"status": "failed", "seconds": seconds, "state": state.name, "error": str(exc)}
            raise
        self.stages[name] = {"status": "cached" if state.name == "Cached" else "completed", "seconds": seconds,
                             "state": state.name, "key": result["key"], "outputs": result["outputs"],
                             **runs.stage_provenance(result["outputs"])}
        if self.progress_id is not None:
            update_progress_artifact(self.progress_id, progress=100.0 * len(self.stages) / self.total)
        return result["outputs"]


def run_pipeline(pipeline: str, cfg: CastexConfig, out_dir: Path, run_files: dict[str, Path], prompt: str,
                 resume: bool, asset_id: str, export_id: str | None = None) -> tuple[StageRecorder, dict[str, str]]:
    """Run ``dag.PIPELINES[pipeline]`` for ``cfg``; → (recorder, the export's and evaluate's outputs).

    ``export_id`` names the exported datablocks and files (castex/names.py): the
    batch manifest's id, else the mesh file's stem (default: ``asset_id``).
    """
    params = {"prompt": prompt, "asset_id": export_id or asset_id}
    nodes = dag.plan(pipeline, cfg, params, run_files)
    rec = StageRecorder(out_dir, resume, len(nodes), asset_id)
    config = cfg.model_dump(mode="json")
    produced: dict[str, dict[str, str]] = {}
    try:
        for node in nodes:
            inputs = {}
            for role, src in node.sources.items():
                stage, _, output = src.partition(".")
                path = run_files.get(output) if stage == "run" else produced[stage].get(output)
                if path is None:
                    raise CastexError(f"stage {node.stage.name} needs {src}, which stage {stage} did not write",
                                      hint="for evaluate, keep glb in export.formats")
                inputs[role] = str(path)
            produced[node.stage.name] = rec.run(node, inputs, config, params)
    except Exception as exc:
        _write_failed_run(out_dir, rec, cfg, run_files, prompt, exc)
        raise
    outputs = {**produced.get("export", {}), **produced.get("evaluate", {})}
    return rec, outputs


def _write_failed_run(out_dir: Path, rec: StageRecorder, cfg: CastexConfig, inputs: dict[str, Path], prompt: str,
                      exc: Exception) -> None:
    """A failed run still says what ran, what was cached and which stage failed with what error (manifest and
    report: what the stages before the failure left is worth looking at). A run stopped by a signal gets
    only the manifest: it must stop within seconds, and the rerun that resumes it writes the report."""
    from castex.errors import Interrupted
    from castex.export.manifest import write_manifest
    from castex.export.report import write_report

    write_manifest(out_dir, inputs={k: v for k, v in inputs.items() if Path(v).is_file()},
                   config=cfg.model_dump(mode="json"), stages=rec.stages, outputs={}, metrics=None, prompt=prompt)
    try:
        if not isinstance(exc, Interrupted):
            write_report(out_dir)
    except Exception as report_exc:  # the stage's error is the one to raise; say why there is no report
        log.warning("%s: report.html not written after the failure (%s: %s)", out_dir, type(report_exc).__name__,
                    report_exc)
    runs.publish_asset_summary(rec.asset_id, out_dir, rec.stages, "failed", str(exc))


def _finish(out_dir: Path, rec: StageRecorder, cfg: CastexConfig, inputs: dict[str, Path], outputs: dict[str, str],
            metrics: dict | None, prompt: str) -> None:
    from castex.export.manifest import write_manifest
    from castex.export.report import write_report

    write_manifest(out_dir, inputs=inputs, config=cfg.model_dump(mode="json"), stages=rec.stages,
                   outputs={k: Path(v) for k, v in outputs.items() if v and Path(v).is_file()}, metrics=metrics,
                   prompt=prompt)
    write_report(out_dir)
    runs.publish_asset_summary(rec.asset_id, out_dir, rec.stages)


def resolve_config(config: dict | None, preset: str, overrides: list[str] | None) -> dict:
    """A resolved config dict (CLI) wins; deployments pass a preset name and overrides instead."""
    if config is not None:
        return CastexConfig.model_validate(config).model_dump(mode="json")
    return load_config(preset, list(overrides or [])).model_dump(mode="json")


def _prepare(mesh: str, out: str, config: dict) -> tuple[Path, Path, CastexConfig]:
    mesh_path = Path(mesh).resolve()
    if not mesh_path.is_file():
        raise InputError("mesh file not found", path=mesh_path, hint="check the path")
    out_dir = Path(out).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = CastexConfig.model_validate(config)
    write_text_atomic(out_dir / "config.yaml", cfg.to_yaml())
    return mesh_path, out_dir, cfg


@flow(name="texture_asset", flow_run_name=runs.asset_flow_run_name, log_prints=True, persist_result=False,
      result_serializer="json")
def texture_asset(mesh: str, prompt: str, out: str, config: dict | None = None, resume: bool = True,
                  preset: str = "paper", overrides: list[str] | None = None, asset_id: str | None = None) -> dict:
    """Texture one mesh from a prompt; returns per-stage status and the output files."""
    config = resolve_config(config, preset, overrides)
    mesh_path, out_dir, cfg = _prepare(mesh, out, config)
    if not prompt.strip():
        raise InputError("the prompt is empty", hint='give a description, e.g. "a wooden chair"')
    if not (cfg.stage_1.enabled or cfg.stage_2.enabled):
        raise CastexError("both stage_1 and stage_2 are disabled: nothing to optimize")
    run_files = {"mesh": mesh_path}
    rec, outputs = run_pipeline("texture_asset", cfg, out_dir, run_files, prompt, resume,
                                asset_id or out_dir.name, export_id=asset_id or mesh_path.stem)
    _finish(out_dir, rec, cfg, run_files, outputs, None, prompt)
    return {"out": str(out_dir), "stages": rec.stages, "outputs": outputs}


@flow(name="refine_texture", flow_run_name=runs.asset_flow_run_name, log_prints=True, persist_result=False,
      result_serializer="json")
def refine_texture(mesh: str, prompt: str, diffuse: str | None, out: str, config: dict | None = None,
                   resume: bool = True, preset: str = "paper", overrides: list[str] | None = None,
                   asset_id: str | None = None) -> dict:
    """Stage II on the mesh's own UVs (paper Table 3), from an external diffuse map (pipeline
    ``refine_texture``) or, with ``diffuse`` None, from the asset's own maps (``refine_asset``)."""
    config = resolve_config(config, preset, list(overrides or []) + ["unwrap.mode=keep"])
    if diffuse is not None and not Path(diffuse).is_file():
        raise InputError("diffuse map not found", path=diffuse, hint="pass --diffuse with an existing image")
    mesh_path, out_dir, cfg = _prepare(mesh, out, config)
    if cfg.unwrap.mode != "keep":
        raise CastexError("refine needs the mesh's own UVs (its textures are laid out on them)",
                          hint="set unwrap.mode=keep (the `castex refine` command does)")
    run_files = {"mesh": mesh_path}
    if diffuse is not None:
        run_files["diffuse"] = Path(diffuse).resolve()
    rec, outputs = run_pipeline("refine_texture" if diffuse is not None else "refine_asset", cfg, out_dir, run_files,
                                prompt, resume, asset_id or out_dir.name, export_id=asset_id or mesh_path.stem)
    _finish(out_dir, rec, cfg, run_files, outputs, None, prompt)
    return {"out": str(out_dir), "stages": rec.stages, "outputs": outputs}
