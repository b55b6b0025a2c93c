"""``castex eval``: protocol renders of run folders and references, FID/KID, the results table.

Each positional argument is one *method* (one table row): a run folder (it holds
``asset.glb``) or a library folder (sub-folders that are run folders, as
``castex batch`` writes them). What is not rendered yet (or was rendered from a
different GLB or with other settings) is rendered with the evaluate stage; the
rest is reused.

``--reference`` is a folder of ground-truth GLB/glTF files (searched
recursively, e.g. an Objaverse ``glbs/`` folder or the ``reference/`` folder of
symlinks that :mod:`castex.eval.objaverse` writes), rendered the same way under
``OUT/reference/<name>/``; or a folder of already-rendered images (PNG/JPEG,
directly or one level of sub-folders). FID/KID of a method compare all its view
renders with all reference view renders — distribution against distribution, as
in the paper.

Runtime per object is read from each run's ``manifest.json`` (sum of the
recorded stage seconds, ``evaluate`` excluded) and averaged over the method's
objects.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable, Sequence

import yaml

from ..config import EvalConfig
from ..errors import InputError
from ..export.manifest import timing
from ..log import progress_bar
from ..io import read_json, write_json_atomic
from ..stages import evaluate
from .metrics import IMAGE_SUFFIXES, build_extractor, features_of_files, fid_kid_from_features
from .prepare import method_inputs
from .protocol import check_protocol_hdri, get_protocol
from .runs import Asset, find_run_assets  # noqa: F401  (Asset: read from here too)
from .table import Row, guidance_size, write_tables

MESH_SUFFIXES = (".glb", ".gltf")


def runtime_seconds(run_dir: Path) -> float | None:
    """What the run's result cost in its stages (``manifest.json``: each stage's cost of the result, so a
    cached rerun still counts the seconds of the run that produced it), ``evaluate`` excluded; None if unknown."""
    path = Path(run_dir) / "manifest.json"
    if not path.is_file():
        return None
    try:
        stages = read_json(path).get("stages") or {}
        return timing(stages, exclude=("evaluate",))["cost_s"]
    except (ValueError, TypeError, KeyError, AttributeError):
        return None


def run_size(run_dir: Path) -> str:
    """Guidance model size(s) from the run's ``config.yaml`` (stage II only when enabled)."""
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        return "—"
    try:
        cfg = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        ids = []
        for stage in ("stage_1", "stage_2"):
            sec = cfg.get(stage) or {}
            if sec.get("enabled", True):
                ids.append((sec.get("guidance") or {}).get("model_id"))
        return guidance_size(ids)
    except (yaml.YAMLError, AttributeError):
        return "—"


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def ensure_rendered(glb: Path, run_dir: Path, cfg: EvalConfig, log: Callable[[str], None] = _log,
                    role: str = "method") -> list[Path]:
    """Render ``glb`` into ``run_dir/eval`` unless current renders are there; → the view files."""
    if evaluate.is_current(glb, cfg, run_dir, role):
        return evaluate.view_files(run_dir)
    log(f"rendering {glb} ({cfg.protocol} protocol, {cfg.samples} spp, {cfg.resolution}²) ...")
    rep = evaluate.run(glb, cfg, run_dir, role)
    log(f"  {len(rep['views'])} views in {rep['render_seconds']:.1f} s on {rep['device']} (Blender {rep['blender']})")
    return evaluate.view_files(run_dir)


def render_facts(run_dirs: Sequence[Path]) -> dict:
    """What the renders of these folders' ``eval/eval.json`` say: Blender versions, denoiser notes."""
    versions, notes = set(), set()
    for d in run_dirs:
        try:
            rep = read_json(Path(d) / "eval" / evaluate.REPORT_NAME)
        except (OSError, ValueError):
            continue
        versions.add(str(rep.get("blender")))
        if rep.get("denoiser_note"):
            notes.add("OIDN stood in for OptiX" if "OptiX" in rep["denoiser_note"] else rep["denoiser_note"])
    return {"blender": "/".join(sorted(versions)) or "—", "notes": sorted(notes)}


