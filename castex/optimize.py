"""The SDS texture-optimization loop shared by stage I, stage II and refine.

One step (DESIGN §4): sample a batch of cameras, a light rotation and a
background colour per view; render the maps being optimized; (stage II) render
the *frozen* condition maps with the same cameras and light; ask the guidance
plugin for an SDS loss; step Adam (castex.texture_adam: small state, fused into
backward) + StepLR; project the maps back onto their
valid range. Everything random comes from one seeded ``torch.Generator`` whose
state is checkpointed, so a run killed and resumed from a checkpoint ends with
the same maps as an uninterrupted one.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import torch

from . import __version__, interrupt
from .config import OptimConfig, OptimizerConfig, RenderConfig, Stage2Config
from .errors import StageError
from .log import ProgressLog, progress_bar
from .textures import MAP_NAMES, PBRMaps, linear_to_srgb
from .camera import orbit_cameras, sample_training_cameras
from .io import read_json, sha256_file, write_bytes_atomic, write_json_atomic
from .render.encoding import guidance_render_settings, to_guidance
from .texture_adam import TextureAdam
from .images import write_image
from .guidance.prompts import label_azimuth

if TYPE_CHECKING:
    from .texture_adam import TextureAdam

log = logging.getLogger(__name__)


@dataclass
class ViewBatch:
    """One step's views: cameras plus per-view light rotation and background.

    light_rotation_deg: ``[B]`` rotation of the environment about +Y;
    background: ``[B, 3]`` linear RGB composited behind the object.
    """

    cameras: Any  # castex.camera.Cameras
    light_rotation_deg: torch.Tensor
    background: torch.Tensor

    def to(self, device: torch.device) -> "ViewBatch":
        return ViewBatch(self.cameras.to(device), self.light_rotation_deg.to(device), self.background.to(device))


def sample_views(n: int, render_cfg: RenderConfig, generator: torch.Generator) -> ViewBatch:
    """The paper's training distribution of views (cameras, light rotation, background)."""
    cameras = sample_training_cameras(n, render_cfg, generator)
    if render_cfg.rotate_light:
        rotation = torch.rand(n, generator=generator) * 360.0
    else:
        rotation = torch.zeros(n)
    if render_cfg.random_background:
        background = torch.rand(n, 3, generator=generator)
    else:
        background = torch.ones(n, 3)
    return ViewBatch(cameras, rotation, background)


def condition_views(views: ViewBatch, cfg: OptimConfig, render_cfg: RenderConfig,
                    generator: torch.Generator) -> ViewBatch:
    """The views of stage II's frozen-maps condition render: the step's own (``condition_background:
    shared``), or the same cameras and light with a background of its own (``own``, the public code:
    its condition render draws a fresh random colour), drawn from ``generator`` like the step's."""
    if getattr(cfg, "condition_background", "shared") != "own" or not render_cfg.random_background:
        return views
    n = len(views.cameras)
    background = torch.rand(n, 3, generator=generator).to(views.background.device, views.background.dtype)
    return ViewBatch(views.cameras, views.light_rotation_deg, background)


def preview_views(n: int, render_cfg: RenderConfig, elevation_deg: float = 15.0) -> ViewBatch:
    """Fixed, evenly spaced views for previews (white background, unrotated light)."""
    azimuth = torch.arange(n, dtype=torch.float32) * (360.0 / n)
    cameras = orbit_cameras(azimuth, torch.full((n,), elevation_deg), radius=render_cfg.radius, fov_deg=render_cfg.fov_deg)
    return ViewBatch(cameras, torch.zeros(n), torch.ones(n, 3))


# --- checkpoints ---------------------------------------------------------------
# step_NNNNNN.safetensors: the maps ("maps.<name>"), Adam's moments ("adam.<i>.<key>") and the RNG state;
# step_NNNNNN.json, written last: step, run key, scheduler, optimizer hyper-parameters, history and the
# sha256 of the tensors file. Nothing here is ever unpickled (DESIGN §2): a checkpoint whose JSON does not
# parse, names another run key or whose tensors file has another hash is ignored.
CHECKPOINT_KEEP = 2
CHECKPOINT_FORMAT = "castex-checkpoint/1"


