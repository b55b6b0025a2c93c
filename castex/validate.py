"""Everything about a job that can be checked without running a stage, checked first.

The CLI calls one ``validate_*_job`` function per command *before* Prefect is
imported or anything is written (docs/errors.md): a bad mesh, prompt, setting,
manifest row or output folder is reported in well under 2 s as one
:class:`~castex.errors.CastexError`, and the disk is left as it was.

What is checked here and not again later is only what cannot change between
the check and the run (the stages still validate their own inputs).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable

from .errors import ConfigError, InputError, CastexError
from .io import check_regular
from .manifest import read_manifest, validate_prompt
from .mesh.load import check_mesh_file, load_mesh, obj_without_uv_token, referenced_files
from .images import check_image, read_image
from .names import AssetNames
from . import plugins
from .config import MAX_EXPORT_SIZE, load_config


# --------------------------------------------------------------------------- single values
def _first_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (``lstat``: a dangling link counts as existing)."""
    current = path
    while True:
        try:
            current.lstat()
            return current
        except FileNotFoundError:
            if current.parent == current:
                return current
            current = current.parent
        except NotADirectoryError:  # a file somewhere above: keep climbing to find it
            current = current.parent


def validate_output_dir(out: str | Path, inputs: Iterable[str | Path | None] = (), setting: str = "-o") -> Path:
    """``-o`` can be created (or reused) and does not hold or sit beside the inputs → its absolute path.

    Refused: ``-o`` naming a file, a path below a file, a folder this user cannot
    write, the folder an input file is in, or a folder containing an input (the
    run's outputs — ``asset.obj``, ``albedo.png``, ``manifest.json`` — would then
    be written over or next to the files they were made from). Creates nothing.
    """
    out = Path(os.path.abspath(Path(out).expanduser()))
    existing = _first_existing(out)
    if existing == out:
        if not out.is_dir():
            raise InputError("exists and is not a folder", path=out, hint="choose a folder for -o")
    elif not existing.is_dir():
        raise InputError(f"cannot be created: {existing} is a file", path=out,
                         hint="choose an output folder that is not below a file")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"cannot be written ({existing} is not writable)", path=out,
                         hint="choose a folder you can write to")
    real_out = out.resolve()
    if existing == out:
        _refuse_symlinks_below(out)
    for item in inputs:
        if item is None:
            continue
        try:
            source = Path(item).resolve()
        except (OSError, RuntimeError):  # a symlink loop: the input check names it
            continue
        folder = source if source.is_dir() else source.parent
        if folder == real_out:
            raise InputError(f"is the folder of the input {source}", path=out,
                             hint="write the run to its own folder, e.g. -o runs/NAME")
        if real_out in source.parents:
            raise InputError(f"contains the input {source}; the run's outputs could overwrite it", path=out,
                             hint="write the run to a folder that holds no inputs")
    return out


def _refuse_symlinks_below(out: Path) -> None:
    """Refuse an existing ``-o`` that holds a symlink anywhere below it.

    castex writes only below ``-o`` and never through a symlink it did not create
    (it creates none): a planted ``RUN/textures -> /elsewhere`` or
    ``RUN/.castex.lock -> ~/.bashrc`` would otherwise redirect its writes. The walk
    does not follow links (``os.walk`` default), so a link loop cannot stall it.
    """
    for top, dirs, files in os.walk(out):
        for name in dirs + files:
            path = Path(top) / name
            if path.is_symlink():
                raise InputError(f"holds the symlink {path} -> {os.readlink(path)}; castex never writes through a "
                                 "symlink it did not create", path=out,
                                 hint="remove the symlink, or choose a new -o folder")


def _mesh_inputs(mesh: str | Path) -> list[Path]:
    """The mesh and the files it names (MTL, maps, glTF buffers/images): -o must hold none of them."""
    path = Path(mesh)
    if not path.is_file() or not os.access(path, os.R_OK):  # the mesh's own check then names the problem
        return [path]
    return [path, *referenced_files(path)]


def _existing_file(value: str | Path | None, setting: str) -> Path | None:
    if value in (None, ""):
        return None
    path = Path(value).expanduser()
    if not path.is_file():
        if path.exists() and not path.is_dir():  # a FIFO, device or socket: opening it could block for ever
            check_regular(path, what=setting, referrer=path)
        raise InputError(f"file {str(value)!r} not found" if not path.is_dir() else f"{str(value)!r} is a folder, not a file",
                         setting=setting, hint="check the path")
    return check_regular(path, what=setting, referrer=path)


def _envmap_file(value: str | Path | None, setting: str) -> Path | None:
    """An envmap setting's file (checked), or None for a ``builtin:`` light (the config model checks the name)."""
    if value is not None and str(value).startswith("builtin:"):
        return None
    return _existing_file(value, setting)


ENVMAP_FINITE_CHECK_PIXELS = 8192 * 4096  # decode and check finiteness up to this size (~0.4 GB float32)
MAX_NONFINITE_FRACTION = 0.01


