"""Flows for one asset, built from the stage declarations (castex.stages.dag):
``texture_asset`` and ``refine_texture`` run a ``dag.PIPELINES`` entry as a task graph.

    load ─► preprocess ─► unwrap ─┬─► stage_1 ─► stage_2 ─► export ─► evaluate
    encode_prompt ────────────────┤
    prepare_light ────────────────┘   (refine: import_diffuse or import_asset replaces stage_1)

Every node is submitted at once as its own task (:func:`castex_flows.tasks.stage_task`,
cached by its key) with the futures of the nodes it reads, so the UI's graph is
the DAG's and independent nodes run concurrently. Nothing here names a stage: a
stage declared in the DAG needs no edit in this file.

The flow's parameters are the user's inputs (mesh path, prompt, preset name,
overrides, asset id): small, and rerunnable from the UI. A run first does the
CLI's pre-flight checks (castex.validate: a refused run is a Failed flow run with
that one-line message, before any stage), then publishes the resolved config as an
artifact, tags itself (asset, preset, pipeline, device), records per stage whether
it ran or came from the cache and how long it took, writes ``manifest.json`` and
``report.html``, and publishes the asset's summary artifact. Runs are named
``<asset id> · <prompt>``, stage runs ``<stage> · <asset id>``.

A SIGTERM (a Prefect cancel through the worker, a preempted machine) or SIGINT
stops the optimization at its next step boundary with a checkpoint; the manifest
then says ``cancelled`` and the flow run is Cancelled; a rerun resumes.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from prefect import flow, tags
from prefect.artifacts import create_progress_artifact, update_progress_artifact
from prefect.futures import as_completed
from prefect.states import Cancelled, Failed

from castex.config import CastexConfig, load_config
from castex.errors import CastexError, Interrupted, StageError, StageTimeout, one_line
from castex.io import write_text_atomic
from castex.stages import dag

from castex_flows import runs, tasks
from castex.export.manifest import mark_status, write_manifest
from castex.export.report import write_report
from castex.config import check_device
from castex.validate import validate_refine_job, validate_texture_job
from castex.interrupt import handling_signals

log = logging.getLogger("castex.flows")


class StageRecorder:
    """Per-stage status/timing/key of one run, and its progress artifact."""

    def __init__(self, out_dir: Path, total: int, asset_id: str):
        self.out_dir = out_dir
        self.asset_id = asset_id
        self.stages: dict[str, dict[str, Any]] = {}
        self.total = total
        self.progress_id = create_progress_artifact(progress=0.0, description=f"castex: {out_dir.name}")

    def finished(self, name: str, state: Any, result: dict) -> None:
        self.stages[name] = {"status": "cached" if state.name == "Cached" else "completed",
                             "seconds": result.get("seconds", 0.0), "cost_seconds": result.get("cost_seconds"),
                             "state": state.name, "key": result["key"],
                             "outputs": result["outputs"], **runs.stage_provenance(result["outputs"])}
        if self.progress_id is not None:
            update_progress_artifact(self.progress_id, progress=100.0 * len(self.stages) / self.total)

    def failed(self, name: str, state: Any, seconds: float, exc: BaseException) -> None:
        self.stages[name] = {"status": "failed", "seconds": seconds, "cost_seconds": seconds, "state": state.name,
                             "error": str(exc)}


def run_pipeline(pipeline: str, cfg: CastexConfig, out_dir: Path, run_files: dict[str, Path], prompt: str,
                 resume: bool, asset_id: str, export_id: str | None = None) -> tuple[StageRecorder, dict[str, str]]:
    """Run ``dag.PIPELINES[pipeline]`` for ``cfg`` as a task graph; → (recorder, the export's and evaluate's outputs).

    ``export_id`` names the exported datablocks and files (castex/names.py): the
    batch manifest's id, else the mesh file's stem (default: ``asset_id``).
    """
    params = {"prompt": prompt, "asset_id": export_id or asset_id}
    nodes = dag.plan(pipeline, cfg, params, run_files)
    rec = StageRecorder(out_dir, len(nodes), asset_id)
    config = cfg.model_dump(mode="json")
    files = {name: str(path) for name, path in run_files.items()}
    futures: dict[str, Any] = {}
    started = time.perf_counter()
    with tags(*run_tags(pipeline, cfg, asset_id)):
        for node in nodes:  # in pipeline order: a node's upstream futures exist when it is submitted
            name = node.stage.name
            upstream = sorted({s.split(".")[0] for s in node.sources.values() if not s.startswith("run.")})
            futures[name] = tasks.stage_task(name, asset_id, cfg).submit(
                stage=name, asset_id=asset_id, static_key=node.key, sources=node.sources,
                upstream={u: futures[u] for u in upstream}, run_files=files, config=config, out_dir=str(out_dir),
                params=params, resume=resume)
    errors: dict[str, BaseException] = {}
    names = {future.task_run_id: name for name, future in futures.items()}
    timeouts = cfg.orchestration.stage_timeout_s
    try:
        _collect(futures, names, rec, errors, started, timeouts)
    except KeyboardInterrupt:
        # castex.interrupt's grace timer woke this (main) thread; the stages run in worker threads and
        # stop at their next step boundary (the stop flag stays set until this flow returns), so wait
        # for them: the process must not exit while a stage thread still writes. A second signal ends it.
        _collect(futures, names, rec, errors, started, timeouts)
    rec.stages = {name: rec.stages[name] for name in futures if name in rec.stages}  # pipeline order, not finish order
    if errors:
        exc = errors[next(n for n in futures if n in errors)]  # the first failed node in pipeline order
        _write_failed_run(out_dir, rec, cfg, run_files, prompt, exc)
        raise exc
    outputs = {**rec.stages.get("export", {}).get("outputs", {}), **rec.stages.get("evaluate", {}).get("outputs", {})}
    if "qa" in rec.stages:  # the qa stage's report under its own name (both others call theirs "report")
        outputs["qa"] = rec.stages["qa"]["outputs"]["report"]
    return rec, outputs


def _collect(futures: dict[str, Any], names: dict[Any, str], rec: StageRecorder, errors: dict[str, BaseException],
             started: float, timeouts: dict[str, float] | None = None) -> None:
    """Record each node as it finishes (its result, or its exception in ``errors``)."""
    for future in as_completed(list(futures.values())):
        name, state = names[future.task_run_id], future.state
        if state.is_completed():
            rec.finished(name, state, future.result())
        elif state.is_failed() or state.is_crashed() or state.is_cancelled():
            try:
                future.result()
                raise CastexError(f"stage {name} ended {state.name}")
            except BaseException as exc:  # noqa: BLE001 - the stage's own exception, re-raised below
                if state.name == "TimedOut" and name in (timeouts or {}) and not isinstance(exc, StageTimeout):
                    # Prefect's own timeout (a stage without step boundaries): its message names no setting
                    exc = timed_out(name, timeouts[name])
                rec.failed(name, state, round(time.perf_counter() - started, 3), exc)
                errors[name] = exc


def timed_out(stage: str, limit_s: float) -> StageError:
    """The one line of a stage Prefect stopped at its ``timeout_seconds`` (Prefect says only "timed out").

    The stage's finished-markers (its report, record and outputs) are written only when it returns, so
    nothing of it looks finished; its periodic checkpoints (``checkpoint_every``) are kept for the rerun."""
    return StageError(f"stage {stage} ran past its timeout of {limit_s:g} s; raise it and run again "
                      f"(the stage resumes from its last checkpoint)", setting=f"orchestration.stage_timeout_s.{stage}")
        # else: not run because an upstream node failed (Prefect's NotReady); the manifest leaves it out


def run_tags(pipeline: str, cfg: CastexConfig, asset_id: str) -> list[str]:
    """Tags of an asset's flow and task runs: asset id, preset, pipeline, device (filterable in the UI)."""
    return [f"asset:{asset_id}", f"preset:{cfg.preset}", f"pipeline:{pipeline}", f"device:{run_device(cfg)}"]