@dataclass
class Checkpoint:
    step: int  # number of finished steps
    maps: dict[str, torch.Tensor]
    optimizer: dict
    scheduler: dict
    generator: torch.Tensor
    bad_steps: int
    run_key: str
    history: list[dict] = field(default_factory=list)

    def save(self, directory: Path) -> Path:
        """Write ``step_NNNNNN.safetensors`` then ``step_NNNNNN.json`` (the commit); → the JSON path."""
        from safetensors.torch import save as st_save

        stem = directory / f"step_{self.step:06d}"
        tensors = {f"maps.{n}": t.detach().cpu().contiguous() for n, t in self.maps.items()}
        tensors["rng"] = self.generator.detach().cpu().contiguous()
        state_keys: dict[str, list[str]] = {}
        for i, st in self.optimizer.get("state", {}).items():
            state_keys[str(i)] = sorted(st)
            for k, v in st.items():
                tensors[f"adam.{i}.{k}"] = torch.as_tensor(v).detach().cpu().contiguous()
        write_bytes_atomic(stem.with_suffix(".safetensors"), st_save(dict(sorted(tensors.items()))))
        write_json_atomic(stem.with_suffix(".json"), {
            "format": CHECKPOINT_FORMAT, "castex_version": __version__, "step": self.step, "run_key": self.run_key,
            "bad_steps": self.bad_steps, "scheduler": self.scheduler,
            "param_groups": self.optimizer.get("param_groups", []), "state_keys": state_keys,
            "history": self.history, "tensors_sha256": sha256_file(stem.with_suffix(".safetensors")),
        })
        for old in sorted(directory.glob("step_*.json"))[:-CHECKPOINT_KEEP]:
            old.with_suffix(".safetensors").unlink(missing_ok=True)
            old.unlink(missing_ok=True)
        return stem.with_suffix(".json")

    @classmethod
    def read(cls, path: Path, run_key: str) -> "Checkpoint":
        """The checkpoint committed by ``path`` (its JSON); ValueError unless it is intact and for ``run_key``."""

        from safetensors.torch import load_file

        meta = read_json(path)
        if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
            raise ValueError("not a castex checkpoint")
        if meta.get("run_key") != run_key:
            raise LookupError("written by a different configuration or inputs")
        tensors_path = Path(path).with_suffix(".safetensors")
        if sha256_file(tensors_path) != meta["tensors_sha256"]:
            raise ValueError("tensors file does not match its checkpoint record")
        t = load_file(str(tensors_path))
        state = {int(i): {k: t[f"adam.{i}.{k}"] for k in keys} for i, keys in meta["state_keys"].items()}
        return cls(step=int(meta["step"]), maps={n: t[f"maps.{n}"] for n in MAP_NAMES},
                   optimizer={"state": state, "param_groups": meta["param_groups"]}, scheduler=meta["scheduler"],
                   generator=t["rng"], bad_steps=int(meta["bad_steps"]), run_key=run_key,
                   history=list(meta["history"]))

    @classmethod
    def latest(cls, directory: Path, run_key: str) -> "Checkpoint | None":
        """The newest intact checkpoint written for ``run_key`` (others are ignored, never executed)."""
        for path in sorted(directory.glob("step_*.json"), reverse=True):
            try:
                return cls.read(path, run_key)
            except LookupError:
                log.info("ignoring checkpoint %s from a different configuration", path)
            except Exception as exc:  # noqa: BLE001 - anything unreadable is ignored, the stage recomputes
                log.warning("ignoring unreadable checkpoint %s: %s: %s", path, type(exc).__name__, exc)
        return None


@dataclass
class OptimizationResult:
    maps: PBRMaps
    steps: int
    resumed_from: int | None
    skipped_steps: int
    seconds: float
    history: list[dict]


