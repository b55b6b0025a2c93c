"""The assets ``castex eval`` scores: run folders and libraries of them (torch-free, so the CLI can refuse a
missing or empty run folder before the evaluation's imports)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError


@dataclass
class Asset:
    name: str
    run_dir: Path
    glb: Path


def find_run_assets(path: Path) -> list[Asset]:
    """The assets of one argument: a run folder (``asset.glb``) or a library of run folders."""
    path = Path(path)
    if not path.is_dir():
        raise InputError("run folder not found", path=path, hint="pass a run folder (castex texture -o) or a library folder (castex batch -o)")
    if (path / "asset.glb").is_file():
        return [Asset(path.name, path, path / "asset.glb")]
    found = sorted(p.parent for p in path.glob("*/asset.glb")) or sorted(p.parent for p in path.glob("*/*/asset.glb"))
    if not found:
        raise InputError("no asset.glb here nor in its sub-folders", path=path,
                         hint="run the pipeline to the export stage first (it writes RUN/asset.glb)")
    return [Asset(str(d.relative_to(path)), d, d / "asset.glb") for d in found]
