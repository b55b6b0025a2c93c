"""castex's logging: stdlib loggers under ``castex.*``, levels set in one place, and
rate-limited progress lines for long stages.

No Prefect here (castex/ stays Prefect-free): :mod:`castex_flows.env` asks Prefect to
attach its API handler to the ``castex`` logger, so these records also reach the
Prefect UI when a stage runs inside a flow.
"""

from __future__ import annotations

import logging
import math
import os
import time

QUIET_LIBRARIES = ("distributed", "dask", "httpx", "urllib3", "asyncio")


def configure_logging(verbose: bool = False) -> None:
    """castex at INFO (DEBUG with ``verbose`` or ``CASTEX_LOG_LEVEL``); chatty libraries at WARNING."""
    level = os.environ.get("CASTEX_LOG_LEVEL", "DEBUG" if verbose else "INFO").upper()
    logging.getLogger("castex").setLevel(level)
    if not verbose:
        for name in QUIET_LIBRARIES:
            logging.getLogger(name).setLevel(logging.WARNING)


def progress_bar(total: int, desc: str, *, unit: str = "step", initial: int = 0, enabled: bool = True):
    """castex's one progress-bar style (tqdm on stderr): ``desc`` names the work, e.g. ``stage_1`` or ``render``."""
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True)


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


class ProgressLog:
    """Logs ``"<stage> step i/N (p%) loss … t … ETA …"`` at most every ``fraction`` of the steps
    or every ``seconds`` (whichever comes first), and at the last step — never every step."""

    def __init__(self, logger: logging.Logger, stage: str, total: int, start: int = 0, *,
                 fraction: float = 0.1, seconds: float = 30.0, clock=time.perf_counter):
        self.logger, self.stage, self.total, self.start = logger, stage, int(total), int(start)
        self.every_steps = max(1, math.ceil(fraction * self.total))
        self.every_seconds = float(seconds)
        self.clock = clock
        self.t0 = self.last = clock()
        self.last_step = self.start

    def update(self, done: int, loss: float, t: float | None = None) -> bool:
        """Called after each step with the number of finished steps; returns whether it logged."""
        now = self.clock()
        due = (done - self.last_step >= self.every_steps or now - self.last >= self.every_seconds
               or done == self.total)
        if not due:
            return False
        rate = (now - self.t0) / max(done - self.start, 1)
        eta = _duration(rate * (self.total - done))
        t_text = f" t {t:.0f}" if isinstance(t, (int, float)) else ""
        self.logger.info("%s step %d/%d (%d%%) loss %.4g%s ETA %s", self.stage, done, self.total,
                         100 * done // max(self.total, 1), loss, t_text, eta)
        self.last, self.last_step = now, done
        return True
