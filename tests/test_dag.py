"""The DAG as data (castex.stages.dag): declarations, cache keys, no pickles, deterministic bytes.

Known answer for the config walk: a hand-written table of who reads each field
(EXPECTED_READERS, from the stage code, independent of dag.STAGES). The
declarations must equal it, and a changed field must change exactly the keys of
those readers and of the stages downstream of them (and of no other); a field
nobody reads must show up as unused. Keys are computed the way the flow computes them (``dag.plan``), in
process, without running any stage.
"""

from __future__ import annotations

import json
import pickle
import textwrap
import typing
from pathlib import Path

import pytest
import torch

from castex import plugins
from castex.config import CastexConfig, load_config
from castex.errors import CastexError, ConfigError
from castex.stages import dag

REPO = Path(__file__).resolve().parents[1]


class Payload:
    """A pickle whose loading writes a marker file (stands in for arbitrary code)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (Path(self.marker), "code ran"))


def payload_bytes(marker: Path) -> bytes:
    data = pickle.dumps(Payload(marker))
    pickle.loads(data)  # the payload is real: loading it runs code
    assert marker.is_file()
    marker.unlink()
    return data


def torch_payload(marker: Path, path: Path) -> None:
    torch.save(Payload(marker), path)


@pytest.fixture(scope="module", autouse=True)
def walk_plugins():
    """A second implementation of every stage, so `<stage>.impl` has another valid value."""
    for name in dag.STAGES:
        plugins.register("stage", f"{name}.walk-test", lambda *a: {}, source="test")
    yield
    for name in dag.STAGES:
        plugins._registry["stage"].pop(f"{name}.walk-test", None)


def keys(pipeline: str, cfg: CastexConfig, files: dict) -> dict[str, str]:
    return {n.stage.name: n.key for n in dag.plan(pipeline, cfg, {"prompt": "a cow"}, files)}


def _annotation(leaf: str):
    model: typing.Any = CastexConfig
    *head, last = leaf.split(".")
    for part in head:
        model = model.model_fields[part].annotation
    return model.model_fields[last].annotation


def other_values(leaf: str, value):
    """Candidate values different from ``value`` (the first that validates is used)."""
    ann = _annotation(leaf)
    args = [a for a in typing.get_args(ann) if a is not type(None)]
    literals = [x for a in (ann, *args) if typing.get_origin(a) is typing.Literal for x in typing.get_args(a)]
    if leaf.endswith(".impl"):
        return ["walk-test"]
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return [value + 1, value - 1, value * 2, value * 0.5, value + 0.1, value - 0.01]
    if isinstance(value, list) and value and all(isinstance(x, (int, float)) for x in value):  # tuples
        return [[value[0] * 0.9, *value[1:]], [value[0] + 0.01, *value[1:]]]
    if isinstance(value, list):
        inner = [x for a in typing.get_args(ann) for x in typing.get_args(a)]
        return [value[:-1], [*value, *(x for x in inner if x not in value)][:len(value) + 1]]
    if isinstance(value, str) and value.startswith("builtin:"):  # render.envmap: the other shipped light
        return [x for x in ("builtin:studio", "builtin:mud_road_puresky") if x != value]
    if isinstance(value, str):
        return [x for x in literals if x != value] + [value + "-changed"]
    if value is None:
        return [512, 1, 2.0, "changed.file", *literals]
    if isinstance(value, dict):  # orchestration.stage_timeout_s
        return [{**value, "stage_1": 60.0}]
    return []


def _nest(leaf: str, value) -> dict:
    out: typing.Any = value
    for part in reversed(leaf.split(".")):
        out = {part: out}
    return out


# Who reads each config field, written by hand from the stage code (castex/stages/*.py, castex/stages/texturing.py,
# castex/optimize.py), NOT from dag.STAGES: the walk below checks the declarations and the cache keys against it,
# so a wrong or missing declaration fails. Rules are (leaf or dotted prefix, readers); the longest match wins.
_TEXT = ("text_encoder_id", "model_path", "view_prompts", "view_prompt_wording", "negative_prompt",
         "view_front_deg", "view_overhead_deg")  # encode_prompt.py reads these of the guidance it encodes for
_QA_RENDER = ("rasterizer", "rotate_light", "fov_deg", "radius", "radius_scale", "elevation_deg", "azimuth_deg")
EXPECTED_READERS: dict[str, set[str]] = {
    "mesh": {"preprocess"},                                    # preprocess.py: cfg.mesh
    "mesh.target_extent": {"preprocess", "qa"},                # qa.py: check_asset(..., cfg.mesh.target_extent)
    "unwrap": {"unwrap"},                                      # unwrap.py: cfg.unwrap
    "unwrap.merge_materials": {"unwrap", "import_asset"},      # import_asset.py: check_asset(..., merge_materials)
    "texture": {"stage_1", "import_diffuse", "import_asset"},  # texturing.initial_maps, maps_from_images
    "texture.size": {"unwrap", "stage_1", "import_diffuse", "import_asset"},  # unwrap.py: cfg.texture.size
    "stage_1": {"stage_1"},
    "stage_1.enabled": {"stage_1", "encode_prompt"},          # encode_prompt picks stage II's encoder when off
    **{f"stage_{i}.guidance.{f}": {f"stage_{i}", "encode_prompt"} for i in (1, 2) for f in _TEXT},
    "stage_2": {"stage_2"},
    "render": {"stage_1", "stage_2"},                          # texturing.py: Renderer(..., cfg.render)
    **{f"render.{f}": {"stage_1", "stage_2", "prepare_light"}  # prepare_light.py
       for f in ("envmap", "envmap_scale", "envmap_clip_8bit", "prefilter_base_res")},
    # qa.py: check_asset(glb, light, cfg.qa, cfg.render, ...) uses the camera and rasterizer fields; its
    # cfg.render.envmap_scale is only the fallback without a light input, which the DAG always gives it
    **{f"render.{f}": {"stage_1", "stage_2", "qa"} for f in _QA_RENDER},
    "seed": {"stage_1", "stage_2", "export"},                  # texturing.py seeds; export.py: cfg.seed (previews)
    "preset": {"export"},                                      # export.py: cfg.preset (GLB extras)
    "export": {"export"},
    "qa": {"qa"},
    "eval": {"evaluate"},                                      # evaluate.py: the render protocol fields
    # read by `castex eval` (the metrics), not by the evaluate stage's renders
    **{f"eval.{f}": set() for f in ("inception_weights", "feature_extractor", "image_size", "kid_subsets",
                                    "kid_subset_size", "metric_device", "inception_preprocess")},
    "orchestration": set(),                                    # castex_flows only (Prefect timeouts, tags)
}


def expected_readers(leaf: str) -> set[str]:
    rules = [r for r in EXPECTED_READERS if leaf == r or leaf.startswith(r + ".")]
    assert rules, f"{leaf}: no hand-written reader rule (add one to EXPECTED_READERS from the stage code)"
    return EXPECTED_READERS[max(rules, key=len)]


def test_declared_readers_equal_the_hand_written_table():
    """dag.STAGES' declarations against EXPECTED_READERS, leaf by leaf (the table is the known answer)."""
    wrong = {}
    for leaf in dag.leaf_fields():
        declared = {n for n, s in dag.STAGES.items() if leaf in dag.fields_read(s) or s.enabled_field == leaf}
        if declared != expected_readers(leaf):
            wrong[leaf] = (sorted(declared), sorted(expected_readers(leaf)))
    assert not wrong, f"declared vs hand-written readers: {wrong}"


