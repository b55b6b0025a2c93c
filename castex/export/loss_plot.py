"""Loss curve of one optimization stage as a PNG (matplotlib, Agg canvas): the report shows it as an image
file, so the page needs no script and works offline from ``file://``.

The figure is drawn on an explicit :class:`~matplotlib.backends.backend_agg.FigureCanvasAgg` (no
``pyplot``): no global figure state, no interactive backend is ever selected, and concurrent library
runs each draw their own figure.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

from ..cache import code_version, digest
from ..io import read_json, sha256_file, write_bytes_atomic, write_json_atomic

LINE_RGB = (31, 119, 180)  # the raw loss, matplotlib's "tab:blue"
MEAN_RGB = (214, 39, 40)  # its running mean, "tab:red"
WIDTH_PX, HEIGHT_PX, DPI = 720, 300, 100


def _rgb(c: tuple[int, int, int]) -> tuple[float, float, float]:
    return tuple(v / 255.0 for v in c)


def running_mean(values: list[float], window: int) -> list[float]:
    """Trailing mean over ``window`` values (shorter at the start)."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def _points(history: list[dict[str, Any]]) -> list[tuple[int, float]]:
    return [(int(h["step"]), float(h["loss"])) for h in history
            if isinstance(h, dict) and isinstance(h.get("loss"), (int, float)) and isinstance(h.get("step"), int)]


def plot_loss_curve_once(history: list[dict[str, Any]], path: str | Path, record: str | Path, *,
                         title: str) -> dict[str, Any] | None:
    """:func:`plot_loss_curve`, skipped when ``path`` already holds the PNG drawn from the same points and title
    by the same code (matplotlib's version included): → the same dict, the same bytes, without drawing.

    Why: a cached rerun rewrote the report's curves although nothing changed, and importing matplotlib and
    drawing were ≈ 0.6 CPU-s of such a rerun's ≈ 12 (2-core box). ``record`` (JSON, in the run folder's
    ``.castex/``) keeps the key, the PNG's sha256 and what was drawn; a PNG that is not that regular file
    (edited, removed, replaced by a link) is drawn again."""
    path, record = Path(path), Path(record)
    points = _points(history)
    if not any(math.isfinite(v) for _, v in points):
        return None  # what plot_loss_curve returns for it, before drawing anything
    key = digest({"points": [[s, repr(v)] for s, v in points], "title": title,
                  "code": code_version(("castex.export.loss_plot",))})
    try:
        rec = read_json(record)
        if (isinstance(rec, dict) and rec.get("key") == key and isinstance(rec.get("drawn"), dict)
                and path.is_file() and not path.is_symlink() and sha256_file(path) == rec.get("png")):
            return rec["drawn"]
    except (OSError, ValueError):
        pass  # no record (or not one castex wrote): draw
    drawn = plot_loss_curve(history, path, title=title)
    if drawn is not None:
        write_json_atomic(record, {"key": key, "png": sha256_file(path), "drawn": drawn})
    return drawn


def plot_loss_curve(history: list[dict[str, Any]], path: str | Path, *, title: str) -> dict[str, Any] | None:
    """Write loss against step of ``history`` (a stage report's ``history``: ``{"step", "loss", ...}`` per
    step) to the PNG ``path``; → what was drawn, or None when no step has a finite loss (nothing written).

    Returned: ``steps`` and ``loss`` (the plotted points, finite losses only, in step order),
    ``skipped_steps`` (steps whose loss was NaN/inf: the optimizer skipped them), ``mean`` and
    ``mean_window`` (the running mean drawn over it, absent for short histories), ``xlim``/``ylim``
    (the axes' data limits), ``size`` ``[W, H]`` of the PNG and ``pixels``: each point's ``[x, y]``
    position in the PNG (row 0 = top), so a test can find the curve in the image.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    points = _points(history)
    finite = [(s, v) for s, v in points if math.isfinite(v)]
    skipped = [s for s, v in points if not math.isfinite(v)]
    if not finite:
        return None
    steps, loss = [s for s, _ in finite], [v for _, v in finite]
    window = max(1, len(loss) // 20)

    fig = Figure(figsize=(WIDTH_PX / DPI, HEIGHT_PX / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(steps, loss, color=_rgb(LINE_RGB), linewidth=1.2, marker="o" if len(steps) <= 60 else None,
            markersize=4, label="loss", zorder=3)
    drawn: dict[str, Any] = {}
    if window >= 3:  # a visible trend line needs a few steps per window
        mean = running_mean(loss, window)
        ax.plot(steps, mean, color=_rgb(MEAN_RGB), linewidth=2.0, label=f"running mean ({window} steps)", zorder=2)
        drawn.update(mean=mean, mean_window=window)
    for s in skipped:
        ax.axvline(s, color="0.6", linewidth=0.8, linestyle=":", zorder=1)
    ax.set_xlabel("step")
    ax.set_ylabel("SDS loss")
    ax.set_title(title + (f" ({len(skipped)} skipped steps dotted)" if skipped else ""), fontsize=10)
    ax.grid(True, alpha=0.3)
    if "mean" in drawn:
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    # no bbox_inches="tight": the PNG is exactly the figure, so the pixel positions below hold for it
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    write_bytes_atomic(path, buf.getvalue())
    width, height = (int(round(v)) for v in fig.get_size_inches() * DPI)
    xy = ax.transData.transform(list(zip(steps, loss)))  # display pixels, origin bottom-left
    return {"steps": steps, "loss": loss, "skipped_steps": skipped, **drawn,
            "xlim": [float(v) for v in ax.get_xlim()], "ylim": [float(v) for v in ax.get_ylim()],
            "size": [width, height], "pixels": [[float(x), float(height - y)] for x, y in xy]}
