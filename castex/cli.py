"""The ``castex`` command line.

Each command is a thin shell: it parses flags, builds the config and calls a
library function or a flow; errors a user can fix (:class:`CastexError`) are
printed without a traceback and exit with status 2.
"""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Callable, List, Optional

import typer

from . import __version__
from .errors import CastexError, NotAvailableYet

app = typer.Typer(
    name="castex",
    help="Paint PBR textures onto a 3D mesh from a text prompt (CasTex).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def friendly_errors(fn: Callable) -> Callable:
    """Print CastexError as a one-paragraph message and exit 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except CastexError as exc:
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            raise typer.Exit(code=2) from None

    return wrapper


def _not_yet(command: str, issue: int) -> None:
    raise NotAvailableYet(
        f"`castex {command}` is not available yet in castex {__version__}",
        hint=f"it is planned (project issue #{issue}); nothing was run and nothing was written",
    )


@app.callback(invoke_without_command=True)
def _main(version: bool = typer.Option(False, "--version", help="print the version and exit")) -> None:
    if version:
        typer.echo(f"castex {__version__}")
        raise typer.Exit()


@app.command()
@friendly_errors
def inspect(
    mesh: Path = typer.Argument(..., help="OBJ, GLB/glTF or PLY file"),
    as_json: bool = typer.Option(False, "--json", help="print the report as JSON"),
) -> None:
    """Report what a mesh file holds: counts, bounds, UVs, materials, textures, topology."""
    from .meshio import format_report, inspect_mesh

    report = inspect_mesh(mesh)
    typer.echo(json.dumps(report, indent=2) if as_json else format_report(report))


@app.command()
@friendly_errors
def plugins() -> None:
    """List installed plugins (built-in and from the `castex.plugins` entry-point group)."""
    from . import plugins as registry

    rows = registry.all_plugins()
    width = max((len(r.name) for r in rows), default=4)
    current = None
    for info in rows:
        if info.kind != current:
            current = info.kind
            typer.echo(f"{info.kind}:")
        typer.echo(f"  {info.name:<{width}}  [{info.source}]  {info.description}")
    for name, err in registry.load_errors():
        typer.secho(f"failed to load entry point {name}: {err}", fg=typer.colors.YELLOW, err=True)


@app.command()
@friendly_errors
def render(
    mesh: Path = typer.Argument(..., help="mesh file (OBJ, GLB/glTF, PLY)"),
    out: Path = typer.Option(..., "-o", "--out", help="output folder for PNG renders"),
    textures: Optional[Path] = typer.Option(None, "--textures", help="folder of maps (albedo/roughness/metallic/normal PNG) or a maps.pt"),
    envmap: Optional[Path] = typer.Option(None, "--envmap", help="HDR/EXR environment map (default: built-in studio light)"),
    views: str = typer.Option("eval", "--views", help="'eval' for the 20 evaluation views, or a number of random views"),
    resolution: int = typer.Option(512, "--resolution", help="image size in pixels"),
) -> None:
    """Render a mesh with its textures to PNG images with castex's own renderer."""
    _not_yet("render", 3)


@app.command()
@friendly_errors
def texture(
    mesh: Path = typer.Argument(..., help="mesh file (OBJ, GLB/glTF, PLY)"),
    prompt: str = typer.Argument(..., help="text prompt, e.g. 'a cow'"),
    out: Path = typer.Option(..., "-o", "--out", help="run folder"),
    preset: str = typer.Option("paper", "--preset", help="paper, xl, m, m+l, smoke, or a YAML file"),
    texture_size: Optional[int] = typer.Option(None, "--texture-size", help="texture map size (1024, 2048, 4096)"),
    seed: Optional[int] = typer.Option(None, "--seed"),
    uv: Optional[str] = typer.Option(None, "--uv", help="keep, auto or xatlas"),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="reuse finished stages and checkpoints"),
    overrides: List[str] = typer.Option([], "--set", help="config override KEY=VALUE, e.g. stage_1.steps=100"),
) -> None:
    """Texture one mesh from a prompt: the whole DAG (load → … → export)."""
    _not_yet("texture", 5)


@app.command()
@friendly_errors
def batch(
    manifest: Path = typer.Argument(..., help="CSV/JSON/YAML manifest: mesh, prompt, optional overrides"),
    out: Path = typer.Option(..., "-o", "--out", help="library run folder"),
    preset: str = typer.Option("paper", "--preset"),
    concurrency: int = typer.Option(1, "--concurrency", help="assets processed at once"),
    runner: str = typer.Option("threads", "--runner", help="threads or dask"),
    overrides: List[str] = typer.Option([], "--set", help="config override KEY=VALUE"),
) -> None:
    """Texture every asset of a manifest; failures are reported, not fatal."""
    _not_yet("batch", 5)


@app.command()
@friendly_errors
def refine(
    mesh: Path = typer.Argument(..., help="mesh file whose UVs the diffuse map uses"),
    prompt: str = typer.Argument(...),
    diffuse: Path = typer.Option(..., "--diffuse", help="external diffuse/albedo map (PNG, sRGB)"),
    out: Path = typer.Option(..., "-o", "--out"),
    preset: str = typer.Option("paper", "--preset"),
    freeze_diffuse: bool = typer.Option(False, "--freeze-diffuse", help="keep kd fixed, optimize roughness/metallic/normal"),
    diffuse_only: bool = typer.Option(False, "--diffuse-only", help="optimize kd alone"),
    overrides: List[str] = typer.Option([], "--set", help="config override KEY=VALUE"),
) -> None:
    """Stage II from another tool's diffuse map."""
    _not_yet("refine", 5)


@app.command("export")
@friendly_errors
def export_cmd(
    source: Path = typer.Argument(..., help="run folder or a maps checkpoint (.pt)"),
    out: Path = typer.Option(..., "-o", "--out"),
    formats: str = typer.Option("glb,obj,maps", "--format", help="comma-separated: glb, obj, maps"),
) -> None:
    """Re-export an asset from saved maps."""
    _not_yet("export", 6)


@app.command("eval")
@friendly_errors
def eval_cmd(
    runs: List[Path] = typer.Argument(..., help="run folder(s) or a library run folder"),
    reference: Optional[Path] = typer.Option(None, "--reference", help="folder of ground-truth GLBs"),
    out: Optional[Path] = typer.Option(None, "-o", "--out"),
    inception_weights: Optional[Path] = typer.Option(None, "--inception-weights"),
) -> None:
    """Render with Blender Cycles (paper protocol) and compute FID/KID."""
    _not_yet("eval", 7)


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
