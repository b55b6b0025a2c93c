"""Export: GLB, OBJ/MTL, map files, gutter padding, manifest, previews, report pages.

Exporters are plugins of kind ``exporter`` (``castex plugins`` lists them):
a callable ``exporter(ctx: ExportContext) -> dict[str, Path]`` that writes its
files under ``ctx.out_dir`` (the export stage's staging folder, published
atomically afterwards) and returns them by name. Built-ins: ``glb``
(:func:`castex.export.glb.export_glb`), ``obj`` (:func:`castex.export.obj.export_obj`)
and ``maps`` (:func:`castex.export.maps.export_maps`). Conventions: docs/export.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

    from ..config import ExportConfig
    from ..mesh import MeshData
    from ..textures import PBRMaps


@dataclass
class ExportContext:
    """What every exporter gets.

    mesh: the UV mesh in the normalized frame (``to_original`` set); maps: the
    gutter-padded maps at export size; cfg: the export config; out_dir: where to
    write; metadata: the GLB ``asset.extras`` (generator, prompt, seed, ...);
    name: a file-safe asset name.
    """

    mesh: "MeshData"
    maps: "PBRMaps"
    cfg: "ExportConfig"
    out_dir: Path
    metadata: dict[str, Any] = field(default_factory=dict)
    name: str = "asset"
    _geometry: dict[str, "np.ndarray"] | None = field(default=None, repr=False)

    @property
    def geometry(self) -> dict[str, "np.ndarray"]:
        """Positions/normals/tangents/uvs/faces in the artist's frame (computed once)."""
        if self._geometry is None:
            from .glb import export_geometry

            self._geometry = export_geometry(self.mesh)
        return self._geometry

    def map_files(self) -> dict[str, Path]:
        """``textures/*.png`` (+ .exr) under ``out_dir``, written on first use (maps and OBJ share them)."""
        from .maps import MAP_FILES, write_context_maps

        folder = self.out_dir / "textures"
        if all((folder / f"{n}.png").is_file() for n in MAP_FILES):
            files = {n: folder / f"{n}.png" for n in MAP_FILES}
            files.update({f"{n}_exr": folder / f"{n}.exr" for n in MAP_FILES if (folder / f"{n}.exr").is_file()})
            return files
        return write_context_maps(self)