def test_every_config_field_changes_exactly_its_consumers_and_downstream(spot_obj, tmp_path):
    """Walks every leaf of CastexConfig (EXPECTED_READERS, written from the stage code, says who reads it)."""
    diffuse = spot_obj.parent / "spot_texture.png"
    runs = {"texture_asset": {"mesh": spot_obj}, "refine_texture": {"mesh": spot_obj, "diffuse": diffuse}}
    # every optional node present; an HDRI so that the paper protocol is a valid alternative value
    hdri = spot_obj.parents[2] / "castex" / "data" / "envmaps" / "mud_road_puresky_1k.hdr"
    switched_on = ["eval.enabled=true", f"eval.hdri={json.dumps(str(hdri))}"]
    base_cfg = load_config("smoke", switched_on)
    base_plans = {p: dag.plan(p, base_cfg, {"prompt": "a cow"}, f) for p, f in runs.items()}
    base = {p: {n.stage.name: n.key for n in plan} for p, plan in base_plans.items()}
    dumped = base_cfg.model_dump(mode="json")
    unchanged_fields = []
    for leaf in dag.leaf_fields():
        value = dag.get_field(dumped, leaf)
        cfg = None
        for candidate in other_values(leaf, value):
            if candidate == value:
                continue
            try:
                cfg = load_config("smoke", [*switched_on, f"{leaf}={json.dumps(candidate)}"])
                break
            except ConfigError:
                continue
        assert cfg is not None, f"no other valid value found for {leaf} (={value!r}): extend other_values"
        any_change = False
        for pipeline, files in runs.items():
            names = dag.PIPELINES[pipeline]
            consumers = expected_readers(leaf) & set(names)
            try:  # one plan per value: its nodes are also what `downstream` walks (the params only key them)
                new_plan = dag.plan(pipeline, cfg, {"prompt": "a cow"}, files)
            except CastexError:  # switching off a node another one needs: only a switch may do that
                assert leaf in ("stage_1.enabled", "stage_2.enabled", "qa.enabled", "eval.enabled"), leaf
                any_change = True
                continue
            old, new = base[pipeline], {n.stage.name: n.key for n in new_plan}
            changed = {n for n in set(old) | set(new) if old.get(n) != new.get(n)}
            nodes = [*new_plan, *base_plans[pipeline]]
            expected = dag.downstream(nodes, consumers) & (set(old) | set(new))
            assert changed == expected, f"{leaf}={cfg.model_dump(mode='json') and dag.get_field(cfg.model_dump(mode='json'), leaf)!r} in {pipeline}: changed {sorted(changed)}, declared {sorted(expected)}"
            any_change |= bool(changed)
        if not any_change:
            unchanged_fields.append(leaf)
    assert set(unchanged_fields) == {f for f in dag.leaf_fields() if not expected_readers(f)}
    unused = set(dag.unused_fields())
    assert set(unchanged_fields) == unused, "fields that change no key must be exactly the reported unused ones"
    assert unused == set(dag.READ_OUTSIDE_THE_DAG), (
        f"config fields no stage declares: {sorted(unused - set(dag.READ_OUTSIDE_THE_DAG))} — add them to the "
        "declaration of the stage that reads them (castex/stages/dag.py)")


