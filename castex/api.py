"""The Python API: ``castex.texture``, ``castex.refine``, ``castex.batch``.

The CLI commands ``texture``, ``refine`` and ``batch`` are thin layers over these
functions, so both take one code path: resolve the config (preset, then
overrides), refuse a GPU-sized run on a machine without CUDA, configure Prefect
for the run folder, call the flow, and read the result back from the run
folder's ``manifest.json``.

Overrides are keyword arguments. A key is a config path with dots between the
levels (``"stage_1.steps"``, ``"render.envmap"``: pass those as
``**{"stage_1.steps": 7}``) or a top-level field (``seed=3``); the value is a
Python value, not text. Six keys have the names of the CLI flags:
``texture_size`` (``texture.size``), ``seed``, ``uv`` (``unwrap.mode``),
``merge_materials`` (``unwrap.merge_materials``), ``device`` (``render.device``) and ``export_profile``
(``export.profile``). Later keys win over earlier ones::

    import castex
    r = castex.texture("examples/spot/spot.obj", "a cow", "runs/cow", preset="smoke",
                       texture_size=512, **{"stage_1.steps": 20})
    r.glb, r.maps["albedo"], r.report, r.stages["stage_1"]["status"], r.timings["stage_1"]
"""

from __future__ import annotations

import importlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from .config import CPU_GUIDANCE, CastexConfig, check_device, check_device_without_torch, heavy_guidance, load_config, _deep_update, _nest, parse_override
from .errors import ConfigError, quiet_prefect_user_errors
from .names import source_asset_id
from .export.manifest import MANIFEST_NAME, mark_interrupted
from .io import read_json
from .interrupt import guarded_run
from . import startup_gc
from .validate import validate_batch_job, validate_refine_job, validate_texture_job
from .review import apply_decisions, read_decisions

# keyword (CLI flag name) -> config path
ALIASES = {"texture_size": "texture.size", "uv": "unwrap.mode", "device": "render.device",
           "merge_materials": "unwrap.merge_materials", "export_profile": "export.profile"}


@dataclass(frozen=True)
class RunResult:
    """What one asset's run left in its folder (read from ``manifest.json``).

    ``maps``: the texture files by export key (``{"albedo" | "normal" | "orm" | ... [| "<key>_exr"]: path}``,
    the keys the export profile writes; ``<key>_<slot>`` with several material slots);
    ``stages``: ``{stage: {"status": "completed" | "cached" | "failed", "seconds": float, ...}}``;
    ``timings``: ``{stage: seconds}``; ``outputs``: every named output file.
    """

    out: Path
    glb: Path | None
    maps: dict[str, Path]
    report: Path | None
    manifest: Path
    stages: dict[str, dict[str, Any]]
    timings: dict[str, float]
    outputs: dict[str, Path] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return bool(self.stages) and all(s.get("status") != "failed" for s in self.stages.values())

    @classmethod
    def from_run(cls, out: str | Path) -> "RunResult":
        """The result of the run in folder ``out`` (which must hold a ``manifest.json``)."""
        out = Path(out).resolve()
        manifest = out / MANIFEST_NAME
        doc = read_json(manifest)
        outputs = {name: (out / rec["path"]).resolve() for name, rec in (doc.get("outputs") or {}).items()
                   if not rec.get("missing")}
        maps = {name: outputs[name] for name, rec in (doc.get("outputs") or {}).items()
                if name in outputs and str(rec.get("path", "")).startswith("textures/")}
        stages = dict(doc.get("stages") or {})
        report = out / "report.html"
        return cls(out=out, glb=outputs.get("glb"), maps=maps, report=report if report.is_file() else None,
                   manifest=manifest, stages=stages,
                   timings={n: float(s.get("seconds", 0.0)) for n, s in stages.items()}, outputs=outputs)


@dataclass(frozen=True)
class BatchResult:
    """A library run: one row per asset (``id, mesh, prompt, status, seconds, output, error``)."""

    out: Path
    index: Path
    assets: list[dict[str, Any]]
    ok: int
    failed: int

    def runs(self) -> dict[str, RunResult]:
        """``{asset id: RunResult}`` for the assets that finished."""
        return {row["id"]: RunResult.from_run(row["output"]) for row in self.assets if row["status"] == "ok"}


# --------------------------------------------------------------------------- config

def _dotted(key: str) -> str:
    return ALIASES.get(key, key)


