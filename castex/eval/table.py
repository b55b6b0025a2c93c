"""The results table: the columns of the paper's Table 1, our rows beside the paper's.

Columns: method, size, FID, KID×1e3 with the public code's degree-4 kernel, KID×1e3
with the standard degree-3 kernel, runtime, the Blender version that rendered the
row, notes. The paper's rows (DESIGN §4; A100 80 GB, 1024² textures, Objaverse
410-object subset, the public evaluation code: Blender 3.3.21, studio_small_06
HDRI, KID degree 4) are included verbatim so a reader sees ours next to them.

**Rows of different protocols are never printed as if comparable**: the markdown
has one table per (protocol, settings), each under a heading that names the
protocol and every setting (:meth:`castex.eval.protocol.Protocol.summary`); the
paper's rows appear only under the ``paper`` protocol, and a ``castex``-protocol
table says that it is not comparable with them. Each of our rows also says which
light and which feature network produced it (notes), because numbers under the
built-in studio light, another HDRI or the test-only random CNN are not comparable
with the paper's. The CSV carries protocol, settings and Blender in every row.

"size" is the size of the guidance model(s): IF-I-M 400M, IF-I-XL 4.3B,
IF-II-L 1.2B parameters (DeepFloyd's model cards); "—" where not applicable.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable

from ..io import write_text_atomic
from .protocol import PROTOCOLS

COLUMNS = ("method", "size", "FID", "KID×1e3 (deg 4)", "KID×1e3 (deg 3)", "runtime", "Blender")
PAPER_BLENDER = "3.3.21"  # scripts/render_frames.sh, render_gt_frames.sh of the public code
PAPER_ROWS_NOTE = "the paper's Table 1: A100 80GB, 1024² textures, 410 Objaverse objects"


@dataclass
class Row:
    """One table row. ``fid``/``kid`` raw (KID not yet ×1e3); ``runtime_s`` seconds per object."""

    method: str
    size: str = "—"
    fid: float | None = None
    kid: float | None = None
    runtime_s: float | None = None
    source: str = "ours"
    notes: str = ""
    extra: dict = field(default_factory=dict)
    protocol: str = "castex"
    settings: str = ""  # Protocol.summary() of the settings that produced the row

    def kid_of_degree(self, degree: int) -> float | None:
        """KID with the polynomial kernel of ``degree`` (``extra["kid_by_degree"]``; else ``kid`` when
        ``degree`` is the protocol's own)."""
        by_degree = {int(k): v for k, v in (self.extra.get("kid_by_degree") or {}).items()}
        if by_degree:
            return by_degree.get(degree)
        own = PROTOCOLS[self.protocol].kid_degrees[0] if self.protocol in PROTOCOLS else None
        return self.kid if degree == own else None


# DESIGN §4 — the paper's Table 1 (A100 80 GB, 1024² textures, Objaverse 410-object subset),
# scored by the public code: KID with the degree-4 kernel, renders from Blender 3.3.21.
def _paper(method: str, size: str, fid: float, kid: float, runtime: float) -> Row:
    return Row(method, size, fid, kid, runtime, "paper", extra={"blender": PAPER_BLENDER, "kid_by_degree": {4: kid}},
               protocol="paper")


PAPER_ROWS: tuple[Row, ...] = (
    _paper("CasTex M (paper)", "400M", 24.6, 5.4e-3, 38),
    _paper("CasTex XL (paper)", "4.3B", 22.4, 4.2e-3, 174),
    _paper("CasTex M+L (paper)", "400M+1.2B", 22.9, 4.6e-3, 628),
    _paper("CasTex XL+L (paper)", "4.3B+1.2B", 19.5, 3.0e-3, 710),
    _paper("SyncMVD (paper)", "—", 20.3, 2.7e-3, 55),
    _paper("Text2Tex (paper)", "—", 21.3, 3.9e-3, 549),
    _paper("Paint-it (paper)", "—", 25.2, 6.7e-3, 892),
    _paper("FlashTex (paper)", "—", 29.0, 9.5e-3, 280),
)

_MODEL_SIZES = {"IF-I-M": "400M", "IF-I-L": "900M", "IF-I-XL": "4.3B", "IF-II-M": "450M", "IF-II-L": "1.2B"}


def guidance_size(model_ids: Iterable[str | None]) -> str:
    """``["DeepFloyd/IF-I-M-v1.0", "DeepFloyd/IF-II-L-v1.0"]`` → ``"400M+1.2B"``; unknown ids → their name."""
    parts = []
    for mid in model_ids:
        if not mid:
            continue
        name = str(mid).split("/")[-1]
        hit = next((size for key, size in sorted(_MODEL_SIZES.items(), key=lambda kv: -len(kv[0]))
                    if name.startswith(key + "-") or name == key), None)
        parts.append(hit or name)
    return "+".join(parts) if parts else "—"


def _fmt(x: float | None, spec: str) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    out = format(x, spec)
    # -1e-9 (a numerically zero FID) must not print as "-0.00"
    return out[1:] if out.startswith("-") and float(out) == 0 else out


def _cells(row: Row) -> list[str]:
    kids = [row.kid_of_degree(d) for d in (4, 3)]
    return ([row.method, row.size, _fmt(row.fid, ".2f")] + [_fmt(None if k is None else k * 1e3, ".2f") for k in kids]
            + [_fmt(row.runtime_s, ".0f") + (" s" if row.runtime_s is not None else ""), str(row.extra.get("blender", "—"))])


def _heading(protocol: str, settings: str) -> str:
    proto = PROTOCOLS.get(protocol)
    settings = settings or (proto.summary() if proto else "")
    what = proto.description if proto else "an unnamed protocol"
    head = f"## Protocol `{protocol}`: {what}"
    if protocol != "paper" or (proto is not None and settings != proto.summary()):  # castex, or a modified paper
        head += " — NOT comparable with the paper's Table 1 or with `paper`-protocol rows"
    return head + (f"\n\nSettings: {settings}." if settings else "")


def _groups(rows: list[Row], include_paper: bool) -> list[tuple[tuple[str, str], list[Row]]]:
    """Our rows grouped by (protocol, settings) in first-seen order; the paper's rows join the
    ``paper`` protocol's group with the protocol's own settings (made if there is none)."""
    groups: dict[tuple[str, str], list[Row]] = {}
    for r in rows:
        groups.setdefault((r.protocol, r.settings or (PROTOCOLS[r.protocol].summary() if r.protocol in PROTOCOLS else "")), []).append(r)
    if include_paper:
        groups.setdefault(("paper", PROTOCOLS["paper"].summary()), []).extend(PAPER_ROWS)
    return list(groups.items())


def to_markdown(rows: Iterable[Row], *, include_paper: bool = True) -> str:
    """GitHub markdown: one table per (protocol, settings), each under a heading naming them; our
    rows first, the paper's rows only in the ``paper`` protocol's table; a notes column."""
    header = list(COLUMNS) + ["notes"]
    parts = []
    for (protocol, settings), group in _groups(list(rows), include_paper):
        lines = [_heading(protocol, settings), "",
                 "| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * 6 + ["---"]) + "|"]
        for r in group:
            notes = r.notes or (PAPER_ROWS_NOTE if r.source == "paper" else "")
            lines.append("| " + " | ".join(_cells(r) + [notes.replace("|", "/")]) + " |")
        parts.append("\n".join(lines) + "\n")
    return "\n".join(parts)


def to_csv(rows: Iterable[Row], *, include_paper: bool = True) -> str:
    """CSV with the Table 1 columns (numbers unrounded; KID already ×1e3: the row's protocol's own
    kernel in ``KIDx1e3``, each degree in its own column) plus source, protocol, settings, Blender, notes."""
    rows = [r for _, group in _groups(list(rows), include_paper) for r in group]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "size", "FID", "KIDx1e3", "runtime_s", "source", "KID_std_x1e3", "n_objects", "notes",
                "protocol", "KIDx1e3_deg4", "KIDx1e3_deg3", "blender", "settings"])

    def num(x):
        return "" if x is None else x

    for r in rows:
        kid_std = r.extra.get("kid_std")
        k4, k3 = r.kid_of_degree(4), r.kid_of_degree(3)
        w.writerow([r.method, r.size, num(r.fid), "" if r.kid is None else r.kid * 1e3, num(r.runtime_s), r.source,
                    "" if kid_std is None else kid_std * 1e3, r.extra.get("n_objects", ""), r.notes or
                    (PAPER_ROWS_NOTE if r.source == "paper" else ""), r.protocol,
                    "" if k4 is None else k4 * 1e3, "" if k3 is None else k3 * 1e3, r.extra.get("blender", ""),
                    r.settings or _groups([r], False)[0][0][1]])
    return buf.getvalue()


def write_tables(rows: Iterable[Row], out_dir: Path, *, include_paper: bool = True, title: str | None = None) -> dict[str, Path]:
    """Write ``results.md`` and ``results.csv`` into ``out_dir`` (atomically); → their paths."""
    rows = list(rows)
    out_dir = Path(out_dir)
    md = (f"# {title}\n\n" if title else "") + to_markdown(rows, include_paper=include_paper)
    paths = {"markdown": out_dir / "results.md", "csv": out_dir / "results.csv"}
    write_text_atomic(paths["markdown"], md)
    write_text_atomic(paths["csv"], to_csv(rows, include_paper=include_paper))
    return paths


def row_dict(row: Row) -> dict:
    return asdict(row)