def test_view_front_deg_reaches_encode_prompt_and_changes_the_embeddings(spot_obj, tiny_cache, monkeypatch, tmp_path):
    from castex.guidance.base import PromptEmbeddings
    from castex.stages import encode_prompt

    monkeypatch.setenv("CASTEX_CACHE", str(tiny_cache))
    files = {"mesh": spot_obj}
    a, b = load_config("smoke"), load_config("smoke", ["stage_1.guidance.view_front_deg=60"])
    ka, kb = keys("texture_asset", a, files), keys("texture_asset", b, files)
    assert ka["encode_prompt"] != kb["encode_prompt"] and ka["load"] == kb["load"]
    view = dag.project_config(b, dag.STAGES["encode_prompt"])
    out = encode_prompt.node({}, view, tmp_path / "b", {"prompt": "a cow"})
    assert PromptEmbeddings.load(out["embeddings"]).front_deg == 60.0


def test_a_stage_sees_only_the_fields_it_declares():
    cfg = load_config("smoke", ["stage_2.lr=0.5", "unwrap.max_overlap=0.2"])
    view = dag.project_config(cfg, dag.STAGES["unwrap"])
    assert view.unwrap.max_overlap == 0.2 and view.texture.size == cfg.texture.size
    assert view.stage_2.lr == CastexConfig().stage_2.lr  # not declared by unwrap: its default


@pytest.mark.parametrize("edited,expected", [
    ("castex.stages.unwrap", {"unwrap", "stage_1", "stage_2", "export", "qa"}),
    ("castex.stages.prepare_light", {"prepare_light", "stage_1", "stage_2", "export", "qa"}),
    ("castex.stages.export", {"export", "qa"}),
    ("castex.qa", {"qa"}),
])
def test_editing_one_stages_code_reruns_it_and_downstream_only(spot_obj, monkeypatch, edited, expected):
    from castex import cache

    cfg = load_config("smoke")
    before = keys("texture_asset", cfg, {"mesh": spot_obj})
    real = cache.code_version

    def edited_code(roots):
        return ("edited-" + real(roots)) if edited in roots else real(roots)

    monkeypatch.setattr(cache, "code_version", edited_code)
    after = keys("texture_asset", cfg, {"mesh": spot_obj})
    assert {n for n in before if before[n] != after[n]} == expected


