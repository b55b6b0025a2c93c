"""How castex runs look in Prefect: run names, artifact keys, per-asset summaries, logs, provenance.

- Flow runs of one asset are named ``"<asset id> · <prompt>"`` (``spot · a cow``),
  task runs ``"<stage> · <asset id>"`` (``stage_1 · spot``), library runs
  ``"<manifest name> · <UTC date>"``. The asset id is the run folder's name
  (a library puts each asset in ``<library>/<id>``).
- Artifact keys are ``castex-<id>-summary`` / ``castex-<manifest>-library``,
  sanitized to what Prefect accepts (lowercase letters, digits, dashes).
"""

from __future__ import annotations

import logging
import os
import re
import socket
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any
from castex.log import configure_logging
from castex.qa import flags_markdown, read_flags

from castex.io import read_json

PROMPT_CHARS = 60


def artifact_key(*parts: str) -> str:
    """``castex-<parts>`` in Prefect's key alphabet: lowercase letters, digits and single dashes."""
    text = "-".join(["castex", *parts]).lower()
    return re.sub(r"-{2,}", "-", re.sub(r"[^a-z0-9-]+", "-", text)).strip("-")


def asset_run_name(out: str, prompt: str) -> str:
    prompt = " ".join(str(prompt).split())
    if len(prompt) > PROMPT_CHARS:
        prompt = prompt[: PROMPT_CHARS - 1] + "…"
    return f"{Path(out).name} · {prompt}"


def stage_run_name(stage: str, out_dir: str) -> str:
    return f"{stage} · {Path(out_dir).name}"


def library_run_name(manifest: str, now: datetime | None = None) -> str:
    now = now or datetime.now(timezone.utc)
    return f"{Path(manifest).stem} · {now:%Y-%m-%d %H:%M}"


def _parameters() -> dict[str, Any]:
    from prefect.runtime import flow_run

    return dict(flow_run.parameters or {})


def asset_flow_run_name() -> str:
    """``flow_run_name`` callable for ``texture_asset`` / ``refine_texture``: ``<asset id> · <prompt>``,
    the asset id being the ``asset_id`` parameter (a library's manifest id), else the run folder's name."""
    p = _parameters()
    return asset_run_name(p.get("asset_id") or p.get("out", "asset"), p.get("prompt", ""))


def library_flow_run_name() -> str:
    """``flow_run_name`` callable for ``texture_library``."""
    return library_run_name(_parameters().get("manifest", "library"))


def worker_identity() -> str:
    """Who runs this code: the Dask worker's name and address when inside one, else ``host:pid``."""
    if "distributed" not in sys.modules:  # no Dask worker runs in a process that never imported distributed;
        return f"{socket.gethostname()}:{os.getpid()}"  # importing it only to ask cost ≈ 0.4 CPU-s per run
    try:
        from distributed import get_worker

        worker = get_worker()
        return f"dask:{worker.name}@{worker.address}"
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def stage_provenance(outputs: dict[str, str]) -> dict[str, Any]:
    """Extra per-stage fields for the manifest: the worker, and the guidance load time its report holds."""

    extra: dict[str, Any] = {"worker": worker_identity()}
    report = outputs.get("report")
    if report and Path(report).is_file():
        try:
            doc = read_json(report)
        except (OSError, ValueError):
            doc = {}
        if "guidance_load_seconds" in doc:
            extra["guidance_load_seconds"] = doc["guidance_load_seconds"]
    return extra


def asset_summary_markdown(asset_id: str, out_dir: Path, stages: dict[str, dict], status: str = "ok",
                           error: str = "") -> str:
    """The per-asset artifact: a link to report.html and the per-stage table."""
    report = Path(out_dir) / "report.html"
    lines = [f"# castex · {asset_id}: {status}", ""]
    if report.is_file():
        # plain paths: they are on the worker's machine, where a file:// link from a remote UI opens nothing
        lines += [f"report `{report.resolve()}` · run folder `{Path(out_dir).resolve()}`", ""]
    if error:
        lines += ["```", error.strip()[:2000], "```", ""]
    lines += flags_markdown(read_flags(out_dir))
    lines += ["| stage | status | seconds (this run) | seconds (cost of the result) | worker |", "|---|---|---|---|---|"]
    for name, s in stages.items():
        cost = s.get("cost_seconds")
        lines.append(f"| {name} | {s.get('status', '')} | {float(s.get('seconds') or 0):.1f} | "
                     f"{'' if cost is None else f'{float(cost):.1f}'} | {s.get('worker', '')} |")
    return "\n".join(lines) + "\n"


def publish_asset_summary(asset_id: str, out_dir: Path, stages: dict[str, dict], status: str = "ok",
                          error: str = "") -> None:
    """Markdown artifact ``castex-<id>-summary`` (call inside a flow or task run)."""
    from prefect.artifacts import create_markdown_artifact

    create_markdown_artifact(key=artifact_key(asset_id, "summary"),
                             markdown=asset_summary_markdown(asset_id, out_dir, stages, status, error),
                             description=f"castex asset {asset_id}: {status}")


def publish_config(asset_id: str, cfg: Any) -> None:
    """Markdown artifact ``castex-<id>-config``: the resolved config of the run (the flow's parameters
    are only the preset name and overrides it was built from)."""
    from prefect.artifacts import create_markdown_artifact

    create_markdown_artifact(key=artifact_key(asset_id, "config"), markdown=f"```yaml\n{cfg.to_yaml()}```\n",
                             description=f"castex asset {asset_id}: resolved config (preset {cfg.preset})")


def ensure_castex_logs() -> None:
    """Make ``castex.*`` records reach the API from this process: every castex flow calls it first, so a
    deployment run, a user's own flow calling castex's, or a Dask worker (started without
    ``PREFECT_LOGGING_EXTRA_LOGGERS=castex``) logs as the CLI does."""
    from prefect.logging.handlers import APILogHandler

    logger = logging.getLogger("castex")
    if not any(isinstance(h, APILogHandler) for h in logger.handlers):
        logger.addHandler(APILogHandler())
    if logger.level == logging.NOTSET:
        configure_logging(verbose=os.environ.get("CASTEX_LOG_LEVEL", "").upper() == "DEBUG")
