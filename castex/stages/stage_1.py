"""Stage I: optimize explicit PBR maps from gray against IF stage I at 64² (DESIGN §4)."""

from __future__ import annotations

from pathlib import Path

from ..config import CastexConfig
from .texturing import initial_maps, run_optimization_stage


def run(uv_mesh: Path, embeddings: Path, light: Path, cfg: CastexConfig, out_dir: Path, *,
        resume: bool = True, progress: bool = True, run_key: str | None = None,
        asset: str | None = None) -> dict[str, str]:
    """Files in (``mesh/uv.npz``, ``prompt/embeddings.pt``, ``light/light.pt``) → ``stage_1/maps.pt``."""
    init = initial_maps(uv_mesh, cfg)  # one set per material, side by side
    return run_optimization_stage(
        "stage_1", 1, uv_mesh=uv_mesh, embeddings=embeddings, light=light, init_maps=init,
        condition_maps=None, opt_cfg=cfg.stage_1, cfg=cfg, out_dir=out_dir, resume=resume, progress=progress, run_key=run_key,
        asset=asset,
    )


def node(inputs: dict[str, Path], cfg: CastexConfig, out_dir: Path, params: dict) -> dict[str, str]:
    """DAG entry point (castex.stages.dag); ``params["run_key"]`` guards the checkpoints."""
    return run(inputs["uv_mesh"], inputs["embeddings"], inputs["light"], cfg, out_dir,
               resume=params.get("resume", True), progress=params.get("progress", True), run_key=params.get("run_key"),
               asset=params.get("asset_id"))  # the progress bar names the asset (a batch runs many)