def check_envmap(path: Path, setting: str) -> None:
    """An HDR/EXR light file is an image within the pixel budget, 2:1 lat-long, and (up to 8192×4096)
    at most 1 % non-finite pixels — checked here without torch, before any stage (the stage would
    otherwise zero the NaNs and the optimization would fail far from the cause)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key in _ENVMAPS_CHECKED:  # a batch validates the same light once per row
        return
    width, height = check_image(path)
    if abs(width - 2 * height) > 1:
        raise InputError(f"environment map is {width}×{height}, not a 2:1 lat-long image", path=path,
                         hint=f"convert it to equirectangular (2:1) first, or fix {setting}")
    if width * height > ENVMAP_FINITE_CHECK_PIXELS:
        return
    import numpy as np

    pixels = read_image(path)
    if pixels.dtype.kind == "f":
        bad = float((~np.isfinite(pixels)).any(axis=-1).mean())
        if bad > MAX_NONFINITE_FRACTION:
            raise InputError(f"environment map has {bad:.0%} NaN/inf pixels", path=path,
                             hint="re-export the HDR/EXR with finite values (castex zeroes at most 1 % of them)")
    _ENVMAPS_CHECKED.add(key)


_ENVMAPS_CHECKED: set[tuple[str, int, int]] = set()


def check_mesh_settings(data, mesh: str | Path, cfg) -> None:
    """What a stage would refuse later about this mesh and these settings, refused now (before Prefect):
    ``mesh.max_faces`` (the preprocess stage), ``export.names`` templates that give a name Blender would
    cut or a file name with odd characters (the export stage) and ``--uv keep`` without usable UVs (unwrap)."""
    import numpy as np

    limit = cfg.mesh.max_faces
    faces = int(len(data.faces))
    if faces > limit and (cfg.mesh.decimate_to is None or cfg.mesh.decimate_to > limit):
        raise InputError(f"has {faces} faces, more than mesh.max_faces={limit}", path=mesh,
                         hint=f"decimate it: --set mesh.decimate_to={limit} (or raise --set mesh.max_faces=N)")
    # the export's names (templates × this id × these slots), which the export stage would refuse after the run
    slots = list(data.meta.get("material_names") or []) if data.num_materials > 1 and not cfg.unwrap.merge_materials \
        else [None]
    AssetNames.build(Path(mesh).stem, slots or [None], cfg.export.names.model_dump())
    if cfg.unwrap.mode == "keep" and (data.uvs is None or not np.isfinite(data.uvs).all()):
        raise _no_usable_uvs(mesh, "none in the file" if data.uvs is None else "NaN/inf UV coordinates")


def _no_usable_uvs(mesh: str | Path, why: str) -> InputError:
    return InputError(f"--uv keep: the mesh has no usable UVs ({why})", path=mesh,
                      hint="use --uv auto (unwrap with xatlas) or give the mesh UVs")


def validate_config(cfg) -> None:
    """Cross-field checks pydantic's per-field ranges do not cover, and the files settings name."""
    if not (cfg.stage_1.enabled or cfg.stage_2.enabled):
        raise ConfigError("both stage_1 and stage_2 are disabled: nothing to optimize", setting="stage_1.enabled",
                          hint="enable at least one: --set stage_1.enabled=true")
    envmap = _envmap_file(cfg.render.envmap, "render.envmap")
    if envmap is not None:
        check_envmap(envmap, "render.envmap")
    if cfg.eval.enabled:
        _existing_file(cfg.eval.blender_python, "eval.blender_python")
        _existing_file(cfg.eval.hdri, "eval.hdri")
    if cfg.export.profile not in plugins.names("export_profile"):  # before any stage runs, not at the export
        raise ConfigError(f"unknown export profile {cfg.export.profile!r}", setting="export.profile",
                          hint=f"installed profiles: {', '.join(plugins.names('export_profile'))} (docs/export.md)")
    for stage in ("stage_1", "stage_2"):
        model_path = getattr(cfg, stage).guidance.model_path
        if model_path and not Path(model_path).expanduser().is_dir():
            raise ConfigError(f"folder {model_path!r} not found", setting=f"{stage}.guidance.model_path",
                              hint="point it at a local copy laid out like the Hugging Face repository")


def validate_mesh(mesh: str | Path, setting: str = "mesh"):
    """Load the mesh (structure, containment, image budgets, NaN/degenerate checks) → :class:`MeshData`."""
    return load_mesh(Path(mesh))


# --------------------------------------------------------------------------- jobs
def validate_texture_job(mesh: str | Path, prompt: str, out: str | Path, cfg) -> str:
    """``castex texture``: → the cleaned prompt; raises a :class:`CastexError` on the first problem."""
    prompt = validate_prompt(prompt)
    validate_config(cfg)
    validate_output_dir(out, [*_mesh_inputs(mesh), _envmap_file(cfg.render.envmap, "render.envmap")])
    if cfg.unwrap.mode == "keep" and Path(mesh).suffix.lower() == ".obj" and obj_without_uv_token(mesh):
        # known without loading the mesh (trimesh's import): within the 2 s. First what load_mesh checks first, so a
        # broken file is named as it would be (only here: a mesh with UVs is checked once, by load_mesh)
        check_mesh_file(mesh)
        raise _no_usable_uvs(mesh, "none in the file")
    data = validate_mesh(mesh)
    check_mesh_settings(data, mesh, cfg)
    return prompt


