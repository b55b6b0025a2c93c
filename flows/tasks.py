"""ONE Prefect task function wraps every declared stage (castex.stages.dag); :func:`stage_task`
gives each stage its own task name and key (``load``, ``stage_1``…: the UI's rows and graph).

The flow submits every node at once, each with the *futures* of the nodes it reads
(``upstream``): Prefect records them as the task run's inputs (the UI draws the
edges) and starts a node as soon as its upstream ones finished, so independent
nodes (``encode_prompt``, ``prepare_light`` and ``load``) run concurrently.

Caching (DESIGN §2): the node's key (:func:`castex.stages.dag.plan` +
:func:`~castex.stages.dag.runtime_key`) covers its implementation, code
version, declared config fields, weights, the keys of the nodes it reads from
and the contents of its input files. After a stage finishes, the wrapper writes
a JSON record ``RUN/.castex/stages/<stage>.json`` (:func:`castex.cache.write_record`:
key + output paths + content hashes); a later run with the same key whose outputs are still intact returns a
``Cached`` state without calling the stage. That record is the whole cache:
Prefect's own result persistence is off (``persist_result=False``), because
Prefect reads the serializer of a result file *from the file* — a planted
``pickle`` record would be unpickled on a cache lookup. The record is plain
JSON, read with :func:`json.loads`; anything else in it means "not cached".
"""

from __future__ import annotations

import errno
import logging
import time
from pathlib import Path
from typing import Any, Callable

import pymeshlab  # noqa: F401  (see below)
import torch  # noqa: F401  imported with the flow (before a deployment's run starts): the pre-flight's device check is instant
from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.states import Completed
from prefect.tasks import exponential_backoff

from castex.cache import read_record, record_path, record_seconds, write_record
from castex import interrupt
from castex.config import CastexConfig
from castex.errors import CastexError
from castex.stages import dag

log = logging.getLogger("castex.flows")
# Seconds Prefect's own task timeout waits past orchestration.stage_timeout_s: castex's step-boundary stop
# (castex.interrupt.stage_deadline, with a checkpoint) must come first; a step takes seconds, not a minute.
PREFECT_TIMEOUT_GRACE_S = 60.0
# pymeshlab must first be imported on the main thread: imported first from a worker thread (stages
# run in the flow's thread pool), it corrupts the heap at interpreter exit ("malloc_consolidate():
# unaligned fastbin chunk detected", exit 134). Importing it here, before any worker exists, avoids that.

def _retry_unless_user_error(task_, task_run, state) -> bool:
    """Retry only transient failures (an allow-list): I/O errors and CUDA out-of-memory.

    A CastexError (bad input/config, interrupted) and every other exception (a
    deterministic bug) fail at once: retrying them only repeats the same error.
    Missing files and permissions are not transient either.
    """
    import torch

    try:
        state.result()
    except CastexError:
        return False
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError):
        return False
    except OSError as exc:
        return exc.errno not in (errno.ENAMETOOLONG, errno.ELOOP, errno.EINVAL, errno.EROFS, errno.ENOSPC,
                                 getattr(errno, "EDQUOT", errno.ENOSPC))  # a full disk stays full
    except torch.OutOfMemoryError:
        return True
    except Exception:
        return False
    return False


