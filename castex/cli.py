"""The ``castex`` command line.

Each command is a thin shell: it parses flags, builds the config, validates the
whole job (:mod:`castex.validate`, before Prefect starts or anything is written)
and calls a library function or a flow. Every failure is one line on stderr,
``error: <file or setting>: <what is wrong>; <what to do>``, with exit status 2
(bad input/config), 1 (failed run) or 130 (interrupted); ``--debug`` or
``CASTEX_DEBUG=1`` adds tracebacks and Prefect's own logs (docs/errors.md).
"""

from __future__ import annotations

import functools
import os
import sys
import traceback
from pathlib import Path
from typing import Callable, List, Optional

import typer

from . import __version__, startup_gc
from .data import VIEW_LIGHT_SCALE, envmap_flag as _envmap_flag
from .errors import DISK_FULL_ERRNOS, CastexError, _disk_error, one_line

app = typer.Typer(
    name="castex",
    help="Paint PBR textures onto a 3D mesh from a text prompt (CasTex).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _debug() -> bool:
    return os.environ.get("CASTEX_DEBUG", "") not in ("", "0", "false")


def friendly_errors(fn: Callable) -> Callable:
    """Every failure → one ``error:`` line and its exit code (2 input/config, 1 run failed, 130 interrupted)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except CastexError as exc:
            code, line = exc.exit_code, one_line(exc)
        except KeyboardInterrupt:
            code, line = 130, "error: interrupted; run the same command again to resume from the last checkpoint"
        except Exception as exc:  # a bug or an environment failure: still one line (the traceback with --debug)
            if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:  # a write outside castex.io
                exc = _disk_error(exc, Path(exc.filename or "-o"))
            code, line = getattr(exc, "exit_code", 1), one_line(exc)
        if _debug():
            traceback.print_exc()
        typer.secho(line, fg=typer.colors.RED, err=True)
        raise typer.Exit(code=code)

    return wrapper


def _commands():
    """:mod:`castex.commands`, what the commands do: imported when one runs, so ``--help`` loads typer alone."""
    from . import commands  # lazy: keeps `castex --help` free of pydantic/numpy (and every refusal free of torch)

    return commands


_VERBOSE = [False]  # set by the global --verbose flag

# The presets shipped in castex/presets (what castex.config.available_presets lists), read here without
# importing castex.config: pydantic costs ~1 s of the CLI's start on a loaded machine, before any refusal.
PRESET_HELP = ", ".join(sorted(p.stem for p in (Path(__file__).parent / "presets").glob("*.yaml"))) + ", or a YAML file"
TEXTURE_SIZE_HELP = "texture map size in texels, 16–8192 (any size; powers of two such as 1024, 2048, 4096 mip best)"


ENVMAP_HELP = ("training light, HDR/EXR (default: the preset's, builtin:mud_road_puresky for paper; "
               "kloofendal_28d_misty_puresky_2k.hdr reproduces the paper exactly)")


def _api_overrides(overrides: List[str], flags: dict) -> dict:
    """``--set`` strings, then the dedicated flags (None = not given), as castex.api keyword overrides."""
    from .api import overrides_from_strings  # lazy: keeps `castex --help` and every refusal free of pydantic/numpy/torch

    return {**overrides_from_strings(overrides), **{k: v for k, v in flags.items() if v is not None}}


def _print_stages(result) -> None:
    """A :class:`castex.api.RunResult` as the per-stage table."""
    for name, info in result.stages.items():
        typer.echo(f"  {name:<15} {info['status']:<10} {info['seconds']:8.1f} s")
    typer.secho(f"done: {result.out}", fg=typer.colors.GREEN)


MERGE_HELP = ("one UV atlas and one texture set for all of the mesh's materials (default: one set per "
              "material, each keeping its own UVs when usable)")
EXPORT_PROFILE_HELP = "map files for: gltf (default), unreal, unity-urp, unity-hdrp, blender or a plugin (docs/export.md)"
# Path parameters say readable=False: click's default read check answers an unreadable file with a boxed usage
# error; castex's own validation (castex.validate) refuses it in its one-line style, naming the file.
DEVICE_HELP = "auto (CUDA if present; GPU-sized presets refuse without one), cpu (run there anyway), cuda, cuda:N"


@app.callback(invoke_without_command=True)
def _main(version: bool = typer.Option(False, "--version", help="print the version and exit"),
          verbose: bool = typer.Option(False, "--verbose", help="DEBUG logs; Prefect and Dask INFO on the terminal"),
          debug: bool = typer.Option(False, "--debug", help="show tracebacks and Prefect's logs (also CASTEX_DEBUG=1)")) -> None:
    _VERBOSE[0] = verbose
    if debug:
        os.environ["CASTEX_DEBUG"] = "1"
    if version:
        typer.echo(f"castex {__version__}")
        raise typer.Exit()


@app.command()
@friendly_errors
def inspect(
    mesh: Path = typer.Argument(..., readable=False, help="OBJ, GLB/glTF or PLY file"),
    as_json: bool = typer.Option(False, "--json", help="print the report as JSON"),
) -> None:
    """Report what a mesh file holds: counts, bounds, UVs, materials, textures, topology."""
    _commands().inspect(mesh, as_json)


@app.command("qa")
@friendly_errors
def qa_cmd(
    asset: Path = typer.Argument(..., readable=False, help="a textured GLB/glTF (castex's or another tool's), OBJ or PLY"),
    out: Optional[Path] = typer.Option(None, "-o", "--out", readable=False, help="folder for qa.json and the diagnostic images "
                                                                 "(default: ./<asset name>-qa)"),
    preset: str = typer.Option("paper", "--preset", help="preset whose camera distribution, light and qa thresholds apply"),
    envmap: Optional[Path] = typer.Option(None, "--envmap", readable=False, help="the light the asset was textured under (default: the preset's)"),
    overrides: List[str] = typer.Option([], "--set", help="config override KEY=VALUE, e.g. qa.views=128"),
    strict: bool = typer.Option(False, "--strict", help="exit 1 when any flag is fail (default: exit 0, read the JSON)"),
) -> None:
    """Reference-free quality flags of a textured asset (unseen texels, seams, baked lighting, PBR ranges,
    effective resolution); prints qa.json (docs/qa.md)."""
    _commands().qa(asset, out, preset, envmap, overrides, strict)


@app.command()
@friendly_errors
def review(
    library: Path = typer.Argument(..., readable=False, help="a `castex batch` output folder (with library.json and index.html)"),
    port: int = typer.Option(8765, "--port", help="local port (0 = any free one)"),
) -> None:
    """Serve the library's index.html on 127.0.0.1 so approve/reject decisions are saved next to the
    manifest (<manifest>.review.json); then `castex batch MANIFEST -o LIBRARY --rerun rejected`."""
    _commands().review(library, port)


@app.command()
@friendly_errors
def plugins() -> None:
    """List installed plugins (built-in and from the `castex.plugins` entry-point group)."""
    _commands().plugins()


@app.command()
@friendly_errors
def render(
    mesh: Path = typer.Argument(..., readable=False, help="mesh file (OBJ, GLB/glTF, PLY)"),
    out: Path = typer.Option(..., "-o", "--out", readable=False, help="output folder for PNG renders"),
    textures: Optional[Path] = typer.Option(None, "--textures", readable=False, help="folder of maps (albedo/roughness/metallic/normal PNG) or a maps.pt"),
    envmap: Optional[Path] = typer.Option(None, "--envmap", readable=False, help="HDR/EXR environment map (default: built-in studio light)"),
    views: str = typer.Option("eval", "--views", help="'eval' for the 20 evaluation views, or a number of random views"),
    resolution: int = typer.Option(512, "--resolution", help="image size in pixels"),
    scale: float = typer.Option(VIEW_LIGHT_SCALE, "--scale", help="environment light intensity (the export previews' too)"),
    background: tuple[float, float, float] = typer.Option((1.0, 1.0, 1.0), "--background", help="linear RGB background"),
    supersample: int = typer.Option(2, "--supersample", help="antialiasing: samples per pixel side"),
    seed: int = typer.Option(0, "--seed", help="seed for --views N"),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda"),
    rasterizer: str = typer.Option("auto", "--rasterizer", help="auto, embree, nvdiffrast, torch"),
) -> None:
    """Render a mesh with its textures to PNG images with castex's own renderer."""
    _commands().render(mesh, out, textures, envmap, views, resolution, scale, background, supersample, seed,
                         device, rasterizer)


@app.command()
@friendly_errors
def texture(
    mesh: Path = typer.Argument(..., readable=False, help="mesh file (OBJ, GLB/glTF, PLY)"),
    prompt: str = typer.Argument(..., help="text prompt, e.g. 'a cow'"),
    out: Path = typer.Option(..., "-o", "--out", readable=False, help="run folder"),
    preset: str = typer.Option("paper", "--preset", help=PRESET_HELP),
    texture_size: Optional[int] = typer.Option(None, "--texture-size", help=TEXTURE_SIZE_HELP),
    seed: Optional[int] = typer.Option(None, "--seed"),
    uv: Optional[str] = typer.Option(None, "--uv", help="keep, auto or xatlas"),
    merge_materials: bool = typer.Option(False, "--merge-materials", help=MERGE_HELP),
    envmap: Optional[Path] = typer.Option(None, "--envmap", readable=False, help=ENVMAP_HELP),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="reuse finished stages and checkpoints"),
    overrides: List[str] = typer.Option([], "--set", help="config override KEY=VALUE, e.g. stage_1.steps=100"),
    device: Optional[str] = typer.Option(None, "--device", help=DEVICE_HELP),
    export_profile: Optional[str] = typer.Option(None, "--export-profile", help=EXPORT_PROFILE_HELP),
    asset_id: Optional[str] = typer.Option(None, "--asset-id", help="name the files and datablocks after this id "
                                           "(default: a castex GLB's own id, else the mesh file's stem)"),
) -> None:
    """Texture one mesh from a prompt: the whole DAG (load → … → export)."""
    from . import api  # lazy: keeps `castex --help` and every refusal free of pydantic/numpy/torch

    result = api.texture(mesh, prompt, out, preset, resume=resume, verbose=_VERBOSE[0], asset_id=asset_id, **_api_overrides(
        overrides, {"texture_size": texture_size, "seed": seed, "uv": uv, "device": device,
                    "merge_materials": merge_materials or None, "render.envmap": _envmap_flag(envmap),
                    "export_profile": export_profile}))
    _print_stages(result)


