"""What stage I, stage II and refine share: set-up of renderer and guidance, the
optimization call, and the stage's outputs (``maps.pt`` + a JSON report last).

Pure functions, files in → files out; no Prefect.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Callable

import torch

from .. import plugins
from ..config import CastexConfig, GuidanceConfig, OptimConfig, RenderConfig
from ..errors import InputError
from ..io import sha256_file, write_json_atomic
from ..mesh import MeshData
from ..device import resolve_device
from ..optimize import ViewBatch, optimize_textures, _render_for_guidance
from ..textures import PBRMaps, kd_from_srgb
from ..materials import join_material_maps, strip_mesh, strip_size
from ..render import Renderer
from ..mesh.load import load_mesh
from ..mesh.process import normalize_mesh
from ..cache import code_version, digest
from ..guidance.base import PromptEmbeddings
from ..render.light import EnvLight

log = logging.getLogger(__name__)


def reference_maps(mesh: MeshData, size: int | None, roughness: float, metallic: float,
                   source: str | Path) -> PBRMaps:
    """Known target maps for `reference` guidance: the mesh's base-colour texture (sRGB file →
    linear kd, resized to ``size`` if given) with constant ``roughness`` / ``metallic``.

    Several materials: each material's base colour (resized to ``size``, default the
    first one's height) side by side, the strip of :mod:`castex.materials`.
    """
    sets = mesh.texture_sets()
    names = mesh.meta.get("material_names") or []
    for m, images in enumerate(sets):
        if images.get("base_color") is None:
            which = f"material {names[m]!r} " if len(sets) > 1 and m < len(names) else ""
            raise InputError(f"{which}has no base-colour texture to use as the reference",
                             path=source, hint="give a mesh whose material has map_Kd / baseColorTexture")
    if len(sets) > 1:
        size = size or int(sets[0]["base_color"].shape[0])
    out = []
    for images in sets:
        kd = kd_from_srgb(images["base_color"], size)
        maps = PBRMaps.constant(tuple(kd.shape[:2]), roughness=roughness, metallic=metallic)
        maps.kd.copy_(kd)
        out.append(maps)
    return out[0] if len(out) == 1 else join_material_maps(out)


def reference_target_fn(gcfg: GuidanceConfig, mesh: MeshData, render_cfg: RenderConfig, light,
                        device: torch.device, stage: int = 1) -> Callable[[ViewBatch, int], torch.Tensor]:
    """Targets x* for `reference` guidance: renders of a known textured mesh, same views and light.

    Uses ``gcfg.reference_mesh`` (normalized like the preprocess stage does) or,
    when unset, the mesh being textured with its own material.
    """
    if gcfg.reference_mesh:
        ref_mesh = normalize_mesh(load_mesh(gcfg.reference_mesh))
        source: str | Path = gcfg.reference_mesh
    else:
        ref_mesh, source = mesh, mesh.meta.get("source", "the input mesh")
    ref_maps = reference_maps(ref_mesh, None, gcfg.reference_roughness, gcfg.reference_metallic, source).to(device)
    ref_renderer = Renderer(strip_mesh(ref_mesh), light, render_cfg, device)

    @torch.no_grad()
    def target(views: ViewBatch, resolution: int) -> torch.Tensor:
        # rendered, encoded and resized exactly as the renders being optimized are
        img = _render_for_guidance(ref_renderer, ref_maps, views, resolution, stage_1=stage == 1)
        if img.shape[-2:] != (resolution, resolution):
            img = torch.nn.functional.interpolate(img, size=(resolution, resolution), mode="bilinear",
                                                  antialias=True, align_corners=False)
        return img

    return target


def build_guidance(opt_cfg: OptimConfig, stage: int, device: torch.device, *, mesh: MeshData,
                   render_cfg: RenderConfig, light) -> Any:
    """The stage's guidance plugin, working at the stage's render resolution."""
    gcfg = opt_cfg.guidance
    factory = plugins.get("guidance", gcfg.name)
    kwargs: dict[str, Any] = {"resolution": opt_cfg.resolution}
    if stage == 2:
        kwargs.update(condition_resolution=opt_cfg.condition_resolution, noise_level=opt_cfg.noise_level,
                      condition_downsample=opt_cfg.condition_downsample)
    if gcfg.name == "reference":
        kwargs = {"resolution": opt_cfg.resolution,
                  "target_fn": reference_target_fn(gcfg, mesh, render_cfg, light, device, stage)}
    return factory(gcfg, stage, device, **kwargs)


def initial_maps(uv_mesh: Path, cfg: CastexConfig) -> PBRMaps:
    """DESIGN §4's constant starting maps: one ``texture.size``² set per material of the mesh,
    side by side (``[S, M·S]``, :func:`castex.materials.strip_size`)."""
    t = cfg.texture
    count = MeshData.load(uv_mesh).num_materials
    return PBRMaps.constant(strip_size(t.size, count), kd=t.init_kd, roughness=t.init_roughness,
                            metallic=t.init_metallic)


def check_maps_fit_mesh(maps: PBRMaps, mesh: MeshData, maps_path: Path | None, mesh_path: Path) -> None:
    """InputError unless ``maps`` ``[S, W]`` hold one square set per material of ``mesh`` (``W = M·S``)."""
    h, w = maps.size
    count = mesh.num_materials
    if w == count * h:
        return
    n = w // h
    sets = (f"{n} texture set{'s' if n != 1 else ''} of {h}² side by side" if w % h == 0
            else "not square texture sets")
    raise InputError(
        f"the maps are {h}×{w} ({sets}), but the mesh {mesh_path} has {count} material(s): "
        f"one {h}×{h} set per material ({h}×{count * h}) is needed",
        path=maps_path or mesh_path,
        hint="run the maps' stage again on this mesh (--no-resume), or keep unwrap.merge_materials "
             "(--merge-materials) the same as for the run that wrote them; one diffuse map for a "
             "multi-material mesh needs --merge-materials")


def stage_run_key(stage_name: str, inputs: dict[str, Path], cfg: CastexConfig, opt_cfg: OptimConfig) -> str:
    """Identifies one stage's inputs + configuration: a checkpoint is resumed only under the same key.

    The flows pass the node's cache key instead (castex.stages.dag); this is the
    key of a stage called directly, without the DAG.
    """
    payload = {
        "stage": stage_name,
        "code": code_version(("castex.stages.texturing", "castex.guidance", "castex.render")),
        "inputs": {k: sha256_file(p) for k, p in sorted(inputs.items())},
        "optim": opt_cfg.model_dump(mode="json"),
        "render": cfg.render.model_dump(mode="json"),
        "texture": cfg.texture.model_dump(mode="json"),
        "seed": cfg.seed,
    }
    return digest(payload)


def _with_frozen_pixels(result: PBRMaps, init_maps: PBRMaps, trained: list[str]) -> PBRMaps:
    """``result`` carrying the file pixels (:attr:`PBRMaps.encoded`) of every untrained map that still
    equals its initial value bit for bit (the export then writes those pixels back unchanged)."""
    keep = {}
    for name, pixels in init_maps.encoded.items():
        if name not in trained and torch.equal(getattr(result, name).cpu(), getattr(init_maps, name).cpu()):
            keep[name] = pixels
    return PBRMaps(**result.tensors(), encoded=keep)


def run_optimization_stage(
    stage_name: str,
    stage: int,
    *,
    uv_mesh: Path,
    embeddings: Path,
    light: Path,
    init_maps: PBRMaps,
    condition_maps: PBRMaps | None,
    opt_cfg: OptimConfig,
    cfg: CastexConfig,
    out_dir: Path,
    extra_inputs: dict[str, Path] | None = None,
    resume: bool = True,
    progress: bool = True,
    run_key: str | None = None,
    asset: str | None = None,
) -> dict[str, str]:
    """Shared body of stage I / stage II / refine: writes ``<stage>/maps.pt`` and ``<stage>/<stage>.json``.
    ``asset``: the asset's id, named by the progress bar (``cow · stage_1``)."""
    stage_dir = Path(out_dir) / stage_name
    report_path = stage_dir / f"{stage_name}.json"
    report_path.unlink(missing_ok=True)  # a stage is finished iff its report exists
    device = resolve_device(cfg.render.device)
    inputs = {"uv_mesh": Path(uv_mesh), "embeddings": Path(embeddings), "light": Path(light), **(extra_inputs or {})}
    run_key = run_key or stage_run_key(stage_name, inputs, cfg, opt_cfg)

    mesh = MeshData.load(uv_mesh)
    check_maps_fit_mesh(init_maps, mesh, extra_inputs.get("input_maps") if extra_inputs else None, uv_mesh)
    env = EnvLight.load(light, device=device)
    emb = PromptEmbeddings.load(embeddings, device=device)
    # one texture set per material, side by side (castex.materials): the renderer sees strip UVs
    renderer = Renderer(strip_mesh(mesh), env, cfg.render, device)
    load_started = time.perf_counter()  # ≈ 0 when the models are resident (castex.guidance.resident)
    guidance = build_guidance(opt_cfg, stage, device, mesh=mesh, render_cfg=cfg.render, light=env)
    load_seconds = time.perf_counter() - load_started
    # distinct streams per stage from one user seed
    seed = cfg.seed * 1000 + stage
    result = optimize_textures(
        renderer=renderer, guidance=guidance, embeddings=emb, init_maps=init_maps, cfg=opt_cfg,
        render_cfg=cfg.render, stage_dir=stage_dir, seed=seed, run_key=run_key,
        condition_maps=condition_maps, resume=resume, progress=progress, stage_name=stage_name,
        progress_label=f"{asset} · {stage_name}" if asset else stage_name,
    )
    maps_path = _with_frozen_pixels(result.maps, init_maps, opt_cfg.train_maps).save(stage_dir / "maps.pt")
    losses = [h["loss"] for h in result.history if h["loss"] == h["loss"]]
    write_json_atomic(report_path, {
        "stage": stage_name,
        "steps": result.steps,
        "resumed_from_step": result.resumed_from,
        "skipped_steps": result.skipped_steps,
        "seconds": round(result.seconds, 3),
        "guidance_load_seconds": round(load_seconds, 4),
        "device": str(device),
        "guidance": opt_cfg.guidance.name,
        "model_id": opt_cfg.guidance.model_id,
        "views_per_step": opt_cfg.views_per_step,
        "resolution": opt_cfg.resolution,
        "texture_size": list(result.maps.size),
        "trained_maps": list(opt_cfg.train_maps),
        "final_loss": losses[-1] if losses else None,
        "run_key": run_key,
        "history": result.history,
        "maps": str(maps_path),
    })
    return {"maps": str(maps_path), "report": str(report_path)}
