"""What every exporter gets: :class:`ExportContext` (see :mod:`castex.export`).

Its own module, not the package's ``__init__``: every ``castex.export.*`` import runs the package first (the API
reads ``castex.export.manifest``), and this one loads torch (the texture sets, the geometry, the map files).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..materials import split_material_maps
from .glb import export_geometry
from .maps import write_context_maps

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

    from ..config import ExportConfig
    from ..mesh import MeshData
    from ..textures import PBRMaps


@dataclass
class ExportContext:
    """What every exporter gets.

    mesh: the UV mesh in the normalized frame (``to_original`` set; with several
    material slots ``face_materials`` and per-slot UVs in [0, 1]²); maps: the
    gutter-padded maps at export size, the side-by-side strip ``[S, M·S, C]`` of the
    ``M`` texture sets (:mod:`castex.materials`; ``sets`` splits it); cfg: the export
    config; out_dir: where to write; metadata: the GLB ``asset.extras`` (generator,
    prompt, seed, ...); names: the asset's library-safe names
    (:class:`castex.names.AssetNames`); profile: the export profile of the
    map files (:class:`castex.export.profiles.ExportProfile`).
    """

    mesh: "MeshData"
    maps: "PBRMaps"
    cfg: "ExportConfig"
    out_dir: Path
    names: Any  # castex.names.AssetNames (untyped: keeps castex.export free of import cycles)
    profile: Any  # castex.export.profiles.ExportProfile
    metadata: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # what an exporter could not keep (export.json, the log)
    # the node / mesh / OBJ object names each exporter actually wrote (export.json ``names``): the input's tree's
    # where it has one, else the ``export.names`` templates
    written_names: dict[str, list[str | None]] = field(default_factory=dict)
    _geometry: dict[str, "np.ndarray"] | None = field(default=None, repr=False)
    _files: dict[str, Path] | None = field(default=None, repr=False)

    @property
    def sets(self) -> list["PBRMaps"]:
        """The ``M`` texture sets ``[S, S, C]``, one per material slot (views of ``maps``)."""
        return split_material_maps(self.maps, len(self.names.slots))

    @property
    def geometry(self) -> dict[str, "np.ndarray"]:
        """Positions/normals/tangents/uvs/faces in the artist's frame (computed once)."""
        if self._geometry is None:
            self._geometry = export_geometry(self.mesh)
        return self._geometry

    @property
    def files_written(self) -> dict[str, Path]:
        """The texture files :meth:`map_files` wrote so far ({} before its first call)."""
        return dict(self._files or {})

    def map_files(self) -> dict[str, Path]:
        """The profile's texture files under ``out_dir/textures`` by key, written on first use (maps and OBJ share them)."""
        if self._files is None:
            self._files = write_context_maps(self)
        return self._files
