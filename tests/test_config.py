"""Config presets and overrides: the values a preset file states, and errors naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from castex.config import CastexConfig, available_presets, config_from_yaml, load_config, parse_override
from castex.errors import ConfigError


def test_all_presets_are_listed_and_load():
    assert {"paper", "xl", "m", "m+l", "smoke"} <= set(available_presets())
    for name in available_presets():
        cfg = load_config(name)
        assert isinstance(cfg, CastexConfig) and cfg.preset == name


@pytest.mark.parametrize(
    "preset, stage1_model, stage2_enabled",
    [
        ("paper", "DeepFloyd/IF-I-XL-v1.0", True),
        ("xl", "DeepFloyd/IF-I-XL-v1.0", False),
        ("m", "DeepFloyd/IF-I-M-v1.0", False),
        ("m+l", "DeepFloyd/IF-I-M-v1.0", True),
    ],
)
def test_preset_models(preset, stage1_model, stage2_enabled):
    cfg = load_config(preset)
    assert cfg.stage_1.guidance.model_id == stage1_model
    assert cfg.stage_2.enabled is stage2_enabled
    if stage2_enabled:
        assert cfg.stage_2.guidance.model_id == "DeepFloyd/IF-II-L-v1.0"


def test_paper_numbers():
    """DESIGN §4: 500 + 1000 steps, 8 views, CFG 15 / 10, lr 0.01, StepLR(100, 0.9), 1024² maps."""
    c = load_config("paper")
    assert (c.stage_1.steps, c.stage_2.steps) == (500, 1000)
    assert (c.stage_1.views_per_step, c.stage_2.views_per_step) == (8, 8)
    assert (c.stage_1.guidance.cfg_scale, c.stage_2.guidance.cfg_scale) == (15.0, 10.0)
    assert (c.stage_1.lr, c.stage_1.lr_step, c.stage_1.lr_gamma) == (0.01, 100, 0.9)
    assert (c.stage_1.resolution, c.stage_2.resolution) == (64, 256)
    assert c.texture.size == 1024 and c.mesh.target_extent == 2.0
    assert (c.render.fov_deg, c.render.radius, c.render.envmap_scale) == (30.0, 4.4, 2.0)


def test_smoke_preset_values_match_its_file():
    raw = yaml.safe_load((Path(__import__("castex").__file__).parent / "presets" / "smoke.yaml").read_text())
    c = load_config("smoke")
    assert c.texture.size == raw["texture"]["size"] == 256
    assert c.stage_1.steps == raw["stage_1"]["steps"] and c.stage_2.steps == raw["stage_2"]["steps"]
    assert c.stage_1.guidance.name == "tiny"


def test_set_overrides():
    c = load_config("smoke", ["stage_1.steps=3", "mesh.decimate_to=5000", "unwrap.mode=xatlas",
                              "render.elevation_deg=[-30, 30]", "export.formats=[glb]"])
    assert c.stage_1.steps == 3 and c.mesh.decimate_to == 5000 and c.unwrap.mode == "xatlas"
    assert c.render.elevation_deg == (-30.0, 30.0) and c.export.formats == ["glb"]
    assert c.stage_2.steps == load_config("smoke").stage_2.steps  # untouched keys keep the preset's value
    d = load_config("paper", {"stage_1": {"guidance": {"cfg_scale": 7.5}}})
    assert d.stage_1.guidance.cfg_scale == 7.5 and d.stage_1.guidance.model_id == "DeepFloyd/IF-I-XL-v1.0"
    assert parse_override("a.b=0.5") == (["a", "b"], 0.5)
    # PyYAML reads "1e-3" as a string (YAML 1.1 needs a dot); the typed field still gets the number
    assert load_config("paper", ["stage_1.lr=1e-3"]).stage_1.lr == 0.001


def test_unknown_key_names_the_key():
    with pytest.raises(ConfigError) as info:
        load_config("paper", ["stage_1.stepz=3"])
    assert "stage_1.stepz" in str(info.value)
    with pytest.raises(ConfigError) as info:
        load_config("paper", ["meshh.max_faces=3"])
    assert "meshh" in str(info.value)


def test_bad_values_and_presets():
    with pytest.raises(ConfigError) as info:
        load_config("paper", ["unwrap.mode=sometimes"])
    assert "unwrap.mode" in str(info.value)
    with pytest.raises(ConfigError, match="mesh.max_faces"):
        load_config("paper", ["mesh.max_faces=-1"])
    with pytest.raises(ConfigError, match="not KEY=VALUE"):
        parse_override("stage_1.steps")
    with pytest.raises(ConfigError) as info:
        load_config("nonexistent")
    assert "unknown preset" in str(info.value) and "paper" in str(info.value)


def test_resolved_config_round_trips(tmp_path):
    c = load_config("m", ["seed=7", "unwrap.max_overlap=0.05"])
    p = tmp_path / "config.yaml"
    p.write_text(c.to_yaml())
    assert config_from_yaml(p) == c
    p.write_text("mesh: {max_faces: many}\n")
    with pytest.raises(ConfigError) as info:
        config_from_yaml(p)
    assert str(p) in str(info.value)
