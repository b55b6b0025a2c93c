"""What the ``castex`` commands do once :mod:`castex.cli` has parsed their flags.

:mod:`castex.cli` holds the flags and imports typer alone, so ``castex --help`` loads nothing else; it imports
this module when a command runs. Everything here is torch-free at import (pydantic, numpy): each command
refuses bad input (one line, exit 2) before it reaches the modules that load torch — the renderer, the qa
checks, the evaluation — which are the only imports left inside functions. ``texture``, ``refine`` and
``batch`` go straight to :mod:`castex.api`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from . import doctor as doctor_mod
from . import plugins as registry
from .api import overrides_from_strings, resolve_config
from .config import available_presets, load_config
from .data import envmap_flag as _envmap_flag, resolve_envmap
from .errors import ConfigError, InputError
from .eval import require_eval_packages
from .eval.prepare import prepare_manifest
from .eval.runs import find_run_assets
from .eval.protocol import check_protocol_hdri, get_protocol
from .export.reexport import parse_formats, reexport
from .mesh.inspect import format_report, inspect_mesh
from .mesh.load import check_mesh_file
from .review import decisions_path, library_manifest, make_server
from .validate import validate_export_job, validate_render_job


def _build_config(preset: str, overrides: List[str], flags: Optional[dict] = None):
    """Preset, then --set overrides, then the dedicated flags (``{"texture.size": 2048}``; None = not given) win."""
    extra = list(overrides) + [f"{key}={json.dumps(value)}" for key, value in (flags or {}).items() if value is not None]
    return load_config(preset, extra)


def inspect(mesh: Path, as_json: bool) -> None:
    report = inspect_mesh(mesh)
    typer.echo(json.dumps(report, indent=2) if as_json else format_report(report))


def qa(asset: Path, out: Optional[Path], preset: str, envmap: Optional[Path], overrides: List[str], strict: bool) -> None:
    if not asset.is_file():
        raise InputError("asset not found (or not a regular file)", path=asset, hint="pass a .glb/.gltf/.obj/.ply file")
    check_mesh_file(asset)  # refuses a malformed file before any heavy import
    cfg = _build_config(preset, overrides, {"render.envmap": _envmap_flag(envmap)})
    out = out if out is not None else Path.cwd() / f"{asset.stem}-qa"
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise InputError("output is not a folder", path=out, hint="pass -o with a new or existing folder")
    from .qa import check_asset  # lazy: imports torch (the renderer); `castex qa` refuses bad input first
    from .render.light import EnvLight  # lazy: imports torch (the renderer); `castex qa` refuses bad input first

    source = resolve_envmap(cfg.render.envmap)
    light = (EnvLight.from_file(source, scale=cfg.render.envmap_scale) if source is not None
             else EnvLight.default(scale=cfg.render.envmap_scale))
    report = check_asset(asset, light, cfg.qa, cfg.render, out, cfg.mesh.target_extent)
    typer.echo(json.dumps(report, indent=2))
    if strict and report["overall"] == "fail":
        raise typer.Exit(code=1)


def review(library: Path, port: int) -> None:
    manifest, _ = library_manifest(library)
    server = make_server(library, port)
    typer.echo(f"review {library} at http://127.0.0.1:{server.server_address[1]}/index.html "
               f"(decisions: {decisions_path(manifest)}); Ctrl-C to stop", err=False)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


def plugins() -> None:
    rows = registry.all_plugins()
    width = max((len(r.name) for r in rows), default=4)
    current = None
    for info in rows:
        if info.kind != current:
            current = info.kind
            typer.echo(f"{info.kind}:")
        typer.echo(f"  {info.name:<{width}}  [{info.source}]  {info.description}")
        if info.kind == "guidance":  # which licence the weights carry decides who may ship the results
            typer.echo(f"  {'':<{width}}  weights licence: {info.license or 'not declared by the plugin'}")
    for name, err in registry.load_errors():
        typer.secho(f"failed to load entry point {name}: {err}", fg=typer.colors.YELLOW, err=True)


def render(mesh: Path, out: Path, textures: Optional[Path], envmap: Optional[Path], views: str, resolution: int,
           scale: float, background: tuple[float, float, float], supersample: int, seed: int, device: str,
           rasterizer: str) -> None:
    if resolution < 8 or resolution > 4096:
        raise ConfigError(f"{resolution} is out of range", setting="--resolution", hint="use 8 … 4096")
    validate_render_job(mesh, out, textures, envmap)
    from .render_command import render_views  # lazy: imports torch (the renderer); `castex render` validates the job first

    render_views(mesh, out, textures, envmap, views, resolution, scale, background, supersample, seed, device,
                 rasterizer)


def export(source: Path, out: Path, formats: str, mesh: Optional[Path], bit_depth: Optional[int],
           export_profile: Optional[str], asset_id: Optional[str], exr: Optional[bool], size: Optional[str],
           gutter: Optional[int], previews: Optional[bool], report: bool) -> None:
    validate_export_job(source, out, size)
    overrides = {"bit_depth": bit_depth, "profile": export_profile, "exr": exr, "size": size,
                 "gutter_texels": gutter}
    if previews is not None:
        overrides.update(contact_sheet=previews, turntable=previews)
    outputs = reexport(source, out, formats=parse_formats(formats), mesh=mesh, overrides=overrides, report=report,
                       asset_id=asset_id)
    for name, path in sorted(outputs.items()):
        typer.echo(f"  {name:<14} {path}")
    typer.secho(f"done: {out}", fg=typer.colors.GREEN)


def evaluate(runs: List[Path], reference: Optional[Path], out: Optional[Path], inception_weights: Optional[Path],
             hdri: Optional[Path], samples: Optional[int], resolution: Optional[int], feature_extractor: str,
             protocol: Optional[str], blender_executable: Optional[Path], overrides: List[str]) -> None:
    cfg = _build_config("paper", overrides, {"eval.feature_extractor": feature_extractor, "eval.samples": samples,
                                             "eval.hdri": str(hdri.resolve()) if hdri is not None else None,
                                             "eval.resolution": resolution, "eval.protocol": protocol,
                                             "eval.blender_executable": str(blender_executable) if blender_executable else None}).eval
    check_protocol_hdri(get_protocol(cfg.protocol), cfg.hdri)  # refuse in a second, before torch or Blender load
    if reference is not None:  # FID/KID are computed only against a reference: their packages, before any render
        require_eval_packages(cfg.feature_extractor)
    for run in runs:  # a missing or empty run folder, before torch
        find_run_assets(run)
    if reference is not None and not reference.is_dir():  # the same refusal as eval.library's, before torch
        raise InputError("reference folder not found", path=reference,
                         hint="a folder of ground-truth .glb files, or of reference renders (PNG)")
    from .eval.library import evaluate_runs  # lazy: imports torch (the evaluate stage); `castex eval` checks its settings first

    out = out or Path("castex-eval")
    doc = evaluate_runs(runs, reference=reference, out=out, cfg=cfg, inception_weights=inception_weights,
                        log=lambda m: typer.echo(m, err=True))
    typer.echo(Path(doc["tables"]["markdown"]).read_text(encoding="utf-8"))
    if reference is None:
        typer.secho("no --reference given: FID/KID left empty (renders and runtimes only)", fg=typer.colors.YELLOW, err=True)
    typer.secho(f"wrote {doc['tables']['markdown']}, {doc['tables']['csv']}", fg=typer.colors.GREEN)


def eval_prepare(manifest: Path, out: Path) -> None:
    summary = prepare_manifest(manifest, out)
    typer.secho(f"prepared {len(summary['assets'])} meshes; texture them with: castex batch {out / 'manifest.csv'} -o LIB",
                fg=typer.colors.GREEN)


def doctor(preset: str, out: Path, evaluation: bool, as_json: bool, overrides: List[str], materials: int) -> None:
    cfg = resolve_config(preset, **overrides_from_strings(overrides))
    lines = doctor_mod.run_checks(cfg, out, evaluation=evaluation, materials=materials)
    typer.echo(json.dumps(doctor_mod.as_json(lines, cfg, out), indent=2) if as_json else doctor_mod.format_table(lines))
    if any(line.verdict == "fail" for line in lines):
        raise typer.Exit(code=1)


def config_show(preset: str, overrides: List[str]) -> None:
    typer.echo(resolve_config(preset, **overrides_from_strings(overrides)).to_yaml(), nl=False)


def config_presets() -> None:
    typer.echo("\n".join(available_presets()))