def _checkpoint_mismatch(ckpt: "Checkpoint", params: dict[str, torch.Tensor], generator: torch.Generator) -> str:
    """Why ``ckpt`` cannot be restored into these maps and this generator ("" when it can): shapes and dtypes
    of every map ``[H, W, C]`` and of the RNG state, and a usable step count."""
    problems = []
    for n, p in params.items():
        t = ckpt.maps.get(n)
        if t is None or tuple(t.shape) != tuple(p.shape) or not t.is_floating_point():
            got = "missing" if t is None else f"{tuple(t.shape)} {t.dtype}"
            problems.append(f"map {n} is {got}, the stage's is {tuple(p.shape)}")
    rng = generator.get_state()
    if tuple(ckpt.generator.shape) != tuple(rng.shape) or ckpt.generator.dtype != rng.dtype:
        problems.append(f"RNG state is {tuple(ckpt.generator.shape)} {ckpt.generator.dtype}")
    if ckpt.step < 0:
        problems.append(f"step {ckpt.step} is negative")
    return "; ".join(problems)


def guidance_gbuffer(renderer, views: ViewBatch, resolution: int, stage_1: bool = False):
    """The one visibility pass of a step's views, at the size and supersampling the guidance render uses
    (shared by the current maps' render and stage II's frozen-condition render)."""
    size, ss, _ = guidance_render_settings(resolution, renderer.cfg, stage_1)
    return renderer.rasterize(views.cameras, size, ss)


def _render_for_guidance(renderer, maps: PBRMaps, views: ViewBatch, resolution: int,
                         stage_1: bool = False, gbuffer=None) -> torch.Tensor:
    """``[B, 3, H, W]`` what the guidance sees (size, LOD bias and encoding: castex.render.encoding);
    ``gbuffer``: :func:`guidance_gbuffer` of the same views, else rasterized here."""
    rcfg = renderer.cfg
    size, ss, bias = guidance_render_settings(resolution, rcfg, stage_1)
    out = renderer.render(maps, views.cameras, size, light_rotation_deg=views.light_rotation_deg,
                          background=views.background, supersample=ss, lod_bias=bias, gbuffer=gbuffer)
    return to_guidance(out.rgb, rcfg.model_input, rcfg.clamp_model_input)


def make_texture_optimizer(params: list[torch.Tensor], lr: float, cfg: "OptimizerConfig | None" = None
                           ) -> "TextureAdam | torch.optim.Adam":
    """The optimizer of every texture stage (``cfg``: OptimConfig.optimizer; None: its defaults).

    texture-adam: Adam whose state stays small at 4K (castex.texture_adam), ``fused``: each map is
    updated as soon as backward finishes its gradient, so only one map's gradient exists at a time;
    ``optimizer.step()`` afterwards has nothing left to do. adam: torch.optim.Adam, as the public code.
    """
    cfg = cfg or OptimizerConfig()
    if cfg.name == "adam":
        return torch.optim.Adam(params, lr=lr)
    return TextureAdam(params, lr=lr, fused=True, block=2 if cfg.second_moment == "block2" else 1,
                       v_dtype=getattr(torch, cfg.second_moment_dtype) if cfg.second_moment == "texel" else torch.float32)


def _gradients_finite(optimizer) -> bool:
    """After backward: True unless a gradient was non-finite (TextureAdam records and skips those maps;
    torch.optim.Adam still holds its gradients, which are checked here)."""
    if hasattr(optimizer, "nonfinite"):
        return not optimizer.nonfinite
    return all(bool(torch.isfinite(p.grad).all()) for g in optimizer.param_groups for p in g["params"]
               if p.grad is not None)


def write_preview(renderer, maps: PBRMaps, views: ViewBatch, resolution: int, path: Path) -> Path:
    """Render ``views`` side by side into one sRGB PNG."""
    with torch.no_grad():
        out = renderer.render(maps, views.cameras, resolution,
                              light_rotation_deg=views.light_rotation_deg, background=views.background)
    rgb = linear_to_srgb(out.rgb.clamp(0, 1))  # [B, H, W, 3]
    strip = torch.cat(list(rgb), dim=1)  # [H, B*W, 3]
    image = (strip.cpu().numpy() * 255.0 + 0.5).clip(0, 255).astype(np.uint8)
    return write_image(path, image, color=True)