def _halving_views_on_oom(run: Callable[[CastexConfig], dict], cfg: CastexConfig, section: str) -> dict:
    """Run a stage; on CUDA out-of-memory retry with half the views per step, and say so."""
    import torch

    while True:
        try:
            return run(cfg)
        except torch.OutOfMemoryError:
            views = getattr(cfg, section).views_per_step
            if views <= 1:
                raise
            torch.cuda.empty_cache()
            log.warning("%s: CUDA out of memory with %d views per step; retrying with %d", section, views, views // 2)
            cfg = cfg.model_copy(update={section: getattr(cfg, section).model_copy(update={"views_per_step": views // 2})})


@task(name="stage", task_run_name="{stage} · {asset_id}", cache_policy=NO_CACHE, persist_result=False,
      result_serializer="json", retries=2, retry_delay_seconds=exponential_backoff(backoff_factor=2),
      retry_condition_fn=_retry_unless_user_error)
def run_stage(stage: str, asset_id: str, static_key: str, sources: dict[str, str], upstream: dict[str, Any],
              run_files: dict[str, str], config: dict, out_dir: str, params: dict[str, Any],
              resume: bool = True) -> Any:
    """Run declared stage ``stage`` (or return its recorded outputs when its key is unchanged).

    ``upstream``: ``{stage name: that node's result}`` for every node it reads from (the flow passes
    their futures; Prefect hands the results). ``run_files``: the user's files (``run.<name>``).
    → ``{"outputs": {name: path}, "key": key, "seconds": s, "cost_seconds": c}``; a cache hit is a Completed
    state named ``Cached``. ``seconds``: this run's time in the stage (a cache hit: the lookup);
    ``cost_seconds``: what producing the outputs cost (a cache hit: the recorded seconds of the run that
    produced them, None when that record predates them).
    """
    started = time.perf_counter()
    decl = dag.STAGES[stage]
    inputs = stage_inputs(stage, sources, upstream, run_files)
    key = dag.runtime_key(dag.Node(decl, sources, static_key), inputs)
    out = Path(out_dir)
    if resume and (outputs := read_record(out, stage, key)) is not None:
        return Completed(name="Cached", message=f"{stage}: unchanged (key {key[:12]})",
                         data={"outputs": outputs, "key": key, "seconds": round(time.perf_counter() - started, 3),
                               "cost_seconds": record_seconds(out, stage)})
    record_path(out, stage).unlink(missing_ok=True)  # not finished until the stage returns
    full = CastexConfig.model_validate(config)
    impl = dag.implementation(decl, full)
    view = dag.project_config(full, decl)  # the stage sees only the fields it declares
    files = {role: Path(p) for role, p in inputs.items()}
    call = lambda cfg: impl(files, cfg, out, {**params, "resume": resume, "run_key": key})  # noqa: E731
    limit = full.orchestration.stage_timeout_s.get(stage)
    with interrupt.stage_deadline(stage, limit, None if limit is None else limit - (time.perf_counter() - started)):
        result = _halving_views_on_oom(call, view, decl.oom_section) if decl.oom_section else call(view)
    outputs = {name: str(p) for name, p in result.items() if p is not None}
    missing = [w for w in decl.writes if w not in outputs]
    if missing:
        raise CastexError(f"stage {stage} (impl {dag.impl_name(decl, full)}) did not return {', '.join(missing)}",
                          hint="a stage implementation returns {output name: path} for every declared output")
    seconds = round(time.perf_counter() - started, 3)
    write_record(out, stage, key, outputs, seconds=seconds)
    return {"outputs": outputs, "key": key, "seconds": seconds, "cost_seconds": seconds}


def stage_inputs(stage: str, sources: dict[str, str], upstream: dict[str, Any],
                 run_files: dict[str, str]) -> dict[str, str]:
    """``{role: path}`` of a node from its sources (``"<stage>.<output>"`` / ``"run.<name>"``)."""
    inputs = {}
    for role, src in sources.items():
        name, _, output = src.partition(".")
        path = run_files.get(output) if name == "run" else (upstream.get(name) or {}).get("outputs", {}).get(output)
        if path is None:
            raise CastexError(f"stage {stage} needs {src}, which stage {name} did not write",
                              hint="for evaluate, keep glb in export.formats")
        inputs[role] = str(path)
    return inputs


def stage_task(stage: str, asset_id: str, cfg: CastexConfig):
    """The task of one stage: its own name and task key (one row, one colour per stage in the UI),
    run name ``<stage> · <asset id>``, tags (asset, and ``orchestration.gpu_tag`` on the stages that
    load model weights, i.e. hold the GPU: a Prefect tag concurrency limit on it is "one GPU slot"),
    and the stage's timeout from ``orchestration.stage_timeout_s``: castex stops the stage at the first
    step boundary past the limit (with a checkpoint); Prefect's ``timeout_seconds`` is the limit plus
    :data:`PREFECT_TIMEOUT_GRACE_S`, the backstop for a stage without step boundaries or one stuck mid-step
    (Prefect can stop a worker thread only by an exception injected mid-step, which leaves no checkpoint)."""
    decl = dag.STAGES[stage]
    limit = cfg.orchestration.stage_timeout_s.get(stage)
    tags = [f"stage:{stage}", *([cfg.orchestration.gpu_tag] if decl.weights is not None else [])]
    task_ = run_stage.with_options(name=stage, task_run_name=f"{stage} · {asset_id}", tags=tags,
                                   timeout_seconds=None if limit is None else limit + PREFECT_TIMEOUT_GRACE_S)
    task_.task_key = f"castex-{stage}-{run_stage.task_key.rsplit('-', 1)[-1]}"  # with_options keeps the fn's key
    return task_