def run_device(cfg: CastexConfig) -> str:
    device = str(cfg.render.device)
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def tag_flow_run(extra: list[str]) -> None:
    """Add ``extra`` to this flow run's tags (a deployment's or a user's flow run as much as the CLI's)."""
    from prefect.client.orchestration import get_client
    from prefect.runtime import flow_run

    if not flow_run.id:
        return
    with get_client(sync_client=True) as client:
        current = client.read_flow_run(flow_run.id).tags or []
        client.update_flow_run(flow_run.id, tags=sorted(set(current) | set(extra)))


def _write_failed_run(out_dir: Path, rec: StageRecorder, cfg: CastexConfig, inputs: dict[str, Path], prompt: str,
                      exc: BaseException) -> None:
    """A failed run still says what ran, what was cached and which stage failed with what error (manifest and
    report: what the stages before the failure left is worth looking at). A run stopped by a signal gets
    only the manifest (status ``cancelled``): it must stop within seconds, and the rerun that resumes it
    writes the report."""
    write_manifest(out_dir, inputs={k: v for k, v in inputs.items() if Path(v).is_file()},
                   config=cfg.model_dump(mode="json"), stages=rec.stages, outputs={}, metrics=None, prompt=prompt)
    stopped = isinstance(exc, (Interrupted, KeyboardInterrupt))
    if stopped:
        # the one line (what stopped where, checkpoint; what to do), as the CLI prints it, without "error: "
        mark_status(out_dir, "cancelled", interrupted=one_line(exc).removeprefix("error: ") if str(exc)
                    else type(exc).__name__)
    try:
        if not stopped:
            write_report(out_dir)
    except Exception as report_exc:  # the stage's error is the one to raise; say why there is no report
        log.warning("%s: report.html not written after the failure (%s: %s)", out_dir, type(report_exc).__name__,
                    report_exc)
    runs.publish_asset_summary(rec.asset_id, out_dir, rec.stages, "cancelled" if stopped else "failed", str(exc))


