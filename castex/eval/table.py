"""The results table: the columns of the paper's Table 1, our rows beside the paper's.

Columns: method, size, FID, KID×1e3, runtime. The paper's rows (DESIGN §4; A100
80 GB, 1024² textures, Objaverse 410-object subset, Blender protocol with the
studio_small_06 HDRI and real InceptionV3 features) are included verbatim so a
reader sees ours next to them — and each of our rows says which light and which
feature network produced it, because numbers under the built-in studio light or
the test-only random CNN are not comparable with the paper's.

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

COLUMNS = ("method", "size", "FID", "KID×1e3", "runtime")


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


# DESIGN §4 — the paper's Table 1 (A100 80 GB, 1024² textures, Objaverse 410-object subset).
PAPER_ROWS: tuple[Row, ...] = (
    Row("CasTex M (paper)", "400M", 24.6, 5.4e-3, 38, "paper"),
    Row("CasTex XL (paper)", "4.3B", 22.4, 4.2e-3, 174, "paper"),
    Row("CasTex M+L (paper)", "400M+1.2B", 22.9, 4.6e-3, 628, "paper"),
    Row("CasTex XL+L (paper)", "4.3B+1.2B", 19.5, 3.0e-3, 710, "paper"),
    Row("SyncMVD (paper)", "—", 20.3, 2.7e-3, 55, "paper"),
    Row("Text2Tex (paper)", "—", 21.3, 3.9e-3, 549, "paper"),
    Row("Paint-it (paper)", "—", 25.2, 6.7e-3, 892, "paper"),
    Row("FlashTex (paper)", "—", 29.0, 9.5e-3, 280, "paper"),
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
    kid = None if row.kid is None else row.kid * 1e3
    return [row.method, row.size, _fmt(row.fid, ".2f"), _fmt(kid, ".2f"), _fmt(row.runtime_s, ".0f") + (" s" if row.runtime_s is not None else "")]


def to_markdown(rows: Iterable[Row], *, include_paper: bool = True) -> str:
    """A GitHub markdown table: our rows first, then the paper's, with a notes column."""
    rows = list(rows) + (list(PAPER_ROWS) if include_paper else [])
    header = list(COLUMNS) + ["notes"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * 4 + ["---"]) + "|"]
    for r in rows:
        notes = r.notes or ("A100 80GB, 1024² textures, 410 Objaverse objects" if r.source == "paper" else "")
        lines.append("| " + " | ".join(_cells(r) + [notes.replace("|", "/")]) + " |")
    return "\n".join(lines) + "\n"


def to_csv(rows: Iterable[Row], *, include_paper: bool = True) -> str:
    """CSV with the Table 1 columns (numbers unrounded; KID already ×1e3) plus source, kid_std×1e3, notes."""
    rows = list(rows) + (list(PAPER_ROWS) if include_paper else [])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "size", "FID", "KIDx1e3", "runtime_s", "source", "KID_std_x1e3", "n_objects", "notes"])
    for r in rows:
        kid_std = r.extra.get("kid_std")
        w.writerow([r.method, r.size, "" if r.fid is None else r.fid, "" if r.kid is None else r.kid * 1e3,
                    "" if r.runtime_s is None else r.runtime_s, r.source,
                    "" if kid_std is None else kid_std * 1e3, r.extra.get("n_objects", ""), r.notes])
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
