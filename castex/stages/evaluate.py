"""Evaluate stage: render a textured GLB with the paper's protocol (Blender Cycles).

File in: a GLB (``RUN/asset.glb`` or a ground-truth asset). Files out, under
``out_dir``::

    eval/views/view_00.png … view_19.png   RGBA 512², transparent background
    eval/render.json, eval/job.json, eval/blender.log   Blender's own report, job and log
    eval/studio_builtin_<sha>.hdr          only when no HDRI is configured
    eval/eval.json                         the stage report, written last

The protocol (DESIGN §4, :mod:`castex.eval.blender_render`): 20 views at
distance 1.4 around the object normalized to unit extent, 35 mm lens, HDRI at
strength 0.7, Cycles 32 samples + denoiser, 512², transparent film; the rest is
the named protocol's (``eval.protocol``: ``paper`` = the public CasTex code's
Filmic, light paths, pixel filter and import quirks, and it needs ``eval.hdri``;
``castex`` = castex's own; :data:`castex.eval.protocol.PROTOCOLS`). ``role``
(``method`` or ``reference``) picks the protocol's denoiser for that side.
FID/KID need a *set* of assets and are computed by ``castex eval`` /
:mod:`castex.eval.library` over many such folders, not here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..config import EvalConfig
from ..errors import InputError
from ..eval.blender import find_blender, job_protocol_settings, render_glb
from ..eval.protocol import check_protocol_hdri, get_protocol, load_views, resolve_hdri, view_names
from ..io import read_json, sha256_file
from . import finish_stage, start_stage
from ..cache import code_version, digest, read_record, write_record

REPORT_NAME = "eval.json"


def protocol_settings(cfg: EvalConfig, role: str = "method") -> dict[str, Any]:
    """The settings that decide what the renders look like (compared to reuse earlier renders)."""
    views, distance = load_views(cfg.views_file)
    return {
        "views": [[v.azimuth_deg, v.elevation_deg] for v in views],
        "distance": cfg.distance or distance,
        "hdri": cfg.hdri, "strength": cfg.strength, "hdri_rotation_deg": cfg.hdri_rotation_deg,
        "samples": cfg.samples, "denoise": cfg.denoise, "resolution": cfg.resolution,
    } | job_protocol_settings(get_protocol(cfg.protocol), role, cfg.view_transform)


def blender_version(cfg: EvalConfig) -> str:
    """The version of the Blender that ``cfg`` renders with (probed once per process)."""
    return find_blender(cfg.blender_executable, cfg.blender_python).version


RECORD = "evaluate-renders"  # castex.cache stage record, also written outside the flows (castex eval)


def render_key(glb: Path, cfg: EvalConfig, role: str = "method") -> str:
    """What decides the renders: the GLB's and HDRI's contents, the protocol settings for ``role``,
    the version of the Blender that renders them, this code."""
    hdri = Path(cfg.hdri).expanduser() if cfg.hdri else None
    return digest({"glb": sha256_file(glb), "protocol": protocol_settings(cfg, role),
                   "hdri": sha256_file(hdri) if hdri is not None and hdri.is_file() else str(cfg.hdri),
                   "blender": blender_version(cfg), "code": code_version((__name__,))})


def is_current(glb: Path, cfg: EvalConfig, out_dir: Path, role: str = "method") -> bool:
    """True when ``out_dir/eval`` already holds renders of this very GLB with these settings
    (protocol, role and Blender version included), untouched."""
    if not Path(glb).is_file():
        return False
    try:
        return read_record(Path(out_dir), RECORD, render_key(glb, cfg, role)) is not None
    except (OSError, ValueError, InputError):
        return False


def view_files(out_dir: Path) -> list[Path]:
    """The rendered view PNGs of a finished evaluate stage (in view order)."""
    report_path = Path(out_dir) / "eval" / REPORT_NAME
    if not report_path.is_file():
        raise InputError("no evaluation renders here (eval/eval.json missing)", path=out_dir,
                         hint="run the evaluate stage (castex eval renders what is missing)")
    rep = read_json(report_path)
    return [Path(out_dir) / "eval" / "views" / n for n in rep["views"]]


def run(glb: Path, cfg: EvalConfig, out_dir: Path, role: str = "method") -> dict:
    """Render ``glb`` from the protocol's views into ``out_dir/eval/views``.

    ``role``: ``method`` (a generated asset) or ``reference`` (ground truth); the
    ``paper`` protocol denoises them differently. Returns the stage report
    (``eval/eval.json``) with ``report`` (its path) and ``views_dir`` added; the
    report's ``hdri_warning`` says when ``paper`` ran under another HDRI than the
    public code's, ``denoiser_note`` when OIDN stood in for OptiX.
    """
    glb = Path(glb)
    protocol = get_protocol(cfg.protocol)
    hdri_warning = check_protocol_hdri(protocol, cfg.hdri)  # before any work: paper without --hdri refuses
    if not glb.is_file():
        raise InputError("GLB to evaluate not found", path=glb, hint="run the export stage first (it writes asset.glb)")
    eval_dir = Path(out_dir) / "eval"
    report_path = eval_dir / REPORT_NAME
    started = start_stage(report_path)
    views, distance = load_views(cfg.views_file)
    names = view_names(len(views))
    hdri, light = resolve_hdri(cfg.hdri, eval_dir)
    views_dir = eval_dir / "views"
    for stale in views_dir.glob("view_*.png") if views_dir.is_dir() else []:
        if stale.name not in names:
            stale.unlink()
    blender = render_glb(
        glb, views_dir, views, distance=cfg.distance or distance, hdri=hdri, strength=cfg.strength,
        hdri_rotation_deg=cfg.hdri_rotation_deg, resolution=cfg.resolution, samples=cfg.samples,
        denoise=cfg.denoise, device=cfg.device, view_transform=cfg.view_transform, names=names,
        blender_python=cfg.blender_python, timeout_s=cfg.render_timeout_s, work_dir=eval_dir,
        protocol=protocol, role=role, blender_executable=cfg.blender_executable,
    )
    body = {
        "views": names,
        "light": light,
        "builtin_light": cfg.hdri is None,
        "protocol": protocol_settings(cfg, role),
        "protocol_name": protocol.name,
        "role": role,
        "hdri_warning": hdri_warning,
        "blender": blender.get("blender"),
        "blender_kind": blender.get("blender_kind"),
        "device": blender.get("device"),
        "cycles": blender.get("cycles"),
        "denoiser_note": blender.get("denoiser_note"),
        "render_seconds": round(float(blender.get("total_s", 0.0)), 3),
        "seconds_per_view": [round(float(t), 3) for t in blender.get("render_s", [])],
        "normalize": blender.get("normalize"),
        "import": blender.get("import"),
    }
    outputs = {n: views_dir / n for n in names}
    finish_stage(report_path, "evaluate", {"glb": glb, "hdri": hdri}, outputs, started, body)
    write_record(Path(out_dir), RECORD, render_key(glb, cfg, role), {"report": report_path, "views_dir": views_dir})
    # the stage report, plus top-level paths for callers (flows hash the string values that are files)
    return read_json(report_path) | {"report": str(report_path), "views_dir": str(views_dir)}


def node(inputs: dict[str, Path], cfg, out_dir: Path, params: dict) -> dict[str, str]:
    """DAG entry point (castex.stages.dag): the stage's files (views, report)."""
    result = run(inputs["glb"], cfg.eval, out_dir)
    return {k: v for k, v in result.items() if k in ("report", "views_dir")}