def _finish(out_dir: Path, rec: StageRecorder, cfg: CastexConfig, inputs: dict[str, Path], outputs: dict[str, str],
            metrics: dict | None, prompt: str) -> None:
    write_manifest(out_dir, inputs=inputs, config=cfg.model_dump(mode="json"), stages=rec.stages,
                   outputs={k: Path(v) for k, v in outputs.items() if v and Path(v).is_file()}, metrics=metrics,
                   prompt=prompt)
    write_report(out_dir)
    runs.publish_asset_summary(rec.asset_id, out_dir, rec.stages)


def preflight(mesh: str, prompt: str, out: str, preset: str, overrides: list[str] | None,
              diffuse: str | None = None, refine: bool = False) -> tuple[CastexConfig, str]:
    """The CLI's checks, in the flow itself (deployments, a user's own flow): config, device, prompt,
    output folder, mesh (castex.validate) → (config, cleaned prompt); raises the one-line CastexError."""
    cfg = load_config(preset, list(overrides or []))
    check_device(cfg)
    if not refine and not (cfg.stage_1.enabled or cfg.stage_2.enabled):
        raise CastexError("both stage_1 and stage_2 are disabled: nothing to optimize",
                          hint="enable one of them (--set stage_1.enabled=true)")
    if refine:
        return cfg, validate_refine_job(mesh, prompt, diffuse, out, cfg)
    return cfg, validate_texture_job(mesh, prompt, out, cfg)


def _asset(pipeline: str, mesh: str, prompt: str, out: str, preset: str, overrides: list[str] | None, resume: bool,
           asset_id: str | None, diffuse: str | None = None, refine: bool = False) -> Any:
    """The body of both asset flows (see the module docstring)."""
    runs.ensure_castex_logs()
    out_dir = Path(out).resolve()
    name = asset_id or out_dir.name
    try:
        cfg, prompt = preflight(mesh, prompt, out, preset, overrides, diffuse, refine)
    except CastexError as exc:  # refused before any work: a Failed run whose message is the one line
        log.error("%s", exc)
        runs.publish_asset_summary(name, out_dir, {}, "failed", str(exc))
        return Failed(message=str(exc), data=exc)
    mesh_path = Path(mesh).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_dir / "config.yaml", cfg.to_yaml())
    runs.publish_config(name, cfg)
    tag_flow_run(run_tags(pipeline, cfg, name))
    run_files = {"mesh": mesh_path}
    if diffuse is not None:
        run_files["diffuse"] = Path(diffuse).resolve()
    try:
        with handling_signals():  # main thread only (a flow run by a worker or the CLI); a no-op elsewhere
            rec, outputs = run_pipeline(pipeline, cfg, out_dir, run_files, prompt, resume, name,
                                        export_id=asset_id or mesh_path.stem)
    except (Interrupted, KeyboardInterrupt) as exc:
        return Cancelled(message=f"{name}: {exc}; the checkpoint is kept, run again to resume", data=exc)
    _finish(out_dir, rec, cfg, run_files, outputs, None, prompt)
    return {"out": str(out_dir), "stages": rec.stages, "outputs": outputs}


@flow(name="texture_asset", flow_run_name=runs.asset_flow_run_name, log_prints=True, persist_result=False,
      result_serializer="json")
def texture_asset(mesh: str, prompt: str, out: str, preset: str = "paper", overrides: list[str] | None = None,
                  resume: bool = True, asset_id: str | None = None) -> dict:
    """Texture one mesh from a prompt; returns per-stage status and the output files.

    ``preset``: a preset name or a YAML file; ``overrides``: ``["stage_1.steps=200", …]``."""
    return _asset("texture_asset", mesh, prompt, out, preset, overrides, resume, asset_id)


@flow(name="refine_texture", flow_run_name=runs.asset_flow_run_name, log_prints=True, persist_result=False,
      result_serializer="json")
def refine_texture(mesh: str, prompt: str, diffuse: str | None, out: str, preset: str = "paper",
                   overrides: list[str] | None = None, resume: bool = True, asset_id: str | None = None) -> dict:
    """Stage II on the mesh's own UVs (paper Table 3), from an external diffuse map (pipeline
    ``refine_texture``) or, with ``diffuse`` None, from the asset's own maps (``refine_asset``)."""
    return _asset("refine_texture" if diffuse is not None else "refine_asset", mesh, prompt, out, preset,
                  list(overrides or []) + ["unwrap.mode=keep"], resume, asset_id, diffuse, refine=True)