@app.command()
@friendly_errors
def batch(
    manifest: Path = typer.Argument(..., readable=False, help="CSV/JSON/YAML manifest: mesh, prompt, optional overrides"),
    out: Path = typer.Option(..., "-o", "--out", readable=False, help="library run folder"),
    preset: str = typer.Option("paper", "--preset", help=PRESET_HELP),
    concurrency: int = typer.Option(1, "--concurrency", help="assets processed at once"),
    runner: str = typer.Option("threads", "--runner", help="threads or dask"),
    address: Optional[str] = typer.Option(None, "--dask-address", help="scheduler address of an existing Dask cluster"),
    resume: bool = typer.Option(True, "--resume/--no-resume"),
    overrides: List[str] = typer.Option([], "--set", help="config override KEY=VALUE"),
    allow_outside: bool = typer.Option(False, "--allow-outside", help="let relative mesh paths leave the manifest's folder"),
    device: Optional[str] = typer.Option(None, "--device", help=DEVICE_HELP),
    merge_materials: bool = typer.Option(False, "--merge-materials", help=MERGE_HELP),
    export_profile: Optional[str] = typer.Option(None, "--export-profile", help=EXPORT_PROFILE_HELP),
    rerun: Optional[str] = typer.Option(None, "--rerun", help="rejected: re-texture exactly the rows a review "
                                                              "rejected (new prompt or next seed); the rest from the cache"),
) -> None:
    """Texture every asset of a manifest; failures are reported, not fatal.

    Exit status: 0 all assets finished, 1 some failed (see the table), 2 bad input, 130 interrupted.
    """
    from . import api  # lazy: keeps `castex --help` and every refusal free of pydantic/numpy/torch

    summary = api.batch(manifest, out, preset, verbose=_VERBOSE[0], concurrency=concurrency, runner=runner,
                        address=address, resume=resume, allow_outside=allow_outside, rerun=rerun,
                        **_api_overrides(overrides, {"device": device, "merge_materials": merge_materials or None,
                                                     "export_profile": export_profile}))
    for row in summary.assets:
        colour = typer.colors.GREEN if row["status"] == "ok" else typer.colors.RED
        cost = row.get("cost_seconds")  # what the result cost; differs from this run's seconds when cached
        cost_text = f" (cost {cost:.1f} s)" if isinstance(cost, (int, float)) and abs(cost - row["seconds"]) >= 0.05 else ""
        typer.secho(f"{row['status']:>6}  {row['id']:<24} {row['seconds']:8.1f} s{cost_text}  {row['output']}", fg=colour)
        if row["error"]:
            typer.echo("        " + row["error"].strip().splitlines()[0])
    typer.echo(f"{summary.ok} ok, {summary.failed} failed; index: {summary.index}")
    if summary.failed:
        raise typer.Exit(code=1)


