"""``report.html`` for one run and ``index.html`` for a library run.

The report is built from what the run folder holds — ``manifest.json``,
``export.json``, ``textures/``, ``previews/``, ``asset.glb`` — so it can be
regenerated at any time (``write_report(run_dir)``). Everything it shows is
referenced relatively, and the interactive viewer (``<model-viewer>``, vendored
from npm ``@google/model-viewer``, see ``castex/export/vendor/README.md``) is
copied next to it into ``report_files/``: the page works offline, from a
``file://`` URL or any static web server, with no CDN.

Browsers refuse ``fetch()`` on ``file://`` pages, which is how the viewer loads a
model, so the GLB is also embedded as a ``data:`` URL in
``report_files/asset.glb.js`` (a plain script, which file:// pages may load);
over http(s) the page loads ``asset.glb`` itself. HTML is rendered with Jinja2,
autoescaped.
"""

from __future__ import annotations

import base64
import json
import re
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import jinja2

from .. import __version__
from ..io import read_json, write_bytes_atomic, write_text_atomic
from .manifest import MANIFEST_NAME, stage_cost, timing
from ..stages.dag import STAGES
from .loss_plot import plot_loss_curve_once
from ..io import read_glb_json
from ..camera import eval_cameras
from ..qa import FLAGS, LEVELS, QA_REPORT, read_flags

TEMPLATES = Path(__file__).parent / "templates"
VENDOR = Path(__file__).parent / "vendor"
VIEWER_JS = "model-viewer-umd.min.js"
ASSET_DIR = "report_files"

_MAP_NOTES = {
    "albedo": "base colour, sRGB",
    "roughness": "linear",
    "metallic": "linear",
    "normal": "tangent space",
    "orm": "R occlusion, G roughness, B metallic",
    "metallic_smoothness": "R metallic, G occlusion, A smoothness (Unity URP)",
    "mask": "R metallic, G occlusion, B detail mask, A smoothness (Unity HDRP)",
}


def _env() -> jinja2.Environment:
    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)),
                              autoescape=jinja2.select_autoescape(["html"]), undefined=jinja2.StrictUndefined)


def _human_bytes(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (dict, list)):
        return json.dumps(v)
    return "" if v is None else str(v)


def _read(path: Path) -> dict[str, Any]:
    try:
        return read_json(path) if path.is_file() else {}
    except (OSError, ValueError):
        return {}


def copy_viewer(dest_dir: Path) -> Path:
    """Copy the vendored viewer script and its licences into ``dest_dir``; return the script path."""
    dest_dir.mkdir(parents=True, exist_ok=True)
    for src in VENDOR.iterdir():
        if src.name == VIEWER_JS or src.name.startswith("LICENSE"):
            dst = dest_dir / src.name
            if not dst.is_file() or dst.stat().st_size != src.stat().st_size:
                write_bytes_atomic(dst, src.read_bytes())
    return dest_dir / VIEWER_JS


