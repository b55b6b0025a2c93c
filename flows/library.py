"""``texture_library``: texture every asset of a manifest with bounded concurrency.

A manifest is CSV, JSON or YAML; each asset has ``mesh`` (relative paths are
relative to the manifest), ``prompt``, optional ``id`` (the output sub-folder;
default: the mesh file's stem) and optional ``overrides`` (``{"stage_1.steps":
200}`` or a list of ``"key=value"``; in CSV a column ``overrides`` holding
``key=value`` pairs separated by ``;``). One failing asset never fails the
others: every finished asset keeps its outputs, ``library.json`` and ``index.html``
are written, a table artifact lists every asset — and then the flow run ends
*Failed* ("2 of 40 assets failed: …") when any asset failed, so Prefect
automations on failure fire.

Runners: threads (one process), or Dask — a local cluster with one worker
process per GPU, each pinned to its GPU with ``CUDA_VISIBLE_DEVICES`` (plain
worker processes on a CPU-only machine), or an existing cluster by scheduler
address. A worker keeps its guidance models loaded between assets
(:mod:`castex.guidance.resident`). What a cluster needs: docs/prefect.md.
"""

from __future__ import annotations

import logging
import os
import time
import traceback
from pathlib import Path
from typing import Any

import pymeshlab  # noqa: F401  (see below)
from prefect import flow, task
from prefect.artifacts import create_table_artifact
from prefect.states import Failed

from castex import manifest as castex_manifest
from castex.config import load_config
from castex import interrupt, review
from castex.errors import CastexError, Interrupted, ReportedElsewhere
from castex.export.manifest import mark_status, timing
from castex.export.manifest import read_manifest as read_run_manifest
from castex.io import read_json, write_json_atomic
from castex.log import progress_bar
from castex.qa import FLAGS as QA_FLAGS, read_flags

from castex_flows import runs
from castex_flows import texture_asset as texture_asset_flows
from castex.export.report import write_library_index

# pymeshlab on the main thread before any worker thread exists: see castex_flows.tasks.


def read_manifest(path: str | Path, allow_outside: bool = False) -> list[dict[str, Any]]:
    """Assets of a manifest, validated (castex.manifest: containment, safe unique ids, no CLI-only overrides)."""
    return castex_manifest.read_manifest(path, allow_outside=allow_outside)


def _asset_task_name() -> str:
    from prefect.runtime import task_run

    asset = (task_run.parameters or {}).get("asset") or {}
    return f"asset · {asset.get('id', '?')}"


class AssetFailed(ReportedElsewhere):
    """An asset's subflow did not complete: the task run fails (a red row, as its subflow) and carries its row."""

    def __init__(self, row: dict):
        super().__init__(f"{row['id']}: {(row['error'] or row['status']).strip().splitlines()[0][:300]}")
        self.row = row

    def __reduce__(self):  # pickled by the Dask runner
        return AssetFailed, (self.row,)


class LibraryFailed(ReportedElsewhere):
    """The library flow's Failed data (an exception, as Prefect expects of a failed state): the summary."""

    def __init__(self, message: str, summary: dict):
        super().__init__(message)
        self.summary = summary

    def __reduce__(self):
        return LibraryFailed, (str(self), self.summary)


@task(name="texture_one_asset", retries=0, task_run_name=_asset_task_name)
def texture_one_asset(asset: dict, preset: str, overrides: list[str], library_dir: str, resume: bool) -> dict:
    """One asset's whole pipeline (a ``texture_asset`` subflow) → its status row; raises :class:`AssetFailed`
    (carrying the row) when the subflow did not complete, so the task's state is the subflow's. The subflow
    publishes the asset's one summary artifact, failed or not."""
    runs.ensure_castex_logs()
    out = Path(library_dir) / asset["id"]
    started = time.perf_counter()
    if interrupt.requested():  # Ctrl-C came before this asset started: leave it for the rerun
        return _interrupted_row(asset, out, "not started: stopped by a signal")
    state = texture_asset_flows.texture_asset(asset["mesh"], asset["prompt"], str(out), preset, list(overrides) + asset["overrides"],
                          resume=resume, asset_id=asset["id"], return_state=True)
    status, error = "ok", ""
    if not state.is_completed():
        exc = state.result(raise_on_failure=False)
        if state.is_cancelled():
            # a Ctrl-C (castex.interrupt) stops at a safe point: interrupted, resumable; a Prefect cancel: cancelled
            status = "interrupted" if interrupt.requested() else "cancelled"
        else:
            status = "failed"
        error = str(exc) if isinstance(exc, CastexError) else (
            "".join(traceback.format_exception(exc, limit=3)) if isinstance(exc, BaseException) else state.message)
        if status == "interrupted":
            mark_status(out, "interrupted", interrupted=error or "stopped by a signal")
    report = out / "report.html"
    row = {"id": asset["id"], "mesh": asset["mesh"], "prompt": asset["prompt"], "status": status,
           "qa": read_flags(out) if status == "ok" else None,
           "seconds": round(time.perf_counter() - started, 2), "cost_seconds": result_cost(out),
           "output": str(out), "error": error or "",
           "worker": runs.worker_identity(), "report": str(report) if status == "ok" and report.is_file() else ""}
    if status != "ok":
        raise AssetFailed(row)
    return row