@app.command()
@friendly_errors
def refine(
    mesh: Path = typer.Argument(..., readable=False, help="the asset: a textured GLB/glTF or OBJ+MTL, or the mesh --diffuse is laid out on"),
    prompt: str = typer.Argument(...),
    diffuse: Optional[Path] = typer.Option(None, "--diffuse", readable=False, help="a bare diffuse/albedo map on the mesh's UVs "
                                           "(sRGB PNG/JPEG/TIFF, linear EXR) instead of the asset's own maps"),
    out: Path = typer.Option(..., "-o", "--out", readable=False),
    preset: str = typer.Option("paper", "--preset", help=PRESET_HELP),
    train: Optional[str] = typer.Option(None, "--train", help="maps to optimize, comma-separated: albedo, roughness, "
                                        "metallic, normal (the others stay exactly as imported); none: no training, the asset "
                                        "is exported as it came (identity round trip)"),
    freeze_diffuse: bool = typer.Option(False, "--freeze-diffuse", help="keep kd fixed, optimize roughness/metallic/normal"),
    diffuse_only: bool = typer.Option(False, "--diffuse-only", help="optimize kd alone"),
    merge_materials: bool = typer.Option(False, "--merge-materials", help=MERGE_HELP),
    texture_size: Optional[int] = typer.Option(None, "--texture-size", help="resample the imported maps to this size "
                                               "(default: keep the input's own size)"),
    envmap: Optional[Path] = typer.Option(None, "--envmap", readable=False, help=ENVMAP_HELP),
    resume: bool = typer.Option(True, "--resume/--no-resume"),
    overrides: List[str] = typer.Option([], "--set", help="config override KEY=VALUE"),
    device: Optional[str] = typer.Option(None, "--device", help=DEVICE_HELP),
    export_profile: Optional[str] = typer.Option(None, "--export-profile", help=EXPORT_PROFILE_HELP),
    asset_id: Optional[str] = typer.Option(None, "--asset-id", help="name the files and datablocks after this id "
                                           "(default: a castex GLB's own id, else the mesh file's stem)"),
) -> None:
    """Stage II on the mesh's own UVs: from the asset's own maps, or from another tool's diffuse map (--diffuse)."""
    from . import api  # lazy: keeps `castex --help` and every refusal free of pydantic/numpy/torch

    flags = {"device": device, "merge_materials": merge_materials or None, "render.envmap": _envmap_flag(envmap),
             "export_profile": export_profile}
    if texture_size is not None:
        flags.update({"texture.size": texture_size, "texture.resize_inputs": True})
    result = api.refine(mesh, prompt, diffuse, out, preset, verbose=_VERBOSE[0], train=train,
                        freeze_diffuse=freeze_diffuse, diffuse_only=diffuse_only, asset_id=asset_id,
                        resume=resume, **_api_overrides(overrides, flags))
    _print_stages(result)