def validate_refine_job(mesh: str | Path, prompt: str, diffuse: str | Path | None, out: str | Path, cfg) -> str:
    """``castex refine``: the texture checks, plus the mesh's UVs and either the diffuse map (header, pixel
    budget) or, without one, the asset's own textures (one material, at least one map)."""
    prompt = validate_prompt(prompt)
    validate_config(cfg)
    diffuse_path = _existing_file(diffuse, "--diffuse") if diffuse is not None else None
    validate_output_dir(out, [*_mesh_inputs(mesh), diffuse_path, _envmap_file(cfg.render.envmap, "render.envmap")])
    if diffuse_path is not None:
        check_image(diffuse_path)
    data = validate_mesh(mesh)
    if diffuse_path is None:
        from .stages.import_asset import check_asset  # lazy: imports torch; every other check of the job runs before this one

        check_asset(data, mesh, cfg.unwrap.merge_materials)
    elif data.uvs is None:
        raise InputError("has no UVs, so the diffuse map cannot be laid onto it", path=mesh,
                         hint="refine needs the mesh the diffuse map was made for, with its UVs")
    if diffuse_path is not None and data.num_materials > 1 and not cfg.unwrap.merge_materials:
        # one diffuse map cannot be one texture set per material (castex.materials)
        raise InputError(f"has {data.num_materials} materials, but --diffuse is one map", path=mesh,
                         hint="pass --merge-materials to lay the one map onto all faces' UVs")
    check_mesh_settings(data, mesh, cfg)  # after refine's own UV messages, which say more
    return prompt


def validate_batch_job(manifest: str | Path, out: str | Path, preset: str, overrides: list[str], concurrency: int,
                       runner: str = "threads", allow_outside: bool = False) -> list[dict[str, Any]]:
    """``castex batch``: the manifest (every row, its overrides on top of preset + --set) → its assets.

    Mesh *contents* are not loaded here: a broken mesh fails its own asset at
    run time and the library goes on (the manifest itself must be sound).
    """
    if concurrency < 1:
        raise ConfigError(f"must be at least 1, not {concurrency}", setting="--concurrency",
                          hint="the number of assets processed at once, e.g. --concurrency 2")
    if runner not in ("threads", "dask"):
        raise ConfigError(f"unknown runner {runner!r}", setting="--runner", hint="use threads or dask")
    validate_config(load_config(preset, list(overrides)))
    assets = read_manifest(manifest, allow_outside=allow_outside)
    for asset in assets:
        try:
            validate_config(load_config(preset, list(overrides) + asset["overrides"]))
        except CastexError as exc:
            subject = exc.setting or (str(exc.path) if exc.path else "")
            raise ConfigError(f"asset {asset['row']} ({asset['id']}): {subject + ': ' if subject else ''}{exc.what}",
                              path=Path(manifest), hint=exc.hint) from None
    validate_output_dir(out, [manifest, *(a["mesh"] for a in assets)])
    return assets


def validate_render_job(mesh: str | Path, out: str | Path, textures: str | Path | None,
                        envmap: str | Path | None) -> None:
    """``castex render``: the files exist, ``-o`` can be created (the mesh is loaded by the command itself)."""
    if textures is not None and not Path(textures).exists():
        raise InputError("--textures not found", path=textures, hint="pass a folder of maps or a maps.pt")
    textures_path = Path(textures) if textures is not None else None
    if textures_path is not None and textures_path.is_file():
        check_regular(textures_path, what="--textures")
    envmap_path = _envmap_file(envmap, "--envmap")
    if envmap_path is not None:
        check_envmap(envmap_path, "--envmap")
    validate_output_dir(out, [*_mesh_inputs(mesh), textures_path, envmap_path])
    check_mesh_file(Path(mesh))


def validate_export_job(source: str | Path, out: str | Path, size: str | int | None = None) -> None:
    """``castex export``: ``--size`` within bounds, ``-o`` can be created and is neither the run being
    exported nor holds it (the source itself is checked by :func:`castex.export.reexport.reexport`)."""
    if size is not None:
        text = str(size).strip().lower()
        if text not in ("1k", "2k", "4k") and not (text.isdigit() and 16 <= int(text) <= MAX_EXPORT_SIZE):
            raise ConfigError(f"{size!r} is not 1k, 2k, 4k or a number of texels from 16 to {MAX_EXPORT_SIZE}",
                              setting="--size", hint=f"the maps are resampled to at most {MAX_EXPORT_SIZE}² "
                                                     "(the image pixel budget), e.g. --size 4k")
    validate_output_dir(out, [source])