def test_code_version_follows_imports_into_castex_and_flows():
    from castex.cache import module_closure

    own, third = module_closure(("castex.stages.unwrap", "castex_flows.tasks"))
    assert {"castex.mesh.unwrap", "castex.io", "castex_flows.tasks", "castex.stages.dag"} <= set(own)
    assert "castex.render.light" not in own  # unwrap does not use the renderer
    assert {"xatlas", "numpy", "prefect"} <= set(third)


def test_dag_drawing_in_docs_matches_the_declarations():
    text = (REPO / "docs" / "internals.md").read_text(encoding="utf-8")
    for pipeline in dag.PIPELINES:
        assert textwrap.indent(dag.drawing(pipeline), "    ") in text, f"regenerate docs/internals.md's {pipeline} block from dag.drawing()"


def test_identical_tensors_saved_twice_give_identical_bytes(tmp_path, uv_sphere):
    from castex.optimize import Checkpoint
    from castex.render.light import EnvLight
    from castex.textures import PBRMaps

    maps = PBRMaps.constant(16, kd=0.3)
    assert maps.save(tmp_path / "a.pt").read_bytes() == maps.clone().save(tmp_path / "b.pt").read_bytes()
    light = EnvLight.uniform(1.0)
    assert light.save(tmp_path / "a_l.pt").read_bytes() == light.save(tmp_path / "b_l.pt").read_bytes()
    mesh = uv_sphere() if callable(uv_sphere) else uv_sphere
    mesh.save(tmp_path / "a.npz")
    import time

    time.sleep(2.1)  # zip timestamps have 2 s resolution
    mesh.save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    ck = lambda: Checkpoint(3, maps.tensors(), {}, {"last_epoch": 3}, torch.zeros(8, dtype=torch.uint8), 0, "k")  # noqa: E731
    a, b = ck().save(tmp_path / "c1"), ck().save(tmp_path / "c2")
    assert a.with_suffix(".safetensors").read_bytes() == b.with_suffix(".safetensors").read_bytes()


def test_planted_checkpoints_are_never_unpickled(tmp_path):
    from castex.optimize import Checkpoint
    from castex.textures import PBRMaps

    marker = tmp_path / "marker"
    bad = payload_bytes(marker)
    ckpts = tmp_path / "checkpoints"
    ckpts.mkdir()
    maps = PBRMaps.constant(8)
    good = Checkpoint(4, maps.tensors(), {}, {}, torch.zeros(8, dtype=torch.uint8), 0, "k").save(ckpts)
    (ckpts / "step_000009.json").write_bytes(bad)  # newer, unreadable
    (ckpts / "step_000008.json").write_text(json.dumps({**json.loads(good.read_text()), "step": 8}))
    (ckpts / "step_000008.safetensors").write_bytes(bad)  # record intact, tensors swapped
    torch_payload(marker, ckpts / "step_000010.pt")  # the old format is never read
    assert Checkpoint.latest(ckpts, "k").step == 4
    assert Checkpoint.latest(ckpts, "other") is None
    assert not marker.exists()


def test_planted_stage_records_are_not_results(tmp_path):
    from castex import cache as tasks

    marker = tmp_path / "marker"
    out = tmp_path / "run"
    (out / "mesh").mkdir(parents=True)
    (out / "mesh" / "uv.npz").write_bytes(b"x")
    tasks.write_record(out, "unwrap", "k1", {"mesh": str(out / "mesh" / "uv.npz")})
    assert tasks.read_record(out, "unwrap", "k1") == {"mesh": str(out / "mesh" / "uv.npz")}
    assert tasks.read_record(out, "unwrap", "k2") is None
    (out / "mesh" / "uv.npz").write_bytes(b"y")  # output edited since: not cached
    assert tasks.read_record(out, "unwrap", "k1") is None
    tasks.record_path(out, "unwrap").write_bytes(payload_bytes(marker))
    assert tasks.read_record(out, "unwrap", "k1") is None and not marker.exists()