@app.command("export")
@friendly_errors
def export_cmd(
    source: Path = typer.Argument(..., readable=False, help="run folder, a maps.pt or a checkpoint (step_*.safetensors)"),
    out: Path = typer.Option(..., "-o", "--out", readable=False, help="output folder"),
    formats: str = typer.Option("glb,obj,maps", "--format", help="comma-separated: glb, obj, maps"),
    mesh: Optional[Path] = typer.Option(None, "--mesh", readable=False, help="UV mesh (RUN/mesh/uv.npz) for a .pt outside its run folder"),
    bit_depth: Optional[int] = typer.Option(None, "--bit-depth", help="8 or 16 for roughness/metallic/normal/ORM files"),
    export_profile: Optional[str] = typer.Option(None, "--export-profile", help=EXPORT_PROFILE_HELP),
    asset_id: Optional[str] = typer.Option(None, "--asset-id", help="name the files and datablocks after this id (default: the run's)"),
    exr: Optional[bool] = typer.Option(None, "--exr/--no-exr", help="also write half-float EXR maps"),
    size: Optional[str] = typer.Option(None, "--size", help="resample the maps: 1k, 2k, 4k or a number of texels"),
    gutter: Optional[int] = typer.Option(None, "--gutter", help="UV gutter padding in texels (default scales with size)"),
    previews: Optional[bool] = typer.Option(None, "--previews/--no-previews", help="render the contact sheet and turntable"),
    report: bool = typer.Option(True, "--report/--no-report", help="also write report.html (manifest.json is always written)"),
) -> None:
    """Re-export an asset from saved maps (a run folder, its maps.pt or a checkpoint)."""
    _commands().export(source, out, formats, mesh, bit_depth, export_profile, asset_id, exr, size, gutter,
                         previews, report)


