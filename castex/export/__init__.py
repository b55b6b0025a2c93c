"""Export: GLB, OBJ/MTL, map files, gutter padding, manifest, previews, report pages.

Exporters are plugins of kind ``exporter`` (``castex plugins`` lists them):
a callable ``exporter(ctx: ExportContext) -> dict[str, Path]`` that writes its
files under ``ctx.out_dir`` (the export stage's staging folder, published
atomically afterwards) and returns them by name. Built-ins: ``glb``
(:func:`castex.export.glb.export_glb`), ``obj`` (:func:`castex.export.obj.export_obj`)
and ``maps`` (:func:`castex.export.maps.export_maps`). Conventions: docs/export.md.
:class:`ExportContext` lives in :mod:`castex.export.context` (it loads torch).
"""

from __future__ import annotations

from typing import Any


def __getattr__(name: str) -> Any:
    """``castex.export.ExportContext`` (where plugins have imported it from) without loading torch on every
    ``castex.export.*`` import: it lives in :mod:`castex.export.context`."""
    if name == "ExportContext":
        from .context import ExportContext  # lazy: every castex.export.* import runs this package first: no torch here

        return ExportContext
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
