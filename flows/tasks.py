"""ONE Prefect task wraps every declared stage (castex.stages.dag).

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
from pathlib import Path
from typing import Any, Callable

from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.states import Completed
from prefect.tasks import exponential_backoff

from castex.cache import read_record, record_path, write_record
from castex.config import CastexConfig
from castex.errors import CastexError
from castex.stages import dag

log = logging.getLogger("castex.flows")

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
def run_stage(stage: str, asset_id: str, static_key: str, sources: dict[str, str], inputs: dict[str, str],
              config: dict, out_dir: str, params: dict[str, Any], resume: bool = True) -> Any:
    """Run declared stage ``stage`` (or return its recorded outputs when its key is unchanged).

    → ``{"outputs": {name: path}, "key": key}``; a cache hit is a Completed state named ``Cached``.
    """
    decl = dag.STAGES[stage]
    key = dag.runtime_key(dag.Node(decl, sources, static_key), inputs)
    out = Path(out_dir)
    if resume and (outputs := read_record(out, stage, key)) is not None:
        return Completed(name="Cached", message=f"{stage}: unchanged (key {key[:12]})",
                         data={"outputs": outputs, "key": key})
    record_path(out, stage).unlink(missing_ok=True)  # not finished until the stage returns
    full = CastexConfig.model_validate(config)
    impl = dag.implementation(decl, full)
    view = dag.project_config(full, decl)  # the stage sees only the fields it declares
    files = {role: Path(p) for role, p in inputs.items()}
    call = lambda cfg: impl(files, cfg, out, {**params, "resume": resume, "run_key": key})  # noqa: E731
    result = _halving_views_on_oom(call, view, decl.oom_section) if decl.oom_section else call(view)
    outputs = {name: str(p) for name, p in result.items() if p is not None}
    missing = [w for w in decl.writes if w not in outputs]
    if missing:
        raise CastexError(f"stage {stage} (impl {dag.impl_name(decl, full)}) did not return {', '.join(missing)}",
                          hint="a stage implementation returns {output name: path} for every declared output")
    write_record(out, stage, key, outputs)
    return {"outputs": outputs, "key": key}
