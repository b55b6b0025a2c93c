"""castex.api: the Python API the CLI is a thin layer over.

Known answers: the run folder's own manifest (every stage completed, files on
disk), the resolved config.yaml holding the overrides passed as keywords, and the
device rule (refuse GPU-sized guidance without CUDA unless --device cpu).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

import castex.config
from castex import api
from castex.config import load_config
from castex.errors import ConfigError
from cli_helpers import castex_cli, cli_env

REPO = Path(__file__).resolve().parents[1]


def test_import_castex_is_cheap_and_the_api_is_lazy():
    code = ("import sys, castex; heavy = [m for m in ('torch', 'prefect', 'castex.api') if m in sys.modules]; "
            "assert not heavy, heavy; from castex import texture, refine, batch, RunResult; "
            "assert texture.__module__ == 'castex.api'")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=cli_env())
    assert proc.returncode == 0, proc.stderr


def test_overrides_are_dotted_keys_or_flag_names_and_later_ones_win():
    nested = api.nested_overrides({"texture.size": 512, "texture_size": 2048, "stage_1.steps": 7, "uv": "xatlas",
                                   "device": "cpu", "seed": 3, "stage_2": {"lr": 0.5}})
    assert nested == {"texture": {"size": 2048}, "stage_1": {"steps": 7}, "unwrap": {"mode": "xatlas"},
                      "render": {"device": "cpu"}, "seed": 3, "stage_2": {"lr": 0.5}}
    cfg = api.resolve_config("paper", **{"stage_1.steps": 7}, texture_size=2048)
    assert cfg.stage_1.steps == 7 and cfg.texture.size == 2048 and cfg.stage_2.steps == 1000
    assert api.resolve_config("paper", merge_materials=True).unwrap.merge_materials is True
    assert api.override_strings({"merge_materials": True}) == ["unwrap.merge_materials=true"]
    # the library flow gets the same overrides as KEY=VALUE strings: they resolve to the same config
    strings = api.override_strings({"stage_1.steps": 7, "uv": "keep", "stage_1.train_maps": ["kd"]})
    assert load_config("paper", strings) == api.resolve_config("paper", **{"stage_1.steps": 7, "uv": "keep",
                                                                            "stage_1.train_maps": ["kd"]})
    with pytest.raises(ConfigError, match="stage_1"):
        api.resolve_config("paper", **{"stage_1.no_such_field": 1})


def test_cli_set_strings_keep_their_order():
    assert api.overrides_from_strings(["stage_1.steps=5", "seed=2", "stage_1.steps=9"]) == {"seed": 2, "stage_1.steps": 9}


@pytest.mark.parametrize("preset,overrides,refused", [
    ("paper", {}, True), ("m", {}, True), ("paper", {"device": "cpu"}, False),
    ("paper", {"render.device": "cpu"}, False), ("smoke", {}, False), ("bake", {}, False),
    ("smoke", {"device": "cuda"}, True), ("paper", {"stage_1.enabled": False, "stage_2.enabled": False}, False),
])
def test_device_rule_without_cuda(monkeypatch, preset, overrides, refused):
    monkeypatch.setattr(castex.config, "cuda_available", lambda: False)  # check_device asks castex.device
    cfg = api.resolve_config(preset, **overrides)
    if refused:
        with pytest.raises(ConfigError, match="--device cpu"):
            api.check_device(cfg)
    else:
        api.check_device(cfg)


def test_device_rule_with_cuda_lets_paper_run(monkeypatch):
    monkeypatch.setattr(castex.config, "cuda_available", lambda: True)
    api.check_device(api.resolve_config("paper"))


SPOT = str(REPO / "examples/spot/spot.obj")


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal is for machines without CUDA")
@pytest.mark.parametrize("command", [
    ["texture", SPOT, "a cow"],
    ["refine", SPOT, "a cow", "--diffuse", str(REPO / "examples/spot/spot_texture.png")],
    ["batch", "MANIFEST"],
], ids=["texture", "refine", "batch"])
def test_cli_paper_without_cuda_refuses_fast_with_one_line(tmp_path, command):
    """Measured 5.6 s wall on the 2-core CPU machine under load (torch import dominates); the issue allows 10 s.
    The device check comes after every check that needs no torch (issue #27), so the manifest is a valid one."""
    if command == ["batch", "MANIFEST"]:
        manifest = tmp_path / "lib.csv"
        manifest.write_text(f"id,mesh,prompt\ncow,{SPOT},a cow\n")
        command = ["batch", str(manifest)]
    out = tmp_path / "x"
    t0 = time.perf_counter()
    proc = castex_cli(*command, "-o", str(out), "--preset", "paper")
    seconds = time.perf_counter() - t0
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "--device cpu" in lines[0], proc.stderr
    assert not out.exists(), "nothing may be written before the refusal"
    assert seconds < 10, f"took {seconds:.1f} s"


@pytest.mark.slow
def test_python_api_textures_spot(tmp_path):
    """The README's example in a fresh process (smoke preset, shortened by keyword overrides)."""
    out = tmp_path / "api"
    code = ("import castex; r = castex.texture('examples/spot/spot.obj', 'a cow', %r, preset='smoke', "
            "texture_size=64, **{'stage_1.steps': 3, 'stage_2.steps': 2, 'export.turntable': False, "
            "'export.contact_sheet': False, 'stage_1.views_per_step': 1, 'stage_2.views_per_step': 1, "
            "'stage_2.resolution': 64, 'qa.resolution': 64}); "
            "import json; print(json.dumps({'glb': str(r.glb), 'report': str(r.report), 'ok': r.ok, "
            "'maps': {k: str(v) for k, v in r.maps.items()}, 'status': {k: s['status'] for k, s in r.stages.items()}, "
            "'timings': r.timings, 'manifest': str(r.manifest)}))") % str(out)
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=900,
                          env=cli_env())
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert Path(r["glb"]) == (out / "asset.glb").resolve() and Path(r["glb"]).is_file()
    assert Path(r["report"]).is_file() and Path(r["manifest"]).is_file() and r["ok"]
    assert set(r["maps"]) >= {"albedo", "roughness", "metallic", "normal", "orm"}
    assert all(Path(p).is_file() for p in r["maps"].values())
    assert set(r["status"]) == {"load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "stage_1",
                                "stage_2", "export", "qa"}
    assert set(r["status"].values()) == {"completed"} and set(r["timings"]) == set(r["status"])
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["texture"]["size"] == 64 and cfg["stage_1"]["steps"] == 3 and cfg["export"]["turntable"] is False
    # doctor's per-asset disk estimate is an upper bound of what the run wrote (smoke at 256²:
    # 47 MiB measured vs 95 MiB estimated; here at 64²)
    from castex.doctor import estimate_run_bytes

    used = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    assert used <= estimate_run_bytes(api.resolve_config("smoke", texture_size=64)), used
    # the same folder read back later gives the same result
    again = api.RunResult.from_run(out)
    assert again.glb == Path(r["glb"]) and again.stages["stage_1"]["status"] == "completed"