@app.command("eval")
@friendly_errors
def eval_cmd(
    runs: List[Path] = typer.Argument(..., readable=False, help="run folder(s) or a library run folder; each argument is one table row"),
    reference: Optional[Path] = typer.Option(None, "--reference", readable=False, help="folder of ground-truth GLBs (or of reference renders)"),
    out: Optional[Path] = typer.Option(None, "-o", "--out", readable=False, help="where the table and reference renders go (default: castex-eval)"),
    inception_weights: Optional[Path] = typer.Option(None, "--inception-weights", readable=False, help="torch-fidelity InceptionV3 weights (weights-inception-2015-12-05-6726825d.pth)"),
    hdri: Optional[Path] = typer.Option(None, "--hdri", readable=False, help="studio HDRI (default: castex's built-in studio)"),
    samples: Optional[int] = typer.Option(None, "--samples", help="Cycles samples (protocol: 32)"),
    resolution: Optional[int] = typer.Option(None, "--resolution", help="render size (protocol: 512)"),
    feature_extractor: str = typer.Option("inception", "--feature-extractor", help="inception (the protocol) or random (TEST ONLY)"),
    protocol: Optional[str] = typer.Option(None, "--protocol", help="paper (the public CasTex evaluation code's settings; needs --hdri studio_small_06_2k.hdr) or castex (default)"),
    blender_executable: Optional[Path] = typer.Option(None, "--blender-executable", readable=False, help="render with this Blender binary (e.g. 3.3.21, as the paper) instead of the bpy venv"),
    overrides: List[str] = typer.Option([], "--set", help="eval config override KEY=VALUE, e.g. eval.device=cpu"),
) -> None:
    """Render with Blender Cycles (the paper's or castex's protocol) and compute FID/KID."""
    _commands().evaluate(runs, reference, out, inception_weights, hdri, samples, resolution, feature_extractor,
                           protocol, blender_executable, overrides)