def result_cost(out: Path) -> float | None:
    """What the asset's result cost (its manifest's ``timing.cost_s``: a cached rerun keeps the seconds of
    the run that produced each stage, issue #26), where ``seconds`` is this run's wall time; None if unknown."""
    try:
        doc = read_run_manifest(out) or {}
        return timing(doc.get("stages") or {})["cost_s"]
    except (OSError, ValueError, AttributeError, TypeError):
        return None


def asset_row(future: Any, asset: dict, library_dir: Path) -> dict:
    """The row of a finished asset task (its result, or the row its AssetFailed carries)."""
    try:
        return future.result()
    except AssetFailed as exc:
        return exc.row
    except Exception as exc:  # the task itself crashed (a lost Dask worker): still one row
        return {"id": asset["id"], "mesh": asset["mesh"], "prompt": asset["prompt"], "status": "failed",
                "seconds": 0.0, "output": str(library_dir / asset["id"]), "error": f"{type(exc).__name__}: {exc}",
                "worker": "", "report": ""}


def _interrupted_row(asset: dict, out: Path, error: str) -> dict:
    return {"id": asset["id"], "mesh": asset["mesh"], "prompt": asset["prompt"], "status": "interrupted",
            "seconds": 0.0, "output": str(out), "error": error, "worker": runs.worker_identity(), "report": ""}


def _collect(futures: list, assets: list[dict], library_dir: Path, label: str = "batch"
             ) -> tuple[list[dict], bool]:
    """Every asset's row → (rows, interrupted). On Ctrl-C (the second SIGINT, or the 2 s grace of the first,
    raises KeyboardInterrupt here) finished assets keep their rows and the rest are ``interrupted``, so
    ``library.json``/``index.html`` still list what finished."""
    rows: list[dict] = []
    # the batch's own bar (castex.log's one style), over the per-stage bars: assets done / total, naming
    # the asset waited on (issue #26 item 8; a batch takes minutes to hours per asset)
    bar = progress_bar(len(futures), label, unit="asset")
    try:
        for f, asset in zip(futures, assets):
            bar.set_postfix_str(str(asset["id"]), refresh=True)
            rows.append(asset_row(f, asset, library_dir))
            bar.update(1)
        return rows, False
    except KeyboardInterrupt:
        for f, asset in list(zip(futures, assets))[len(rows):]:
            row = None
            try:
                if f.state.is_final():
                    row = asset_row(f, asset, library_dir)
            except BaseException:  # noqa: BLE001 - a row is what matters here
                row = None
            if row is None:
                out = library_dir / asset["id"]
                row = _interrupted_row(asset, out, "stopped by a signal; run the same command again to resume")
                mark_status(out, "interrupted", interrupted="stopped by a signal")
            rows.append(row)
        return rows, True
    finally:
        bar.close()


# --- Dask: one worker per GPU --------------------------------------------------------------