def _stage_rows(stages: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    for name, info in stages.items():
        info = info if isinstance(info, dict) else {"status": info}
        status = str(info.get("status", ""))
        # the cost of the result (a cached stage: the seconds of the run that produced it, issue #26)
        secs = stage_cost(info)
        secs = info.get("duration_s") if secs is None else secs
        notes = ", ".join(f"{k}={_fmt(v)}" for k, v in info.items()
                          if k not in ("status", "seconds", "cost_seconds", "duration_s", "error", "key")
                          and not isinstance(v, (dict, list)))
        if isinstance(info.get("seconds"), (int, float)) and info.get("seconds") != secs:
            notes = ", ".join(filter(None, [f"this run {_fmt(info['seconds'])} s", notes]))
        css = "ok" if status in ("ok", "cached", "completed", "done") else "failed" if status == "failed" else ""
        rows.append({"name": name, "status": status, "seconds": _fmt(secs), "notes": notes, "css": css,
                     "value": float(secs) if isinstance(secs, (int, float)) else 0.0,
                     "error": str(info.get("error") or "") if status == "failed" else ""})
    longest = max((r["value"] for r in rows), default=0.0)
    for r in rows:  # bar length: share of the longest stage
        r["bar"] = round(100.0 * r["value"] / longest, 1) if longest > 0 else 0.0
    return rows


def _inside(path: str | Path | None, run_dir: Path) -> str | None:
    """``path`` (absolute, or relative to ``run_dir``) relative to ``run_dir`` when it is an existing file
    inside it, else None: the report refers only to files of its own folder."""
    if not path:
        return None
    p = Path(path)
    p = p if p.is_absolute() else run_dir / p
    try:
        rel = p.resolve().relative_to(run_dir.resolve())
    except (ValueError, OSError):
        return None
    return rel.as_posix() if (run_dir / rel).is_file() else None


def run_outputs(run_dir: Path, export: dict[str, Any] | None = None,
                manifest: dict[str, Any] | None = None) -> dict[str, str]:
    """``{output key: path relative to run_dir}`` of the export's files that exist in the folder.

    Keys are the export stage's output names (``glb``, ``obj``, ``albedo``, ``orm``, ``contact_sheet``,
    ...), from ``export.json``'s ``outputs`` and the manifest's ``outputs`` (the same names; its paths
    are relative, so they still hold after the run folder was moved); file names are never assumed.
    A path outside the folder is not shown.
    """
    run_dir = Path(run_dir)
    export = _read(run_dir / "export.json") if export is None else export
    manifest = _read(run_dir / MANIFEST_NAME) if manifest is None else manifest
    out: dict[str, str] = {}
    for source in (manifest.get("outputs"), export.get("outputs")):  # export.json wins where both hold
        for key, rec in (source if isinstance(source, dict) else {}).items():
            rel = _inside(rec.get("path") if isinstance(rec, dict) else rec, run_dir)
            if rel is not None:
                out[str(key)] = rel
    return out


_NOT_MAPS = ("contact_sheet", "turntable")
_WEB_IMAGES = (".png", ".jpg", ".jpeg")


def _map_rows(run_dir: Path, export: dict[str, Any], outputs: dict[str, str]) -> list[dict[str, str]]:
    """Texture files to show. From export.json's ``materials`` (every slot's files by profile key; the names
    depend on the asset id, the profile and the slots), else by output key: the known keys in order, then
    the other images the export named next to them or under a key extending a known one."""
    materials = export.get("materials")
    if isinstance(materials, list) and materials:
        rows = []
        for mat in materials:
            for key, rel in ((mat.get("maps") or {}) if isinstance(mat, dict) else {}).items():
                rel = _inside(rel, run_dir)
                if rel is not None and rel.lower().endswith(_WEB_IMAGES):
                    label = key if len(materials) == 1 else f"{key} · {mat.get('slot')}"
                    rows.append({"name": label, "path": rel, "note": _MAP_NOTES.get(key, "")})
        return rows
    rows = [{"name": k, "path": outputs[k], "note": note} for k, note in _MAP_NOTES.items() if k in outputs]
    shown = {r["name"] for r in rows}
    folders = {Path(r["path"]).parent for r in rows}
    for key, rel in sorted(outputs.items()):
        if key in shown or key in _NOT_MAPS or not rel.lower().endswith(_WEB_IMAGES):
            continue
        base = next((n for n in _MAP_NOTES if key.startswith(n + "_")), None)
        if base is not None or Path(rel).parent in folders:
            rows.append({"name": key, "path": rel, "note": _MAP_NOTES[base] if base else ""})
    return rows


_PREVIEW_STEP = re.compile(r"step_(\d+)\.png")


def optimization_stages(run_dir: Path, stages: dict[str, Any]) -> list[dict[str, Any]]:
    """Per optimization stage the run has (``<stage>/<stage>.json`` with a ``history``, in DAG order):
    its report numbers, its previews in step order and its loss curve, drawn into ``report_files/``."""
    out = []
    for name in STAGES:
        if stages and name not in stages:  # a folder left by an earlier run with other stages on
            continue
        report = _read(run_dir / name / f"{name}.json")
        history = report.get("history")
        if not isinstance(history, list):
            continue
        steps = report.get("steps") if isinstance(report.get("steps"), int) else None
        previews = []
        pdir = run_dir / name / "previews"
        if pdir.is_dir():
            for f in pdir.glob("step_*.png"):
                m = _PREVIEW_STEP.fullmatch(f.name)
                if m and (steps is None or int(m.group(1)) <= steps):
                    previews.append({"step": int(m.group(1)), "path": f"{name}/previews/{f.name}",
                                     "label": f"step {int(m.group(1))}"})
            previews.sort(key=lambda p: p["step"])
            if (pdir / "final.png").is_file():
                previews.append({"step": steps, "path": f"{name}/previews/final.png",
                                 "label": f"final (step {steps})" if steps is not None else "final"})
        curve_rel = f"{ASSET_DIR}/loss_{name}.png"
        curve = plot_loss_curve_once(history, run_dir / curve_rel, run_dir / ".castex" / "report" / f"loss_{name}.json",
                                     title=f"{name}: loss per step")
        stage = stages.get(name) if isinstance(stages.get(name), dict) else {}
        facts = [(k, _fmt(report[k])) for k in ("steps", "resumed_from_step", "skipped_steps", "final_loss",
                                                 "seconds", "guidance", "model_id", "resolution", "views_per_step",
                                                 "device") if report.get(k) is not None]
        if stage.get("status"):
            facts.insert(0, ("status in this run", str(stage["status"])))
        out.append({"name": name, "previews": previews, "facts": facts,
                    "loss_curve": curve_rel if curve is not None else None, "curve": curve})
    return out


def _light_text(light: Any) -> str | None:
    if not isinstance(light, dict):
        return None
    text = str(light.get("name") or light.get("envmap") or "")
    if isinstance(light.get("scale"), (int, float)):
        text += f" ×{light['scale']:g}"
    if light.get("sha256"):
        text += f" (sha256 {light['sha256'][:12]}…)"
    return text or None


def report_context(run_dir: Path) -> dict[str, Any]:
    """Everything ``report.html`` shows, read from the run folder (also writes the loss curves)."""
    run_dir = Path(run_dir)
    manifest = _read(run_dir / MANIFEST_NAME)
    export = _read(run_dir / "export.json")
    outputs = run_outputs(run_dir, export, manifest)
    meta = dict(export.get("metadata") or {})
    glb_rel = outputs.get("glb")
    if glb_rel and not meta:
        try:
            meta = dict(read_glb_json(run_dir / glb_rel).get("asset", {}).get("extras") or {})
        except (OSError, ValueError):
            meta = {}
    config = manifest.get("config") or export.get("config")
    config = config if isinstance(config, dict) else None
    inputs = manifest.get("inputs") if isinstance(manifest.get("inputs"), dict) else {}

    def first(*values: Any) -> Any:
        return next((v for v in values if v is not None), None)

    prompt_rec = inputs.get("prompt") if isinstance(inputs.get("prompt"), dict) else {}
    stages = manifest.get("stages") if isinstance(manifest.get("stages"), dict) else {}
    ctx: dict[str, Any] = {
        "title": str(meta.get("name") or run_dir.name),
        "prompt": first(prompt_rec.get("text"), meta.get("prompt")),
        "preset": first(manifest.get("preset"), meta.get("preset"), (config or {}).get("preset")),
        "seed": first(manifest.get("seed"), meta.get("seed"), (config or {}).get("seed")),
        "light": _light_text(inputs.get("light")),
        "status": manifest.get("status"),
        "castex_version": __version__,
        "created": manifest.get("created"),
        "glb": None, "glb_bytes": None, "obj": outputs.get("obj"), "viewer_js": None, "glb_js": None,
        "camera_orbit": front_view_orbit(),
        "maps": _map_rows(run_dir, export, outputs),
        "contact_sheet": outputs.get("contact_sheet"), "turntable": outputs.get("turntable"),
        "stages": _stage_rows(stages),
        "total_seconds": _fmt(timing(stages)["cost_s"] or 0.0) if stages else None,  # the cost of the result
        "total_this_run": _fmt(timing(stages)["this_run_s"] or 0.0) if stages else None,
        "optimization": optimization_stages(run_dir, stages),
        "metrics": [(k, _fmt(v)) for k, v in (manifest.get("metrics") or {}).items()],
        "export": export,
        "export_rows": [(k, _fmt(export[k])) for k in ("size", "gutter_texels", "island_fraction", "vertices", "faces")
                        if k in export]
                       + [(f"{k} (s)", _fmt(v)) for k, v in (export.get("timings_s") or {}).items()],
        "files": [],
        "libraries": [(k, v) for k, v in (manifest.get("libraries") or {}).items() if v],
        "config": json.dumps(config, indent=2) if config else None,
    }
    ctx["run_rows"] = [(k, _fmt(v)) for k, v in (("prompt", ctx["prompt"]), ("preset", ctx["preset"]),
                                                 ("seed", ctx["seed"]), ("light", ctx["light"]),
                                                 ("status", ctx["status"])) if v is not None]
    for kind, section in (("input", inputs), ("output", manifest.get("outputs") or {})):
        for name, rec in section.items():
            if isinstance(rec, dict) and "sha256" in rec:  # file records (the prompt is shown above)
                ctx["files"].append({"kind": kind, "name": name, "path": rec.get("path") or "",
                                     "sha": (rec.get("sha256") or "missing")[:16]})
    if glb_rel:
        assets = run_dir / ASSET_DIR
        glb = run_dir / glb_rel
        copy_viewer(assets)
        data_url = "data:model/gltf-binary;base64," + base64.b64encode(glb.read_bytes()).decode("ascii")
        write_text_atomic(assets / "asset.glb.js", f"window.CASTEX_GLB_DATA_URL = {json.dumps(data_url)};\n")
        ctx.update(glb=glb_rel, glb_bytes=_human_bytes(glb.stat().st_size), viewer_js=f"{ASSET_DIR}/{VIEWER_JS}",
                   glb_js=f"{ASSET_DIR}/asset.glb.js")
    return ctx


def front_view_orbit() -> str:
    """model-viewer's ``camera-orbit`` of the evaluation protocol's first view (its "front", DESIGN §4).

    model-viewer places the camera at r·(sin φ sin θ, cos φ, sin φ cos θ) around +Y, so θ = atan2(x, z) and
    φ = acos(y / r) of that view's eye (castex's frame, +Y up, as the GLB); the default θ = 0 looked at the
    mesh from +Z, which for the protocol's objects is their back.
    """
    import math

    x, y, z = (float(v) for v in eval_cameras(2.0).eye[0])
    r = math.sqrt(x * x + y * y + z * z)
    return f"{math.degrees(math.atan2(x, z)):.2f}deg {math.degrees(math.acos(y / r)):.2f}deg auto"


def write_report(run_dir: Path) -> Path:
    """Write ``run_dir/report.html`` (and ``run_dir/report_files/``: viewer, embedded GLB, loss curves)
    from the run folder; return its path. Works for any state of the folder: a run without stage I
    (refine), a cached or resumed run, a run whose export failed (no maps, no viewer)."""
    run_dir = Path(run_dir)
    page = _env().get_template("report.html").render(**report_context(run_dir))
    return write_text_atomic(run_dir / "report.html", page)


def _rel(path: str | Path | None, base: Path) -> str | None:
    if path is None:
        return None
    p = Path(path)
    p = p if p.is_absolute() else base / p
    try:
        return p.resolve().relative_to(base.resolve()).as_posix()
    except ValueError:
        return p.resolve().as_uri()


def _qa_cells(run: Path | None, library_dir: Path) -> dict[str, Any]:
    """The qa flags of a run folder, its worst-first sort score and its diagnostic images (castex/qa)."""
    flags = read_flags(run) if run is not None else None
    if not flags:
        return {"qa": None, "severity": 0, "qa_images": []}
    images = []
    try:
        mat = (_read(run / QA_REPORT).get("materials") or [{}])[0]
        for key in ("unseen_image", "seam_image", "shading_image"):
            name = mat.get(key)
            if isinstance(name, str) and "/" not in name and (run / "qa" / name).is_file():
                images.append({"src": _rel(run / "qa" / name, library_dir), "label": key.split("_")[0]})
    except (OSError, ValueError, TypeError, AttributeError):
        images = []
    levels = [flags[f] for f in FLAGS]
    severity = 100 * LEVELS.index(flags["overall"]) + 10 * levels.count("fail") + levels.count("warn")
    return {"qa": flags, "severity": severity, "qa_images": images}


def write_library_index(library_dir: Path, assets: list[dict], decisions: dict[str, dict] | None = None) -> Path:
    """Write ``library_dir/index.html`` listing every asset with its status; return its path.

    Each asset dict: ``name`` (or ``id``); ``status`` (``"ok"`` / ``"failed"`` / other);
    optional ``reason`` (or ``error``: why it failed), ``prompt``, ``seconds``,
    ``run_dir`` (or ``output``: its run folder; the report link, thumbnail and GLB
    link are found there) or ``report`` (a report path). Paths may be absolute or
    relative to ``library_dir``. ``decisions``: the review's ``{id: record}`` (castex/review.py); rows are
    sorted worst first (failed runs, then qa fail, warn, ok) and carry their qa flags and images.
    """
    decisions = decisions or {}
    library_dir = Path(library_dir)
    rows = []
    for a in assets:
        status = str(a.get("status", "unknown"))
        run_field = a.get("run_dir") or a.get("output")  # flows/library.py rows say "output"
        run = Path(run_field) if run_field else None
        if run is not None and not run.is_absolute():
            run = library_dir / run
        report = a.get("report") or (run / "report.html" if run is not None and (run / "report.html").is_file() else None)
        outs = run_outputs(run) if run is not None and run.is_dir() else {}
        firsts = [m["path"] for m in _map_rows(run, _read(run / "export.json"), outs)][:1] if outs else []
        thumb = next((run / r for r in [outs[k] for k in ("turntable", "contact_sheet") if k in outs] + firsts), None)
        glb = run / outs["glb"] if "glb" in outs else None
        secs = a.get("cost_seconds", a.get("seconds"))  # the cost of the result, not a cached rerun's lookup
        rows.append({
            "name": str(a.get("name") or a.get("id") or (run.name if run else "?")),
            "prompt": str(a.get("prompt") or ""),
            "status": status,
            "css": "ok" if status == "ok" else "failed" if status == "failed" else "other",
            "reason": str(a.get("reason") or a.get("error") or ""),
            "seconds": _fmt(float(secs)) if isinstance(secs, (int, float)) else "",
            "report": _rel(report, library_dir),
            "thumbnail": _rel(thumb, library_dir),
            "glb": _rel(glb, library_dir),
            "id": str(a.get("id") or a.get("name") or ""),
            "decision": (decisions.get(str(a.get("id"))) or {}).get("decision", "pending"),
            "note": (decisions.get(str(a.get("id"))) or {}).get("note", ""),
            **_qa_cells(run if run is not None and run.is_dir() else None, library_dir),
        })
        if status == "failed":
            rows[-1]["severity"] = 1000
    rows.sort(key=lambda r: -r["severity"])  # stable: manifest order among equals
    page = _env().get_template("index.html").render(qa_flags=FLAGS,
        title=library_dir.name, castex_version=__version__, assets=rows,
        created=datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        n_ok=sum(r["status"] == "ok" for r in rows), n_failed=sum(r["status"] == "failed" for r in rows),
        n_other=sum(r["status"] not in ("ok", "failed") for r in rows),
    )
    return write_text_atomic(library_dir / "index.html", page)