def test_planted_machine_cache_entries_are_rebuilt_not_executed(tmp_path, monkeypatch, sky_hdr):
    from castex.cache import entry_path
    from castex.io import sha256_file
    from castex.render import light as light_mod
    from castex.render import splitsum

    monkeypatch.setenv("CASTEX_CACHE", str(tmp_path / "cache"))
    marker = tmp_path / "marker"
    payload_bytes(marker)
    dfg_entry = entry_path("dfg", {"size": 8, "samples": 16}, ("castex.render.splitsum",), suffix=".pt")
    dfg_entry.parent.mkdir(parents=True)
    torch_payload(marker, dfg_entry)
    table = splitsum.dfg_table.__wrapped__(8, 16)
    torch.testing.assert_close(table, splitsum.compute_dfg_table(8, 16))
    params = {"envmap_sha256": sha256_file(sky_hdr), "settings": sorted((k, repr(v)) for k, v in
                                                                       {"base_height": 16, "samples": 16}.items())}
    light_entry = entry_path("lights", params, ("castex.render.light",), suffix=".pt")
    light_entry.parent.mkdir(parents=True)
    torch_payload(marker, light_entry)
    lit = light_mod.EnvLight.from_file(sky_hdr, base_height=16, samples=16)
    assert lit.irradiance.isfinite().all() and light_entry.is_file()
    assert light_mod.EnvLight.load(light_entry).irradiance.shape == lit.irradiance.shape  # rebuilt in place
    assert not marker.exists()


def test_threads_asking_for_one_cache_entry_at_once_compute_it_once(tmp_path):
    """A batch's first assets all miss the same prefiltered light at once: one thread builds it, the others
    load what it saved (before, each built its own: two of them in test_prefect_dask's reference run)."""
    import threading
    import time as _time

    from castex import cache

    entry, built, got = tmp_path / "entry.txt", [], []

    def compute():
        built.append(threading.get_ident())
        _time.sleep(0.3)  # long enough that the other threads ask while it builds
        return "value"

    threads = [threading.Thread(target=lambda: got.append(cache.load_or_build(
        entry, compute, lambda v, p: p.write_text(v), lambda p: p.read_text()))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(built) == 1, built
    assert sorted(got) == [("value", False)] + [("value", True)] * 3
    assert cache._ENTRY_LOCKS == {}  # no lock kept once nobody waits


def test_planted_tiny_model_file_triggers_a_rebuild(tmp_path):
    from castex.cache import tree_intact
    from castex.guidance.tiny import ensure_tiny_model

    marker = tmp_path / "marker"
    folder = ensure_tiny_model("castex/tiny-if-I", root=tmp_path / "models")
    victim = next(folder.rglob("*.safetensors"))
    victim.write_bytes(payload_bytes(marker))
    (folder / "unet" / "diffusion_pytorch_model.bin").write_bytes(pickle.dumps(Payload(marker)))
    assert not tree_intact(folder)
    again = ensure_tiny_model("castex/tiny-if-I", root=tmp_path / "models")
    assert tree_intact(again) and not (again / "unet" / "diffusion_pytorch_model.bin").exists()
    assert not marker.exists()


def test_stage_implementation_comes_from_the_registry_and_is_in_the_key(spot_obj):
    cfg = load_config("smoke")
    assert dag.implementation(dag.STAGES["unwrap"], cfg).__castex_module__ == "castex.stages.unwrap"
    swapped = load_config("smoke", ["unwrap.impl=walk-test"])
    a, b = keys("texture_asset", cfg, {"mesh": spot_obj}), keys("texture_asset", swapped, {"mesh": spot_obj})
    assert {n for n in a if a[n] != b[n]} == {"unwrap", "stage_1", "stage_2", "export", "qa"}  # qa reads export's GLB
    with pytest.raises(ConfigError, match="no stage plugin named 'unwrap.nope'"):
        keys("texture_asset", load_config("smoke", ["unwrap.impl=nope"]), {"mesh": spot_obj})


def test_asset_id_is_a_param_of_the_export_only(spot_obj):
    """Renaming an asset (castex/names.py) re-runs the export and nothing before it (qa reads the renamed GLB)."""
    cfg = load_config("smoke")
    files = {"mesh": spot_obj}
    a = {n.stage.name: n.key for n in dag.plan("texture_asset", cfg, {"prompt": "a cow", "asset_id": "cow"}, files)}
    b = {n.stage.name: n.key for n in dag.plan("texture_asset", cfg, {"prompt": "a cow", "asset_id": "bull"}, files)}
    assert {n for n in a if a[n] != b[n]} == {"export", "qa"}


def test_export_key_holds_its_profile_plugins_code():
    """A studio's profile plugin is looked up by name: its module's code version is part of the export key."""
    own = dag._plugin_version("export_profile", "gltf")
    assert own["module"] == "castex.export.profiles" and own["code"]
    assert dag._plugin_version("export_profile", "no-such")["unknown"] == "true"
    assert dag.STAGES["export"].plugin_fields == (("export_profile", "export.profile"),)