def visible_gpus() -> list[str]:
    """This machine's GPUs as ``CUDA_VISIBLE_DEVICES`` entries (ids or UUIDs); ``[]`` without CUDA."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [d.strip() for d in env.split(",") if d.strip() and d.strip() != "-1"]
    import torch

    return [str(i) for i in range(torch.cuda.device_count())] if torch.cuda.is_available() else []


def worker_envs(devices: list[str], concurrency: int = 1) -> list[dict[str, str]]:
    """The environment of each local Dask worker: one worker per GPU, each seeing exactly one.

    ``concurrency`` above the GPU count puts several workers on a GPU (round robin) — only
    when asked. Without GPUs: ``concurrency`` plain workers (no pinning).
    """
    if not devices:
        return [{} for _ in range(max(1, concurrency))]
    n = max(len(devices), concurrency)
    return [{"CUDA_VISIBLE_DEVICES": devices[i % len(devices)]} for i in range(n)]


def local_cluster(devices: list[str] | None = None, concurrency: int = 1, **scheduler_options: Any):
    """A local Dask cluster of single-threaded worker processes, each pinned to its GPU.

    dask-cuda's ``LocalCUDACluster`` does the same pinning but pulls in numba and
    NVML; distributed's own ``SpecCluster`` with a per-worker ``Nanny(env=...)``
    needs nothing more, and is the same code path on CPU.
    """
    import dask.config
    from distributed import Nanny, Scheduler, SpecCluster

    devices = visible_gpus() if devices is None else list(devices)
    workers = {
        f"castex-{i}" + (f"-gpu{env['CUDA_VISIBLE_DEVICES']}" if env else ""): {
            "cls": Nanny,
            "options": {"nthreads": 1, "env": env, "name": f"castex-{i}", "dashboard": False,
                        "memory_limit": 0},
        }
        for i, env in enumerate(worker_envs(devices, concurrency))
    }
    scheduler = {"cls": Scheduler, "options": {"dashboard": False, "host": "127.0.0.1", **scheduler_options}}
    # Each Nanny spawns its worker with distributed's ``pre-spawn-environ``, whose MALLOC_TRIM_THRESHOLD_=65536
    # fixes glibc's mmap threshold at 128 KiB: every tensor above that is a fresh mmap, page-faulted in and
    # unmapped on free. It exists to hand memory back for distributed's memory limit, which is off here
    # (memory_limit=0), so it only cost: a worker with two MINI assets spent 17 of its 53 CPU-s in the kernel
    # (the environment light's prefilter alone 5.4 user + 10.8 sys s). Unset, workers allocate as the threads runner
    # does. Two samplers feed only views this cluster has none of (dashboards off, no user client): the
    # worker's statistical profiler (every 10 ms) and every server's event-loop tick (every 20 ms: a metric,
    # and an INFO line that silence_logs hides). Idle, they cost a scheduler + nanny + worker 3.6 CPU-s a
    # minute; with the profiler off and a 1 s tick, 0.44 (measured with a 2 s system monitor too, which alone
    # changed nothing). The scheduler, the nannies and (through each nanny's
    # copy of this config) the workers read these when made, inside SpecCluster(): the setting need not
    # outlive this call.
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                          "distributed.worker.profile.enabled": False, "distributed.admin.tick.interval": "1s"}):
        return SpecCluster(workers=workers, scheduler=scheduler, silence_logs=logging.WARNING, name="castex")


def make_task_runner(runner: str, concurrency: int, address: str | None = None, devices: list[str] | None = None):
    """threads (default) or dask (a local cluster, one worker per GPU; or a scheduler ``address``)."""
    if runner == "threads":
        from prefect.task_runners import ThreadPoolTaskRunner

        return ThreadPoolTaskRunner(max_workers=concurrency)
    if runner == "dask":
        try:
            from prefect_dask import DaskTaskRunner
        except ImportError as exc:  # pragma: no cover - prefect-dask is a dependency
            raise CastexError("--runner dask needs prefect-dask", hint="pip install prefect-dask") from exc
        if address:
            return DaskTaskRunner(address=address)
        return DaskTaskRunner(cluster_class=local_cluster, cluster_kwargs={"devices": devices,
                                                                           "concurrency": concurrency})
    raise CastexError(f"unknown runner {runner!r}", hint="use threads or dask (Ray: see the README)")


# --- the flow --------------------------------------------------------------------------------

def failure_message(rows: list[dict]) -> str:
    failed = [r for r in rows if r["status"] != "ok"]
    first = "; ".join(f"{r['id']}: {(r['error'] or r['status']).strip().splitlines()[0][:160]}" for r in failed[:5])
    more = f"; … and {len(failed) - 5} more" if len(failed) > 5 else ""
    return f"{len(failed)} of {len(rows)} assets failed: {first}{more}"


def _previous_rows(library_dir: Path) -> dict[str, dict]:
    """The rows of the library's earlier ``library.json`` by id (approved rows are kept as they were)."""

    path = library_dir / "library.json"
    try:
        return {str(r["id"]): r for r in read_json(path)["assets"]} if path.is_file() else {}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _library_flow(manifest: str, out: str, preset: str = "paper", overrides: list[str] | None = None,
                  resume: bool = True, allow_outside: bool = False, rerun: str | None = None):
    runs.ensure_castex_logs()
    assets = read_manifest(manifest, allow_outside)
    library_dir = Path(out).resolve()
    library_dir.mkdir(parents=True, exist_ok=True)
    # review decisions (castex/review.py): earlier reruns' prompt/seed apply; --rerun rejected changes the
    # rejected rows and leaves the approved ones untouched (their earlier row is kept)
    assets, rerun_ids, untouched = review.apply_decisions(
        assets, review.read_decisions(manifest), rerun,
        lambda a: load_config(preset, list(overrides or []) + a["overrides"]).seed)
    previous = _previous_rows(library_dir)
    futures = {a["id"]: texture_one_asset.submit(a, preset, list(overrides or []), str(library_dir), resume)
               for a in assets if a["id"] not in untouched or a["id"] not in previous}
    submitted = [a for a in assets if a["id"] in futures]
    fresh, stopped = _collect([futures[a["id"]] for a in submitted], submitted, library_dir,
                              f"batch {Path(manifest).name}")
    by_id = {a["id"]: row for a, row in zip(submitted, fresh)}
    rows = [by_id[a["id"]] if a["id"] in by_id else previous[a["id"]] for a in assets]
    if stopped:
        write_json_atomic(library_dir / "library.json", {"manifest": str(Path(manifest).resolve()), "assets": rows})
        write_library_index(library_dir, rows, review.read_decisions(manifest))
        raise Interrupted("stopped by a signal", path=library_dir, hint="run the same command again to resume")
    if rerun_ids:
        review.mark_rerun(manifest, assets, rerun_ids)
    create_table_artifact(
        key=runs.artifact_key(Path(manifest).stem, "library"),
        table=[{"id": r["id"], "status": r["status"], "seconds": r["seconds"], "cost_seconds": r.get("cost_seconds"),
                "worker": r["worker"],
                "report": r["report"],  # a path on the worker's machine: a file:// link opens nothing in a remote UI
                **{f"qa_{k}": (r.get("qa") or {}).get(k, "") for k in ("overall", *QA_FLAGS)},
                "error": (r["error"] or "").strip().splitlines()[0][:200] if r["error"] else ""} for r in rows],
        description=f"castex library {Path(manifest).name}: {sum(r['status'] == 'ok' for r in rows)} of {len(rows)} ok")
    write_json_atomic(library_dir / "library.json", {"manifest": str(Path(manifest).resolve()), "assets": rows})
    write_library_index(library_dir, rows, review.read_decisions(manifest))
    summary = {"out": str(library_dir), "assets": rows,
               "failed": sum(r["status"] != "ok" for r in rows), "ok": sum(r["status"] == "ok" for r in rows)}
    if summary["failed"]:
        # everything is written; now say the truth to Prefect (automations on Failed fire)
        message = failure_message(rows)
        return Failed(message=message, data=LibraryFailed(message, summary))
    return summary


