"""qa stage: reference-free quality flags of the exported asset (issue #22, :mod:`castex.qa`).

Files in: the export stage's ``asset.glb`` and the training light (``light/light.pt``).
Files out, under ``out_dir/qa``::

    qa.json                         flags (ok/warn/fail), metrics per material, thresholds, seconds
    unseen[_<slot>].png             UV layout: texels no coverage view samples in magenta
    seams[_<slot>].png              albedo with the UV cuts drawn, the worst 5 % in red
    shading[_<slot>].png            irradiance × ambient occlusion per seen texel (what baked lighting is compared to)

The coverage views are ``qa.views`` draws from the training camera distribution
(``render.radius``, ``radius_scale``, ``elevation_deg``, ``azimuth_deg``, ``fov_deg``)
with ``qa.seed``. The same checks run on any GLB with ``castex qa ASSET.glb``.
"""

from __future__ import annotations

from pathlib import Path

from ..render.light import EnvLight
from ..qa import check_asset


def run(glb: Path, light_path: Path | None, cfg, out_dir: Path) -> dict[str, Path]:
    """→ {"report": out_dir/qa/qa.json}; ``cfg`` is the whole (projected) CastexConfig."""
    folder = Path(out_dir) / "qa"
    (folder / "qa.json").unlink(missing_ok=True)  # not done until the new report is written
    light = EnvLight.load(light_path) if light_path is not None else EnvLight.default(scale=cfg.render.envmap_scale)
    check_asset(glb, light, cfg.qa, cfg.render, folder, cfg.mesh.target_extent)
    return {"report": folder / "qa.json"}


def node(inputs: dict[str, Path], cfg, out_dir: Path, params: dict) -> dict[str, Path]:
    """DAG entry point (castex.stages.dag)."""
    return run(inputs["glb"], inputs.get("light"), cfg, out_dir)