def optimize_textures(
    *,
    renderer,
    guidance: Callable[..., Any],
    embeddings,
    init_maps: PBRMaps,
    cfg: OptimConfig,
    render_cfg: RenderConfig,
    stage_dir: Path,
    seed: int,
    run_key: str,
    condition_maps: PBRMaps | None = None,
    resume: bool = True,
    progress: bool = True,
    stage_name: str = "stage",
    progress_label: str | None = None,
) -> OptimizationResult:
    """Optimize ``init_maps`` with SDS; checkpoint and preview into ``stage_dir``.

    ``run_key`` identifies the configuration + inputs: checkpoints written under
    another key are never resumed from. ``condition_maps`` (stage II) are rendered
    with the same views as the condition images and never receive gradients.
    """
    device = renderer.device
    ckpt_dir = stage_dir / "checkpoints"
    preview_dir = stage_dir / "previews"
    ckpt_dir.mkdir(parents=True, exist_ok=True)

    generator = torch.Generator(device="cpu").manual_seed(int(seed))
    params = {n: t.detach().to(device=device, dtype=torch.float32).clone() for n, t in init_maps.tensors().items()}
    trainable = [n for n in MAP_NAMES if n in cfg.train_maps]
    for n in trainable:
        params[n].requires_grad_(True)
    maps = PBRMaps(**params)
    optimizer = make_texture_optimizer([params[n] for n in trainable], cfg.lr, cfg.optimizer)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
    if condition_maps is not None:
        condition_maps = condition_maps.to(device=device, dtype=torch.float32).detach()

    start, bad_steps, history, resumed_from = 0, 0, [], None
    if resume:
        ckpt = Checkpoint.latest(ckpt_dir, run_key)
        if ckpt is not None and (mismatch := _checkpoint_mismatch(ckpt, params, generator)):
            # a forged or foreign checkpoint (its record may be intact): ignored, never copied half-way
            log.warning("%s: ignoring checkpoint at step %d: %s; the stage recomputes from step 0",
                        stage_name, ckpt.step, mismatch)
            ckpt = None
        if ckpt is not None:
            try:
                optimizer.load_state_dict(ckpt.optimizer)
            except (ValueError, KeyError, TypeError, RuntimeError) as exc:  # e.g. plain-Adam state from an older castex
                log.warning("%s: checkpoint at step %d has incompatible optimizer state (%s); starting over",
                            stage_name, ckpt.step, exc)
                ckpt = None
                # load_state_dict may have replaced part of the state before refusing: start from fresh objects,
                # unhooking the refused one first (its hooks would take the maps' gradients) and with the
                # configured optimizer (not the default one)
                if isinstance(optimizer, TextureAdam):
                    optimizer.remove_hooks()
                optimizer = make_texture_optimizer([params[n] for n in trainable], cfg.lr, cfg.optimizer)
                scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
        if ckpt is not None:
            with torch.no_grad():
                for n in MAP_NAMES:
                    params[n].copy_(ckpt.maps[n].to(device))
            scheduler.load_state_dict(ckpt.scheduler)
            generator.set_state(ckpt.generator)
            start, bad_steps, history, resumed_from = ckpt.step, ckpt.bad_steps, ckpt.history, ckpt.step
            log.info("%s: resuming from checkpoint at step %d/%d", stage_name, start, cfg.steps)
    if start == 0:  # a fresh run: previews of an earlier one (other steps, preview_every) are not of these maps
        for stale in preview_dir.glob("step_*.png"):
            stale.unlink(missing_ok=True)

    stage_1 = not isinstance(cfg, Stage2Config)
    fixed_views = preview_views(cfg.preview_views, render_cfg).to(device)
    preview_res = max(cfg.resolution, 128)
    t0 = time.perf_counter()
    bar = progress_bar(cfg.steps, progress_label or stage_name, initial=start, enabled=progress)
    progress_log = ProgressLog(log, stage_name, cfg.steps, start)  # every 10 % / 30 s, for the Prefect UI

    def save_checkpoint(done: int) -> Path:
        return Checkpoint(done, {n: params[n].detach().cpu().clone() for n in MAP_NAMES}, optimizer.state_dict(),
                          scheduler.state_dict(), generator.get_state(), bad_steps, run_key, history).save(ckpt_dir)

    for step in range(start, cfg.steps):
        if interrupt.requested():  # SIGINT/SIGTERM: stop at this step boundary, resumable (castex.interrupt)
            bar.close()
            raise interrupt.interrupted(stage_name, step, cfg.steps, save_checkpoint(step) if step > start else "kept")
        if interrupt.past_deadline():  # orchestration.stage_timeout_s: same safe point, resumable
            bar.close()
            raise interrupt.timed_out(step, cfg.steps, save_checkpoint(step) if step > start else "kept")
        frac = step / max(cfg.steps - 1, 1)
        views = sample_views(cfg.views_per_step, render_cfg, generator).to(device)
        # one visibility pass per view serves the current maps and the frozen condition (stage II)
        gbuffer = guidance_gbuffer(renderer, views, cfg.resolution, stage_1)
        images = _render_for_guidance(renderer, maps, views, cfg.resolution, stage_1, gbuffer)
        condition = None
        if condition_maps is not None:
            with torch.no_grad():
                condition = _render_for_guidance(renderer, condition_maps, condition_views(views, cfg, render_cfg, generator),
                                                 cfg.resolution, stage_1, gbuffer)
        prompt_azimuth = label_azimuth(views.cameras.azimuth_deg, cfg.guidance.view_prompts, generator,
                                       views.light_rotation_deg, cfg.guidance.view_prompt_turn)
        out = guidance(images, embeddings, prompt_azimuth, views.cameras.elevation_deg, frac,
                       condition=condition, views=views, generator=generator)
        optimizer.zero_grad(set_to_none=True)
        loss = out.loss
        finite = bool(torch.isfinite(loss))
        if finite:
            loss.backward()  # the fused optimizer applies each finite map gradient here
            finite = _gradients_finite(optimizer)
        if not finite:
            bad_steps += 1
            log.warning("%s step %d: non-finite loss or gradient, step skipped (%d in a row)", stage_name, step, bad_steps)
            if bad_steps >= cfg.max_bad_steps:
                bar.close()
                raise StageError(
                    f"{stage_name}: {bad_steps} consecutive steps with NaN/inf loss or gradients (last at step {step})",
                    path=stage_dir,
                    hint="lower the learning rate or the CFG scale; a checkpoint before the failure is kept",
                )
            optimizer.zero_grad(set_to_none=True)
        else:
            bad_steps = 0
            optimizer.step()
            maps.project_(trainable, cfg.normal_projection)  # frozen maps stay exactly as given (an asset's own normals)
        scheduler.step()
        record = {**{k: float(v) for k, v in (out.diagnostics or {}).items() if isinstance(v, (int, float))},
                  "step": step + 1, "loss": float(loss.detach()) if finite else math.nan}
        history.append(record)
        bar.update(1)
        bar.set_postfix(loss=f"{record['loss']:.4g}", t=record.get("t", "-"))
        done = step + 1
        progress_log.update(done, record["loss"], record.get("t"))
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            save_checkpoint(done)
        if done % cfg.preview_every == 0:
            write_preview(renderer, maps, fixed_views, preview_res, preview_dir / f"step_{done:06d}.png")
    bar.close()
    write_preview(renderer, maps, fixed_views, preview_res, preview_dir / "final.png")
    return OptimizationResult(maps.detach(), cfg.steps, resumed_from,
                              sum(1 for h in history if math.isnan(h["loss"])), time.perf_counter() - t0, history)