LIBRARY_FLOW = dict(name="texture_library", log_prints=True, flow_run_name=runs.library_flow_run_name,
                    persist_result=False)


def texture_library(manifest: str, out: str, preset: str = "paper", overrides: list[str] | None = None,
                    concurrency: int = 1, runner: str = "threads", address: str | None = None,
                    resume: bool = True, devices: list[str] | None = None, allow_outside: bool = False,
                    rerun: str | None = None) -> dict:
    """Run the library flow with the chosen task runner; returns the summary even when assets failed.

    The manifest is validated first (a bad one raises InputError before any run starts).
    """
    read_manifest(manifest, allow_outside)
    flow_fn = flow(task_runner=make_task_runner(runner, concurrency, address, devices), **LIBRARY_FLOW)(_library_flow)
    state = flow_fn(manifest, out, preset, list(overrides or []), resume, allow_outside, rerun, return_state=True)
    summary = state.result(raise_on_failure=False)
    if isinstance(summary, LibraryFailed):
        return summary.summary
    if isinstance(summary, dict) and "assets" in summary:
        return summary
    return state.result()  # the flow itself failed: raise its exception


# A module-level flow object for deployments (prefect.yaml): threads, $CASTEX_CONCURRENCY assets at a time
# (default 2; set it in the work pool's job variables, e.g. `job_variables: {env: {CASTEX_CONCURRENCY: "4"}}`).
texture_library_flow = flow(task_runner=make_task_runner("threads", int(os.environ.get("CASTEX_CONCURRENCY", "2"))),
                            **LIBRARY_FLOW)(_library_flow)