def nested_overrides(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``{"stage_1.steps": 7, "texture_size": 512}`` -> ``{"stage_1": {"steps": 7}, "texture": {"size": 512}}``.

    Applied in order, so a later key wins over an earlier one that names the same field.
    """
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        keys = [k for k in _dotted(key).split(".") if k]
        if not keys:
            raise ConfigError(f"override {key!r} has an empty key")
        if isinstance(value, Mapping):
            value = json.loads(json.dumps(value))  # a private copy: deep-merge must not mutate the caller's dict
        _deep_update(out, _nest(keys, value))
    return out


def override_strings(overrides: Mapping[str, Any]) -> list[str]:
    """The same overrides as ``KEY=VALUE`` strings (JSON values are YAML), for the library flow."""
    return [f"{_dotted(k)}={json.dumps(v)}" for k, v in overrides.items()]


def preset_parameter(preset: str | Path) -> str:
    """A preset as a flow parameter: its name, or the absolute path of a preset YAML file (rerunnable
    from the Prefect UI whatever the worker's working directory)."""
    return str(Path(preset).resolve()) if Path(preset).suffix in (".yaml", ".yml") else str(preset)


def _abs(path: str | Path) -> str:
    return str(Path(path).expanduser().resolve())


def resolve_config(preset: str | Path = "paper", **overrides: Any) -> CastexConfig:
    """The validated config of a run: ``preset`` then ``overrides`` (see the module docstring)."""
    return load_config(preset, nested_overrides(overrides))


def _flows(out: str | Path, verbose: bool = False):
    """Configure Prefect for ``out`` (before Prefect is imported), then import the flows package.

    ``verbose``: DEBUG castex logs and Prefect/Dask INFO lines on the terminal."""
    importlib.import_module("castex_flows.env").configure(out, verbose=verbose)  # lazy: Prefect reads its settings when first imported
    importlib.import_module("castex_flows.texture_asset")  # lazy: Prefect is imported only after configure()
    importlib.import_module("castex_flows.library")  # lazy: Prefect is imported only after configure()
    quiet_prefect_user_errors()  # castex's errors are one line, not Prefect's tracebacks (docs/errors.md)
    startup_gc.resume()  # the CLI's start (imports) is over: the collector back on before any stage runs
    return importlib.import_module("castex_flows")  # lazy: Prefect is imported only after configure()


# --------------------------------------------------------------------------- the API

def texture(mesh: str | Path, prompt: str, out: str | Path, preset: str | Path = "paper", *,
            resume: bool = True, verbose: bool = False, asset_id: str | None = None, **overrides: Any) -> RunResult:
    """Texture one mesh from a prompt: the whole DAG (load → … → export); returns the run's result.

    ``asset_id`` names the exported files and datablocks (:mod:`castex.names`); default: the
    id a castex-made GLB carries, else the mesh file's stem.

    ``resume=True`` reuses finished stages and checkpoints in ``out``. Raises a
    :class:`~castex.errors.CastexError` for bad input or a failed stage.
    """
    cfg = resolve_config(preset, **overrides)
    check_device_without_torch(cfg)  # a settings check: before the mesh is read, where it needs no torch
    prompt = validate_texture_job(mesh, prompt, out, cfg)  # before torch and Prefect load; writes nothing on failure
    check_device(cfg)  # last: asks torch where a GPU device node exists (castex.device)
    result = guarded_run(out, lambda: _flows(out, verbose).texture_asset.texture_asset(
        _abs(mesh), prompt, _abs(out), preset_parameter(preset), override_strings(overrides), resume=resume,
        asset_id=asset_id or source_asset_id(mesh)), mark_interrupted)
    return RunResult.from_run(result["out"])


TRAIN_NAMES = {"albedo": "kd", "roughness": "roughness", "metallic": "metallic", "normal": "normal"}


def train_maps(train: str | list[str] | tuple[str, ...]) -> list[str]:
    """``"albedo,roughness"`` / ``["albedo", "roughness"]`` (map names as users know them) → ``stage_2.train_maps``
    values (``kd``, ``roughness``, ``metallic``, ``normal``)."""
    items = [t.strip().lower() for t in (train.split(",") if isinstance(train, str) else train) if t.strip()]
    bad = [t for t in items if t not in TRAIN_NAMES]
    if bad or not items:
        raise ConfigError(f"unknown map name(s) {', '.join(map(repr, bad))}" if bad else "names no map",
                          setting="--train", hint=f"a comma-separated list of {', '.join(TRAIN_NAMES)}, "
                                                   "e.g. --train roughness,metallic")
    return [m for m in ("kd", "roughness", "metallic", "normal") if m in {TRAIN_NAMES[t] for t in items}]


def refine(mesh: str | Path, prompt: str, diffuse: str | Path | None, out: str | Path, preset: str | Path = "paper", *,
           train: str | list[str] | None = None, freeze_diffuse: bool = False, diffuse_only: bool = False,
           resume: bool = True, verbose: bool = False, asset_id: str | None = None, **overrides: Any) -> RunResult:
    """Stage II on the mesh's own UVs: from another tool's diffuse map, or from the asset's own maps.

    ``asset_id``: as for :func:`texture` (refining castex's own ``asset.glb`` keeps its id).

    ``diffuse``: an image laid out on the mesh's UVs (sRGB PNG/JPEG/TIFF, linear
    EXR), or None to start from the asset's own material (a textured GLB/glTF or
    OBJ + MTL: base colour, metallic-roughness, normal maps; missing maps take
    the DESIGN §4 initial values). The imported maps are stage II's initial and
    frozen-condition maps.
    ``train``: which maps are optimized (``"roughness,metallic"``; names albedo,
    roughness, metallic, normal); the others stay exactly as imported (the export
    writes them back bit-identical). Default: the preset's ``stage_2.train_maps``.
    ``"none"``: no training at all — the asset is imported and exported as it came (its factors, flags and
    images: the identity round trip of issue #21).
    ``freeze_diffuse``: train roughness/metallic/normal; ``diffuse_only``: train kd
    alone (older spellings of ``train``).
    """
    chosen = [flag for flag, on in (("--train", train is not None), ("--freeze-diffuse", freeze_diffuse),
                                    ("--diffuse-only", diffuse_only)) if on]
    if len(chosen) > 1:
        raise ConfigError(f"{' and '.join(chosen)} exclude each other", hint="choose the trained maps once")
    fixed: dict[str, Any] = {"unwrap.mode": "keep", "stage_2.enabled": True}
    if isinstance(train, str) and train.strip().lower() == "none":
        fixed["stage_2.enabled"] = False  # the identity round trip: load → preprocess → unwrap (keep) → export
    elif train is not None:
        fixed["stage_2.train_maps"] = train_maps(train)
    elif freeze_diffuse or diffuse_only:
        fixed["stage_2.train_maps"] = ["roughness", "metallic", "normal"] if freeze_diffuse else ["kd"]
    cfg = resolve_config(preset, **{**overrides, **fixed})
    check_device_without_torch(cfg)  # a settings check: before the mesh is read, where it needs no torch
    prompt = validate_refine_job(mesh, prompt, diffuse, out, cfg)  # before torch is imported
    check_device(cfg)  # last: asks torch where a GPU device node exists (castex.device)
    result = guarded_run(out, lambda: _flows(out, verbose).texture_asset.refine_texture(
        _abs(mesh), prompt, None if diffuse is None else _abs(diffuse), _abs(out), preset_parameter(preset),
        override_strings({**overrides, **fixed}), resume=resume, asset_id=asset_id or source_asset_id(mesh)), mark_interrupted)
    return RunResult.from_run(result["out"])


def batch(manifest: str | Path, out: str | Path, preset: str | Path = "paper", *, concurrency: int = 1,
          runner: str = "threads", address: str | None = None, resume: bool = True, allow_outside: bool = False,
          verbose: bool = False, rerun: str | None = None, **overrides: Any) -> BatchResult:
    """Texture every asset of a CSV/JSON/YAML manifest; a failed asset is a row, not an exception.

    ``runner``: ``threads`` or ``dask`` (``address``: an existing Dask scheduler).
    Manifest rows' own overrides apply after ``overrides``; ``allow_outside`` lets relative mesh paths
    leave the manifest's folder (docs/errors.md). ``rerun="rejected"``: re-texture exactly the rows a
    review rejected (castex/review.py), the rest from the cache, the approved ones untouched.
    """
    cfg = resolve_config(preset, **overrides)  # validate the preset and overrides before starting anything
    validate_batch_job(manifest, out, str(preset), override_strings(overrides), concurrency, runner, allow_outside)
    if rerun is not None:
        apply_decisions([], read_decisions(manifest), rerun, lambda a: 0)  # refuses a bad choice or file now
    check_device(cfg)  # last: asks torch where a GPU device node exists (castex.device)
    summary = guarded_run(out, lambda: _flows(out, verbose).library.texture_library(
        str(manifest), str(out), preset=str(preset), overrides=override_strings(overrides), concurrency=concurrency,
        runner=runner, address=address, resume=resume, allow_outside=allow_outside, rerun=rerun), mark_interrupted)
    library = Path(summary["out"])
    return BatchResult(out=library, index=library / "index.html", assets=list(summary["assets"]),
                       ok=int(summary["ok"]), failed=int(summary["failed"]))


def overrides_from_strings(pairs: Iterable[str]) -> dict[str, Any]:
    """CLI ``--set KEY=VALUE`` strings (YAML values) as the ``{dotted key: value}`` the API takes."""
    out: dict[str, Any] = {}
    for text in pairs:
        keys, value = parse_override(text)
        out.pop(".".join(keys), None)  # re-inserted last: a repeated --set wins over the earlier one
        out[".".join(keys)] = value
    return out


__all__ = ["texture", "refine", "train_maps", "batch", "RunResult", "BatchResult", "resolve_config", "check_device"]