@app.command("eval-prepare")
@friendly_errors
def eval_prepare_cmd(
    manifest: Path = typer.Argument(..., readable=False, help="CSV manifest (id, mesh, prompt), e.g. objaverse410/manifest.csv"),
    out: Path = typer.Option(..., "-o", "--out", readable=False, help="folder for the prepared meshes and the new manifest.csv"),
) -> None:
    """Method inputs like Text2Tex's (the public code's preprocessing): OBJ, no materials, xatlas UVs."""
    _commands().eval_prepare(manifest, out)


@app.command()
@friendly_errors
def doctor(
    preset: str = typer.Option("paper", "--preset", help="the preset to check for (weights, GPU memory, disk): " + PRESET_HELP),
    out: Path = typer.Option(Path("runs"), "-o", "--out", readable=False, help="where runs will be written (disk space)"),
    evaluation: bool = typer.Option(False, "--eval", help="also check Mitsuba (tests) and Blender (castex eval)"),
    as_json: bool = typer.Option(False, "--json", help="print the checks as JSON"),
    overrides: List[str] = typer.Option([], "--set", help="config override KEY=VALUE, e.g. texture.size=4096"),
    materials: int = typer.Option(1, "--materials", min=1,
                                  help="material slots per asset (`castex inspect` lists them): one texture set each"),
) -> None:
    """Check this machine for a run of PRESET: versions, CUDA, rasterizer, weights, disk. Exit 1 if a check fails."""
    _commands().doctor(preset, out, evaluation, as_json, overrides, materials)


config_app = typer.Typer(help="Inspect the configuration a run would use.", no_args_is_help=True)
app.add_typer(config_app, name="config")


@config_app.command("show")
@friendly_errors
def config_show(
    preset: str = typer.Option("paper", "--preset", help=PRESET_HELP),
    overrides: List[str] = typer.Option([], "--set", help="config override KEY=VALUE, e.g. stage_1.steps=7"),
) -> None:
    """Print the resolved configuration as YAML: exactly what a run's config.yaml would hold."""
    _commands().config_show(preset, overrides)


@config_app.command("presets")
@friendly_errors
def config_presets() -> None:
    """List the built-in presets, one name a line (what --preset accepts besides a YAML file)."""
    _commands().config_presets()


def main() -> None:  # pragma: no cover - console entry (`castex` and `python -m castex.cli`)
    """Run the CLI, then leave without the interpreter's finalization.

    Why: by the time the command returns, castex has written and flushed everything (outputs are
    written atomically; the embedded Prefect server is stopped by its ``atexit`` handler, which runs
    here). What finalization would still do is garbage-collect the torch/trimesh/Prefect heaps —
    measured 4 s after a Ctrl-C on a loaded 2-core machine — and let nanobind (OpenImageIO's
    bindings) print ``nanobind: leaked N instances`` for every OpenImageIO object still alive in a
    reference cycle, ~40 lines a newcomer reads as a crash. Running the ``atexit`` handlers and
    flushing logging and the standard streams, then ``os._exit``, skips both.
    """
    import atexit
    import logging

    startup_gc.pause_for(sys.argv[1:])  # until castex.api._flows has imported the run's libraries (castex.startup_gc)
    try:
        app()
        code = 0
    except SystemExit as exc:  # click/typer always ends this way in standalone mode
        code = exc.code
    if code is None:
        code = 0
    elif not isinstance(code, int):  # SystemExit("message"): print it like the interpreter would
        print(code, file=sys.stderr)
        code = 1
    atexit._run_exitfuncs()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (e.g. `castex … | head`)
            pass
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
