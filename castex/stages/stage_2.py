"""Stage II: refine maps against the IF super-resolution model at 256².

The condition images are renders of the **frozen** input maps (stage I's, or an
external diffuse map for ``refine``) with the same camera and light as the maps
being optimized (DESIGN §1) — never of the maps being optimized.
"""

from __future__ import annotations

from pathlib import Path

from ..config import CastexConfig
from ..textures import PBRMaps
from .texturing import run_optimization_stage


def run(uv_mesh: Path, embeddings: Path, light: Path, input_maps: Path, cfg: CastexConfig, out_dir: Path, *,
        resume: bool = True, progress: bool = True, run_key: str | None = None,
        asset: str | None = None) -> dict[str, str]:
    """Files in (mesh, embeddings, light, ``stage_1/maps.pt``) → ``stage_2/maps.pt``."""
    frozen = PBRMaps.load(input_maps)
    return run_optimization_stage(
        "stage_2", 2, uv_mesh=uv_mesh, embeddings=embeddings, light=light, init_maps=frozen.clone(),
        condition_maps=frozen, opt_cfg=cfg.stage_2, cfg=cfg, out_dir=out_dir,
        extra_inputs={"input_maps": Path(input_maps)}, resume=resume, progress=progress, run_key=run_key,
        asset=asset,
    )


def node(inputs: dict[str, Path], cfg: CastexConfig, out_dir: Path, params: dict) -> dict[str, str]:
    """DAG entry point (castex.stages.dag); ``params["run_key"]`` guards the checkpoints."""
    return run(inputs["uv_mesh"], inputs["embeddings"], inputs["light"], inputs["input_maps"], cfg, out_dir,
               resume=params.get("resume", True), progress=params.get("progress", True), run_key=params.get("run_key"),
               asset=params.get("asset_id"))  # the progress bar names the asset (a batch runs many)
