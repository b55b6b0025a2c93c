"""``evaluate_library``: the paper's evaluation protocol over finished runs, as a flow.

Blender Cycles renders of every run's ``asset.glb`` (and of the ground-truth
GLBs), then FID/KID and the Table-1-style results table — the same engine as
``castex eval`` (:func:`castex.eval.library.evaluate_runs`), here as a Prefect
flow with retries so it can be deployed and scheduled after a library run.
"""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact

from castex.config import EvalConfig
from castex.eval.library import evaluate_runs


@task(name="evaluate_runs", retries=1, retry_delay_seconds=30)
def evaluate_runs_task(runs: list[str], reference: str | None, out: str, eval_config: dict,
                       inception_weights: str | None) -> dict:
    logger = get_run_logger()
    return evaluate_runs([Path(r) for r in runs], reference=Path(reference) if reference else None, out=Path(out),
                         cfg=EvalConfig.model_validate(eval_config),
                         inception_weights=Path(inception_weights) if inception_weights else None,
                         log=logger.info)


@flow(name="evaluate_library", log_prints=True)
def evaluate_library(runs: list[str], out: str, reference: str | None = None, eval_config: dict | None = None,
                     inception_weights: str | None = None) -> dict:
    """Evaluate run / library folders against a folder of ground-truth GLBs; writes ``out/results.md``."""
    cfg = EvalConfig.model_validate(eval_config or {})
    result = evaluate_runs_task(runs, reference, out, cfg.model_dump(mode="json"), inception_weights)
    table = Path(out) / "results.md"
    if table.is_file():
        create_markdown_artifact(markdown=table.read_text(encoding="utf-8"), description="castex evaluation")
    return result
