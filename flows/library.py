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
from castex.errors import CastexError
from castex.io import write_json_atomic

from castex_flows import runs

# pymeshlab must first be imported on the main thread: imported first from a worker
# thread (the thread task runner runs each asset in one), it corrupts the heap at
# interpreter exit ("malloc_consolidate(): unaligned fastbin chunk detected", exit 134)
# even when every asset succeeded. Importing it here, before any worker exists, avoids that.


def read_manifest(path: str | Path, allow_outside: bool = False) -> list[dict[str, Any]]:
    """Assets of a manifest, validated (castex.manifest: containment, safe unique ids, no CLI-only overrides)."""
    return castex_manifest.read_manifest(path, allow_outside=allow_outside)


def _asset_task_name() -> str:
    from prefect.runtime import task_run

    asset = (task_run.parameters or {}).get("asset") or {}
    return f"asset · {asset.get('id', '?')}"


@task(name="texture_one_asset", retries=0, task_run_name=_asset_task_name)
def texture_one_asset(asset: dict, preset: str, overrides: list[str], library_dir: str, resume: bool) -> dict:
    """One asset's whole pipeline (a ``texture_asset`` subflow); never raises, returns its status row."""
    from castex_flows.texture_asset import texture_asset

    runs.ensure_castex_logs()
    out = Path(library_dir) / asset["id"]
    started = time.perf_counter()
    try:
        cfg = load_config(preset, list(overrides) + asset["overrides"])
        texture_asset(asset["mesh"], asset["prompt"], str(out), cfg.model_dump(mode="json"), resume=resume,
                      asset_id=asset["id"])
        status, error = "ok", ""
    except CastexError as exc:
        status, error = "failed", str(exc)
    except Exception as exc:  # a crash in one asset must not take the library down
        status, error = "failed", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}"
    if status != "ok":  # the subflow may have failed before it could say so (bad config, missing mesh)
        runs.publish_asset_summary(asset["id"], out, {}, status, error)
    report = out / "report.html"
    return {"id": asset["id"], "mesh": asset["mesh"], "prompt": asset["prompt"], "status": status,
            "seconds": round(time.perf_counter() - started, 2), "output": str(out), "error": error,
            "worker": runs.worker_identity(), "report": str(report) if status == "ok" and report.is_file() else ""}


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


def _library_flow(manifest: str, out: str, preset: str = "paper", overrides: list[str] | None = None,
                  resume: bool = True, allow_outside: bool = False):
    from castex.export.report import write_library_index

    runs.ensure_castex_logs()
    assets = read_manifest(manifest, allow_outside)
    library_dir = Path(out).resolve()
    library_dir.mkdir(parents=True, exist_ok=True)
    futures = [texture_one_asset.submit(a, preset, list(overrides or []), str(library_dir), resume) for a in assets]
    rows = [f.result() for f in futures]
    create_table_artifact(
        key=runs.artifact_key(Path(manifest).stem, "library"),
        table=[{"id": r["id"], "status": r["status"], "seconds": r["seconds"], "worker": r["worker"],
                "report": Path(r["report"]).as_uri() if r["report"] else "",
                "error": (r["error"] or "").strip().splitlines()[0][:200] if r["error"] else ""} for r in rows],
        description=f"castex library {Path(manifest).name}: {sum(r['status'] == 'ok' for r in rows)} of {len(rows)} ok")
    write_json_atomic(library_dir / "library.json", {"manifest": str(Path(manifest).resolve()), "assets": rows})
    write_library_index(library_dir, rows)
    summary = {"out": str(library_dir), "assets": rows,
               "failed": sum(r["status"] != "ok" for r in rows), "ok": sum(r["status"] == "ok" for r in rows)}
    if summary["failed"]:
        # everything is written; now say the truth to Prefect (automations on Failed fire)
        return Failed(message=failure_message(rows), data=summary)
    return summary


LIBRARY_FLOW = dict(name="texture_library", log_prints=True, flow_run_name=runs.library_flow_run_name)


def texture_library(manifest: str, out: str, preset: str = "paper", overrides: list[str] | None = None,
                    concurrency: int = 1, runner: str = "threads", address: str | None = None,
                    resume: bool = True, devices: list[str] | None = None, allow_outside: bool = False) -> dict:
    """Run the library flow with the chosen task runner; returns the summary even when assets failed.

    The manifest is validated first (a bad one raises InputError before any run starts).
    """
    read_manifest(manifest, allow_outside)
    flow_fn = flow(task_runner=make_task_runner(runner, concurrency, address, devices), **LIBRARY_FLOW)(_library_flow)
    state = flow_fn(manifest, out, preset, list(overrides or []), resume, allow_outside, return_state=True)
    summary = state.result(raise_on_failure=False)
    if isinstance(summary, dict) and "assets" in summary:
        return summary
    return state.result()  # the flow itself failed: raise its exception


# A module-level flow object for deployments (prefect.yaml): threads, concurrency 2.
texture_library_flow = flow(task_runner=make_task_runner("threads", 2), **LIBRARY_FLOW)(_library_flow)
