"""The DAG as data: every stage declared once; pipelines are ordered lists of stage names.

A :class:`Stage` says what a node reads and writes:

- ``reads``: ``{role: source}`` files it is handed. A source is ``"<stage>.<output>"``
  (a file an earlier node wrote) or ``"run.<name>"`` (a file the user gave:
  ``run.mesh``, ``run.diffuse``); a tuple of sources means "the first one the
  pipeline has" (stage II reads stage I's maps, or refine's imported ones:
  ``import_diffuse`` for a bare map, ``import_asset`` for the asset's own maps).
- ``config``: the config fields it reads, as dotted paths; a section name
  (``"stage_1"``) means every leaf under it, so a field added to a section is
  picked up without editing this file. The stage is handed a config in which
  every *other* field has its default (:func:`project_config`): a field it did
  not declare cannot change what it does, so it cannot make its key stale.
- ``config_files``: config fields that name files; their *contents* are hashed
  (with the files a loader discovers next to them, see ``discover``).
- ``params``: run values it reads besides files and config (the prompt; the export's asset id).
- ``writes``: the outputs later nodes may read (every stage also writes ``report``).
- ``impl_field``: the config field naming its implementation, looked up as
  ``plugins.get("stage", "<stage>.<impl>")``; the built-in one is ``castex``.
- ``code``: extra castex packages whose source counts (plugins it looks up by name).
- ``weights``: a function of the config giving the identity of the model weights used.
- ``plugin_fields``: ``(kind, config field)`` pairs naming plugins the stage looks up
  besides its implementation (the export's profile): their code version counts.

The cache key of a node (:func:`static_key`, completed by the flow with the
content hashes of its input files) covers all of that plus the node's code
version (:func:`castex.cache.code_version`) and the keys of the nodes it reads
from; see docs/internals.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from ..config import CastexConfig
from ..errors import CastexError, ConfigError
from .. import cache, plugins
from ..io import sha256_file
from ..mesh.load import referenced_files
from ..data import BUILTIN_ENVMAPS
from ..cache import digest, object_version, weights_identity

BUILTIN_IMPL = "castex"
WRAPPER_MODULES = ("castex_flows.tasks", "castex.stages.dag")  # the code every node runs through


@dataclass(frozen=True)
class Stage:
    name: str
    reads: dict[str, str | tuple[str, ...]] = field(default_factory=dict)
    config: tuple[str, ...] = ()
    writes: tuple[str, ...] = ()
    params: tuple[str, ...] = ()
    config_files: tuple[str, ...] = ()
    impl_field: str | None = None
    code: tuple[str, ...] = ()
    weights: Callable[[CastexConfig], Any] | None = None
    plugin_fields: tuple[tuple[str, str], ...] = ()
    enabled_field: str | None = None  # the pipeline skips the node when this field is false
    oom_section: str | None = None  # halve its views per step on CUDA out-of-memory

    @property
    def module(self) -> str:
        return f"castex.stages.{self.name}"


def _guidance(cfg: CastexConfig):
    """The guidance whose text encoder makes the prompt embeddings (stage I's unless it is off)."""
    return cfg.stage_1.guidance if cfg.stage_1.enabled else cfg.stage_2.guidance


def _text_encoder_weights(cfg: CastexConfig) -> Any:
    g = _guidance(cfg)
    return weights_identity(g.text_encoder_id, g.model_path)


def _guidance_weights(section: str) -> Callable[[CastexConfig], Any]:
    def identity(cfg: CastexConfig) -> Any:
        g = getattr(cfg, section).guidance
        return weights_identity(g.model_id, g.model_path)

    return identity


_TEXT_FIELDS = ("text_encoder_id", "model_path", "view_prompts", "view_prompt_wording", "negative_prompt",
                "view_front_deg", "view_overhead_deg")
_EVAL_RENDER_FIELDS = ("hdri", "strength", "samples", "resolution", "hdri_rotation_deg", "denoise", "distance",
                       "views_file", "device", "view_transform", "blender_python", "render_timeout_s", "protocol",
                       "blender_executable")
_MESH, _UV, _EMB, _LIGHT = "mesh", "unwrap.mesh", "encode_prompt.embeddings", "prepare_light.light"

STAGES: dict[str, Stage] = {s.name: s for s in (
    Stage("load", reads={"mesh": "run.mesh"}, writes=(_MESH,)),
    Stage("preprocess", reads={"mesh": "load.mesh"}, config=("mesh",), writes=(_MESH,), impl_field="mesh.impl"),
    Stage("unwrap", reads={"mesh": "preprocess.mesh"}, config=("unwrap", "texture.size"), writes=(_MESH,),
          impl_field="unwrap.impl"),
    Stage("encode_prompt", params=("prompt",), writes=("embeddings",), weights=_text_encoder_weights,
          config=("stage_1.enabled", *(f"stage_{i}.guidance.{f}" for i in (1, 2) for f in _TEXT_FIELDS)),
          code=("castex.guidance",)),
    Stage("prepare_light", config=("render.envmap", "render.envmap_scale", "render.envmap_clip_8bit",
                                   "render.prefilter_base_res"),
          config_files=("render.envmap",), writes=("light",)),
    Stage("stage_1", reads={"uv_mesh": _UV, "embeddings": _EMB, "light": _LIGHT}, writes=("maps",),
          config=("stage_1", "texture", "render", "seed"), config_files=("stage_1.guidance.reference_mesh",),
          impl_field="stage_1.impl", enabled_field="stage_1.enabled", oom_section="stage_1",
          code=("castex.guidance", "castex.render"), weights=_guidance_weights("stage_1")),
    Stage("import_diffuse", reads={"diffuse": "run.diffuse"}, config=("texture",), writes=("maps",)),
    Stage("import_asset", reads={"uv_mesh": _UV}, config=("texture", "unwrap.merge_materials"), writes=("maps",)),
    Stage("stage_2", reads={"uv_mesh": _UV, "embeddings": _EMB, "light": _LIGHT,
                            "input_maps": ("stage_1.maps", "import_diffuse.maps", "import_asset.maps")},
          config=("stage_2", "render", "seed"), config_files=("stage_2.guidance.reference_mesh",),
          writes=("maps",), impl_field="stage_2.impl", enabled_field="stage_2.enabled", oom_section="stage_2",
          code=("castex.guidance", "castex.render"), weights=_guidance_weights("stage_2")),
    Stage("export", reads={"uv_mesh": _UV, "maps": ("stage_2.maps", "stage_1.maps", "import_asset.maps")}, params=("prompt", "asset_id"),
          config=("export", "seed", "preset"), impl_field="export.impl", code=("castex.export",),
          plugin_fields=(("export_profile", "export.profile"),)),  # glb: if in formats
    Stage("evaluate", reads={"glb": "export.glb"}, config=tuple(f"eval.{f}" for f in _EVAL_RENDER_FIELDS),
          config_files=("eval.hdri", "eval.views_file"), impl_field="eval.impl", enabled_field="eval.enabled"),
    Stage("qa", reads={"glb": "export.glb", "light": _LIGHT}, enabled_field="qa.enabled", code=("castex.qa",),
          config=("qa", "mesh.target_extent", "render.rasterizer", "render.rotate_light",
                  *(f"render.{f}" for f in ("fov_deg", "radius", "radius_scale", "elevation_deg", "azimuth_deg")))),
)}

PIPELINES: dict[str, tuple[str, ...]] = {
    "texture_asset": ("load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "stage_1", "stage_2",
                      "export", "qa", "evaluate"),
    "refine_texture": ("load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "import_diffuse",
                       "stage_2", "export", "qa", "evaluate"),
    "refine_asset": ("load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "import_asset",
                     "stage_2", "export", "qa", "evaluate"),
}

# Config fields no DAG stage reads, and who reads them instead (checked by tests/test_dag.py).
READ_OUTSIDE_THE_DAG = {
    "eval.inception_weights": "castex eval (FID/KID features)",
    "eval.feature_extractor": "castex eval (FID/KID features)",
    "eval.image_size": "castex eval (FID/KID features)",
    "eval.kid_subsets": "castex eval (KID)",
    "eval.kid_subset_size": "castex eval (KID)",
    "eval.metric_device": "castex eval (FID/KID features)",
    "eval.inception_preprocess": "castex eval (FID/KID features)",
    "orchestration.stage_timeout_s": "castex_flows (Prefect task timeouts)",
    "orchestration.gpu_tag": "castex_flows (Prefect tag of the GPU stages)",
}


# --- config fields ---------------------------------------------------------------------
def leaf_fields(model: type = CastexConfig, prefix: str = "") -> list[str]:
    """Every leaf field of a pydantic config model as a dotted path (nested sections expanded)."""
    from pydantic import BaseModel

    out: list[str] = []
    for name, info in model.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out += leaf_fields(ann, f"{prefix}{name}.")
        else:
            out.append(f"{prefix}{name}")
    return out


def covers(declared: str, leaf: str) -> bool:
    return leaf == declared or leaf.startswith(declared + ".")


def fields_read(stage: Stage) -> list[str]:
    """The leaf config fields ``stage`` reads (its declared paths expanded), plus its impl field."""
    declared = (*stage.config, *((stage.impl_field,) if stage.impl_field else ()))
    return [leaf for leaf in leaf_fields() if any(covers(d, leaf) for d in declared)]


def unused_fields() -> list[str]:
    """Leaf config fields no stage reads and no pipeline switches on (should be only READ_OUTSIDE_THE_DAG)."""
    read = {f for s in STAGES.values() for f in fields_read(s)}
    read |= {s.enabled_field for s in STAGES.values() if s.enabled_field}
    return [leaf for leaf in leaf_fields() if leaf not in read]


def get_field(data: dict, path: str) -> Any:
    for part in path.split("."):
        data = data[part]
    return data


def _set_field(data: dict, path: str, value: Any) -> None:
    *head, last = path.split(".")
    for part in head:
        data = data[part]
    data[last] = value


def project_config(cfg: CastexConfig, stage: Stage) -> CastexConfig:
    """``cfg`` with every field ``stage`` does not declare reset to its default (see module docstring)."""
    full = cfg.model_dump(mode="json")
    view = CastexConfig().model_dump(mode="json")
    for leaf in fields_read(stage):
        _set_field(view, leaf, get_field(full, leaf))
    return CastexConfig.model_validate(view)


# --- implementations ---------------------------------------------------------------------
def impl_name(stage: Stage, cfg: CastexConfig) -> str:
    return get_field(cfg.model_dump(mode="json"), stage.impl_field) if stage.impl_field else BUILTIN_IMPL


def implementation(stage: Stage, cfg: CastexConfig) -> Callable[..., dict]:
    """The callable ``node(inputs, cfg, out_dir, params) -> {output: path}`` the config names."""
    return plugins.get("stage", f"{stage.name}.{impl_name(stage, cfg)}")


# --- planning and keys ---------------------------------------------------------------------
@dataclass
class Node:
    stage: Stage
    sources: dict[str, str]  # role -> "<stage>.<output>" or "run.<name>"
    key: str  # static key: everything but the contents of the files written by earlier nodes


def plan(pipeline: str, cfg: CastexConfig, params: dict[str, Any], run_files: dict[str, str | Path]) -> list[Node]:
    """The nodes ``pipeline`` runs for ``cfg``, wired to their sources, each with its static key."""
    names = [n for n in PIPELINES[pipeline]
             if not STAGES[n].enabled_field or get_field(cfg.model_dump(mode="json"), STAGES[n].enabled_field)]
    done: dict[str, Node] = {}
    for name in names:
        stage = STAGES[name]
        sources: dict[str, str] = {}
        for role, src in stage.reads.items():
            options = (src,) if isinstance(src, str) else src
            found = [o for o in options if o.split(".")[0] in done or (o.startswith("run.") and o[4:] in run_files)]
            if not found:
                raise CastexError(f"{pipeline}: stage {name} needs {' or '.join(options)}, which this run does not "
                                  f"produce", hint="enable stage_1, or use `castex refine --diffuse`")
            sources[role] = found[0]
        view = project_config(cfg, stage).model_dump(mode="json")
        impl = implementation(stage, cfg)
        parts = {
            "stage": name,
            "impl": {"name": impl_name(stage, cfg), **object_version(impl)},
            "code": cache.code_version(tuple(sorted({stage.module, *WRAPPER_MODULES, *stage.code}))),
            "config": {leaf: get_field(view, leaf) for leaf in fields_read(stage)},
            "config_files": {f: file_identity(get_field(view, f)) for f in stage.config_files},
            "params": {p: params.get(p) for p in stage.params},
            "weights": stage.weights(cfg) if stage.weights else None,
            "upstream": {role: done[s.split(".")[0]].key for role, s in sources.items() if not s.startswith("run.")},
            "run_files": {role: file_identity(run_files[s[4:]]) for role, s in sources.items() if s.startswith("run.")},
        }
        if stage.plugin_fields:  # only then: the keys of the other stages stay what they were
            parts["plugins"] = {f: _plugin_version(kind, get_field(view, f)) for kind, f in stage.plugin_fields}
        done[name] = Node(stage, sources, digest(parts))
    return list(done.values())


def _plugin_version(kind: str, name: str) -> dict[str, str]:
    """Code identity of plugin ``name`` of ``kind`` (an unknown one is refused later, with its own message)."""
    try:
        return {"name": name, **object_version(plugins.get(kind, name))}
    except ConfigError:
        return {"name": name, "unknown": "true"}


def file_identity(path: str | Path | None) -> Any:
    """Content hash of a user file and of every file its loader would discover next to it."""
    if path is None:
        return None
    if str(path).startswith("builtin:"):  # a light shipped with castex (render.envmap): hash its file too
        path = BUILTIN_ENVMAPS.get(str(path))
        if path is None:  # the procedural studio: code, covered by the stage's code version
            return "builtin"
    path = Path(path).expanduser()
    if not path.is_file():
        return f"missing:{path}"
    deps = referenced_files(path)
    return {"sha256": sha256_file(path),
            "discovered": {str(p.relative_to(path.parent)) if p.is_relative_to(path.parent) else str(p):
                           (sha256_file(p) if p.is_file() else "missing") for p in deps}}


def runtime_key(node: Node, inputs: dict[str, str | Path]) -> str:
    """The static key completed with the contents of the files the node is handed."""
    return digest({"static": node.key, "inputs": {r: sha256_file(p) for r, p in sorted(inputs.items())
                                                  if not node.sources[r].startswith("run.")}})


def downstream(pipeline: Iterable[Node], changed: set[str]) -> set[str]:
    """The names of nodes in ``changed`` and every node that reads from them (transitively)."""
    out = set(changed)
    for node in pipeline:
        if any(s.split(".")[0] in out for s in node.sources.values()):
            out.add(node.stage.name)
    return out


def drawing(pipeline: str = "texture_asset") -> str:
    """Text drawing of a pipeline's edges, every optional node on (docs/internals.md embeds it; a test
    keeps the two equal)."""
    lines, seen = [], []
    for name in PIPELINES[pipeline]:
        srcs = []
        for src in STAGES[name].reads.values():
            options = (src,) if isinstance(src, str) else src
            srcs.append(next(o for o in options if o.startswith("run.") or o.split(".")[0] in seen))
        seen.append(name)
        lines.append(f"{name:<15}◄─ {', '.join(srcs) if srcs else '(config and prompt only)'}")
    return "\n".join(lines)
