"""`castex config show`: the resolved config as YAML, exactly what a run's config.yaml holds."""

from __future__ import annotations

import yaml

from castex.config import CastexConfig, config_from_yaml, load_config
from cli_helpers import castex_cli


def test_config_show_paper_prints_every_section():
    proc = castex_cli("config", "show", "--preset", "paper")
    assert proc.returncode == 0, proc.stderr
    shown = yaml.safe_load(proc.stdout)
    assert list(shown) == list(CastexConfig.model_fields)  # every section, in the schema's order
    assert shown == load_config("paper").model_dump(mode="json")
    assert proc.stdout == load_config("paper").to_yaml()  # byte for byte what the flows write as config.yaml


def test_config_show_applies_set_and_round_trips(tmp_path):
    proc = castex_cli("config", "show", "--preset", "m", "--set", "stage_1.steps=7", "--set", "texture.size=2048")
    assert proc.returncode == 0, proc.stderr
    shown = yaml.safe_load(proc.stdout)
    assert shown["stage_1"]["steps"] == 7 and shown["texture"]["size"] == 2048 and shown["stage_2"]["enabled"] is False
    (tmp_path / "config.yaml").write_text(proc.stdout)
    assert config_from_yaml(tmp_path / "config.yaml").stage_1.steps == 7


def test_config_show_rejects_a_bad_key():
    proc = castex_cli("config", "show", "--set", "stage_1.stepz=7")
    assert proc.returncode == 2 and "stage_1.stepz" in proc.stderr and proc.stdout == ""


def test_every_preset_flag_lists_every_shipped_preset():
    """`--preset` help named 5 of 11 presets; it is now built from castex/presets (castex.config.available_presets)."""
    import typer.main

    from castex.cli import app
    from castex.config import available_presets

    names = available_presets()
    assert {"paper", "smoke", "sd+x4", "bake"} <= set(names)
    command = typer.main.get_command(app)
    seen = 0
    for path in (["texture"], ["batch"], ["refine"], ["doctor"], ["config", "show"]):
        cmd = command
        for part in path:
            cmd = cmd.commands[part]
        (option,) = [p for p in cmd.params if "--preset" in getattr(p, "opts", [])]
        listed = option.help.split(": ")[-1].removesuffix(", or a YAML file").split(", ")
        assert listed == names, (path, option.help)
        seen += 1
    assert seen == 5