def reference_images(reference: Path, render_root: Path, cfg: EvalConfig,
                     log: Callable[[str], None] = _log) -> tuple[list[Path], str]:
    """Reference view files (rendering GLBs where needed) and a description of where they came from."""
    reference = Path(reference)
    if not reference.is_dir():
        raise InputError("reference folder not found", path=reference,
                         hint="a folder of ground-truth .glb files, or of reference renders (PNG)")
    meshes = sorted(p for p in reference.rglob("*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    if meshes:
        files: list[Path] = []
        dirs = []
        for glb in meshes:
            name = glb.relative_to(reference).with_suffix("").as_posix().replace("/", "__")
            dirs.append(Path(render_root) / name)
            files += ensure_rendered(glb, dirs[-1], cfg, log, role="reference")
        facts = render_facts(dirs)
        return files, (f"{len(meshes)} reference GLBs in {reference} (rendered under {render_root} with Blender "
                       f"{facts['blender']}{'; ' + '; '.join(facts['notes']) if facts['notes'] else ''})")
    images = sorted(p for p in reference.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    images += sorted(p for p in reference.glob("*/*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise InputError("the reference folder holds neither GLB/glTF files nor images", path=reference)
    return images, f"{len(images)} reference images in {reference}"


def evaluate_runs(
    runs: Sequence[Path],
    *,
    reference: Path | None,
    out: Path,
    cfg: EvalConfig,
    inception_weights: Path | None = None,
    log: Callable[[str], None] = _log,
) -> dict:
    """Render, score and tabulate. Writes ``out/results.md``, ``results.csv``, ``results.json``; → the JSON."""
    out = Path(out)
    protocol = get_protocol(cfg.protocol)
    hdri_warning = check_protocol_hdri(protocol, cfg.hdri)  # paper without an HDRI refuses before any work
    if hdri_warning:
        log(hdri_warning)
    preprocess = cfg.inception_preprocess or protocol.inception_preprocess
    weights = inception_weights or (Path(cfg.inception_weights) if cfg.inception_weights else None)
    net = extractor = None
    if reference is not None:  # fail on missing weights before hours of rendering, not after
        net, extractor = build_extractor(cfg.feature_extractor, weights, preprocess)
        log(f"features: {extractor}")
    methods = []
    for arg in runs:
        assets = find_run_assets(Path(arg))
        views = []
        # one bar per method, naming it: rendering takes seconds to minutes per asset (issue #26)
        with progress_bar(len(assets), f"eval render {Path(arg).resolve().name}", unit="asset") as bar:
            for a in assets:
                bar.set_postfix_str(a.name)
                views += ensure_rendered(a.glb, a.run_dir, cfg, log)
                bar.update(1)
        times = [t for t in (runtime_seconds(a.run_dir) for a in assets) if t is not None]
        sizes = sorted({run_size(a.run_dir) for a in assets})
        methods.append({"method": Path(arg).resolve().name, "path": str(arg), "assets": [a.name for a in assets],
                        "views": views, "runtime_s": sum(times) / len(times) if times else None,
                        "runtime_objects": len(times), "size": "/".join(sizes),
                        "render": render_facts([a.run_dir for a in assets]),
                        "inputs": sorted({method_inputs(a.run_dir) for a in assets})})
    ref_files, ref_desc = (reference_images(reference, out / "reference", cfg, log) if reference else ([], None))
    light = evaluate.protocol_settings(cfg)["hdri"] or "built-in studio"
    rows, results = [], []
    ref_feats = None
    feature_kw = {"image_size": cfg.image_size, "device": cfg.metric_device, "resize": protocol.resize}
    if ref_files:  # one pass over the reference for every row
        ref_feats = features_of_files(ref_files, net, **feature_kw)
    for m in methods:
        scores = None
        if ref_files:
            log(f"FID/KID: {m['method']} ({len(m['views'])} images) vs reference ({len(ref_files)} images)")
            feats = features_of_files(m["views"], net, **feature_kw)
            scores = fid_kid_from_features(ref_feats, feats, kid_subsets=cfg.kid_subsets,
                                           kid_subset_size=cfg.kid_subset_size, kid_degrees=protocol.kid_degrees,
                                           kid_gamma=protocol.kid_gamma, kid_coef0=protocol.kid_coef0)
            scores.update({"extractor": extractor, "n_real": int(ref_feats.shape[0]), "n_fake": int(feats.shape[0]),
                           "image_size": cfg.image_size, "resize": protocol.resize, "preprocess": preprocess})
        notes = ([hdri_warning] if hdri_warning else []) + [f"{len(m['assets'])} objects", f"light: {light}"]
        notes += m["render"]["notes"] + [f"inputs: {'; '.join(m['inputs'])}"]
        modified = []
        if cfg.view_transform and cfg.view_transform != protocol.view_transform:
            modified.append(f"view transform {cfg.view_transform}")
        if preprocess != protocol.inception_preprocess:
            modified.append(f"{preprocess} Inception preprocessing")
        settings = protocol.summary() + (f"; MODIFIED: {', '.join(modified)}" if modified else "")
        if scores:
            notes.append(f"features: {scores['extractor'].split(' (')[0]}")
            if cfg.feature_extractor != "inception":
                notes.append("TEST-ONLY random features, not comparable")
        if m["runtime_s"] is not None:
            notes.append(f"runtime from {m['runtime_objects']} manifests")
        kids = {int(k): v["kid"] for k, v in scores["kid_by_degree"].items()} if scores else {}
        rows.append(Row(m["method"], m["size"], scores["fid"] if scores else None, scores["kid"] if scores else None,
                        m["runtime_s"], "ours", "; ".join(notes),
                        {"kid_std": scores["kid_std"] if scores else None, "n_objects": len(m["assets"]),
                         "kid_by_degree": kids, "blender": m["render"]["blender"]},
                        protocol=protocol.name, settings=settings))
        results.append({k: v for k, v in m.items() if k != "views"} | {"n_views": len(m["views"]), "scores": scores})
    paths = write_tables(rows, out, title="castex evaluation (Blender Cycles protocol, DESIGN §4)")
    doc = {"methods": results, "reference": ref_desc, "protocol": evaluate.protocol_settings(cfg),
           "protocol_name": protocol.name, "protocol_settings": protocol.as_dict(), "hdri_warning": hdri_warning,
           "feature_extractor": cfg.feature_extractor, "tables": {k: str(p) for k, p in paths.items()}}
    write_json_atomic(out / "results.json", doc)
    return doc
