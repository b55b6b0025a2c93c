"""castex doctor: one test per verdict of each check that can change verdict here.

Weights: a fake Hugging Face cache laid out as huggingface_hub lays it out
(``models--ORG--NAME/{refs/main, snapshots/REV/...}``) holding real (tiny)
safetensors files; disk: a patched ``shutil.disk_usage``; CUDA: patched torch.cuda.
"""

from __future__ import annotations

import json
import shutil
from collections import namedtuple
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from castex import doctor
from castex.api import resolve_config
from cli_helpers import castex_cli, child_cpu

XL = "DeepFloyd/IF-I-XL-v1.0"
REV = "0" * 40


def write_if_repo(folder: Path, *, stage2: bool = False) -> Path:
    """A folder laid out like an IF repository: unet, scheduler(s), text encoder, tokenizer (tiny tensors)."""
    (folder / "unet").mkdir(parents=True)
    (folder / "unet" / "config.json").write_text("{}")
    save_file({"w": torch.zeros(4, 4)}, str(folder / "unet" / "diffusion_pytorch_model.fp16.safetensors"))
    for sched in ("scheduler",) + (("image_noising_scheduler",) if stage2 else ()):
        (folder / sched).mkdir()
        (folder / sched / "scheduler_config.json").write_text("{}")
    (folder / "text_encoder").mkdir()
    (folder / "text_encoder" / "config.json").write_text("{}")
    save_file({"w": torch.zeros(8)}, str(folder / "text_encoder" / "model.fp16.safetensors"))
    (folder / "tokenizer").mkdir()
    (folder / "tokenizer" / "spiece.model").write_bytes(b"x")
    (folder / "model_index.json").write_text("{}")
    return folder


@pytest.fixture
def hub(tmp_path, monkeypatch) -> Path:
    """An empty Hugging Face hub cache that HF_HUB_CACHE points at."""
    cache = tmp_path / "hub"
    cache.mkdir()
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    return cache


def add_to_cache(cache: Path, model_id: str) -> Path:
    repo = cache / ("models--" + model_id.replace("/", "--"))
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(REV)
    return write_if_repo(repo / "snapshots" / REV)


def lines_of(cfg, out: Path, check) -> list[doctor.Line]:
    return check(doctor.Context(cfg, out))


def verdicts(lines) -> dict[str, str]:
    return {ln.check: ln.verdict for ln in lines}


def test_weights_present_in_the_hub_cache(hub, tmp_path):
    add_to_cache(hub, XL)
    got = verdicts(lines_of(resolve_config("xl"), tmp_path, doctor.check_weights))
    assert got == {"weights stage_1": "ok", "weights text encoder": "ok"}


def test_weights_missing_fail_with_a_hint(hub, tmp_path):
    lines = lines_of(resolve_config("paper"), tmp_path, doctor.check_weights)
    assert verdicts(lines) == {"weights stage_1": "fail", "weights stage_2": "fail", "weights text encoder": "fail"}
    assert all(str(hub) in ln.detail and "huggingface.co/DeepFloyd" in ln.hint for ln in lines)


def test_hf_home_is_honoured(tmp_path, monkeypatch):
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    add_to_cache(tmp_path / "hf" / "hub", XL)
    assert doctor.hub_cache_dir() == tmp_path / "hf" / "hub"
    assert verdicts(lines_of(resolve_config("xl"), tmp_path, doctor.check_weights))["weights stage_1"] == "ok"


def test_truncated_weights_fail(hub, tmp_path):
    snap = add_to_cache(hub, XL)
    weights = snap / "unet" / "diffusion_pytorch_model.fp16.safetensors"
    weights.write_bytes(weights.read_bytes()[:-10])  # a download cut short
    line = {ln.check: ln for ln in lines_of(resolve_config("xl"), tmp_path, doctor.check_weights)}["weights stage_1"]
    assert line.verdict == "fail" and "truncated" in line.detail


def test_model_path_complete_and_incomplete(hub, tmp_path):
    folder = write_if_repo(tmp_path / "xl")
    cfg = resolve_config("xl", **{"stage_1.guidance.model_path": str(folder)})
    assert verdicts(lines_of(cfg, tmp_path, doctor.check_weights)) == {"weights stage_1": "ok",
                                                                      "weights text encoder": "ok"}
    shutil.rmtree(folder / "scheduler")
    line = lines_of(cfg, tmp_path, doctor.check_weights)[0]
    assert line.verdict == "fail" and "scheduler/scheduler_config.json" in line.detail


def test_tiny_models_need_no_weights(hub, tmp_path):
    assert set(verdicts(lines_of(resolve_config("smoke"), tmp_path, doctor.check_weights)).values()) == {"ok"}


Usage = namedtuple("Usage", "total used free")


@pytest.mark.parametrize("free_factor,verdict", [(0.5, "fail"), (3, "warn"), (20, "ok")])
def test_disk_against_the_per_asset_estimate(monkeypatch, tmp_path, free_factor, verdict):
    cfg = resolve_config("paper")
    need = doctor.estimate_run_bytes(cfg)
    seen = []

    def fake_usage(path):
        seen.append(Path(path))
        return Usage(10 ** 15, 0, int(need * free_factor))

    monkeypatch.setattr(shutil, "disk_usage", fake_usage)
    (line,) = lines_of(cfg, tmp_path / "not" / "yet" / "there", doctor.check_disk)
    assert line.verdict == verdict
    assert seen == [tmp_path.resolve()], "measures the nearest existing folder of -o"


def test_disk_estimate_scales_with_texture_area():
    small, big = (doctor.estimate_run_bytes(resolve_config("paper", texture_size=s)) for s in (1024, 4096))
    fixed = 64 * 1024 ** 2
    assert (big - fixed) == 16 * (small - fixed)


def test_no_cuda_fails_for_gpu_presets_and_warns_for_smoke(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    (line,) = lines_of(resolve_config("paper"), tmp_path, doctor.check_cuda)
    assert (line.verdict, line.detail) == ("fail", "no CUDA device") and "--device cpu" in line.hint
    (line,) = lines_of(resolve_config("smoke"), tmp_path, doctor.check_cuda)
    assert line.verdict == "warn"


@pytest.mark.parametrize("free_gib,verdict", [(4.0, "warn"), (70.0, "ok")])
def test_cuda_free_memory_against_the_papers_figure(monkeypatch, tmp_path, free_gib, verdict):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda i: "Fake GPU")
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda i: (int(free_gib * 2 ** 30), 80 * 2 ** 30))
    (line,) = lines_of(resolve_config("paper"), tmp_path, doctor.check_cuda)
    assert line.verdict == verdict and "Fake GPU" in line.detail


def test_a_plugin_licence_is_printed_when_the_registry_has_one(monkeypatch, tmp_path):
    from castex import plugins

    real = plugins.all_plugins()
    Info = namedtuple("Info", "kind name license")
    monkeypatch.setattr(plugins, "all_plugins", lambda: real + [Info("guidance", "deepfloyd-if", "DeepFloyd IF License")])
    lines = lines_of(resolve_config("paper"), tmp_path, doctor.check_licences)
    assert [(ln.check, ln.verdict, ln.detail) for ln in lines] == [("licence deepfloyd-if", "ok", "DeepFloyd IF License")]


def test_a_crashing_check_is_a_failed_line(monkeypatch, tmp_path):
    def broken(ctx):
        raise RuntimeError("boom")

    monkeypatch.setattr(doctor, "CHECKS", [broken])
    (line,) = doctor.run_checks(resolve_config("smoke"), tmp_path)
    assert line.verdict == "fail" and "boom" in line.detail


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA verdict")
def test_cli_doctor_json(tmp_path):
    """The bar is on the child's CPU seconds, not wall: wall is the neighbours' load (it was a 20 s wall bar
    that failed under load); and relative to ``python -c "import torch"`` run right before, as doctor's cost is
    mostly that import and a process's CPU seconds differ about 2x between this project's 2-core boxes
    (doctor 2.4-2.6 s on one; 5.5-6.0 s on another, where importing torch took 4.7-4.8 s: ratio 1.16-1.19).
    A real exec (``fork=False``): a child forked from the tests' fork server has torch imported already, and its
    CPU is not in this process's RUSAGE_CHILDREN (it is the fork server's child), so it would measure nothing."""
    import subprocess
    import sys

    before = child_cpu()
    subprocess.run([sys.executable, "-c", "import torch"], check=True)
    torch_cpu, before = child_cpu() - before, child_cpu()
    proc = castex_cli("doctor", "--json", "-o", str(tmp_path / "runs"), embedded=True, fork=False)
    cpu = child_cpu() - before
    assert proc.returncode == 1, proc.stdout + proc.stderr
    doc = json.loads(proc.stdout)
    cuda = [c for c in doc["checks"] if c["check"] == "cuda"]
    assert cuda == [{"check": "cuda", "verdict": "fail", "detail": "no CUDA device", "hint": cuda[0]["hint"]}]
    assert cuda[0]["hint"] and doc["ok"] is False
    assert {"python", "torch", "cuda", "rasterizer", "disk"} <= {c["check"] for c in doc["checks"]}
    print(f"doctor {cpu:.2f} CPU-s, import torch {torch_cpu:.2f}")
    assert cpu < 1.5 * torch_cpu, f"doctor used {cpu:.1f} s CPU (user+sys), importing torch {torch_cpu:.1f}"


def test_missing_eval_packages_fail_doctor_and_eval_before_any_render(monkeypatch, tmp_path):
    """`doctor --eval` said ok without torchmetrics and `castex eval` died after rendering with a bare
    ModuleNotFoundError: both now name the missing package and the install command, eval before rendering."""
    import importlib.util

    from typer.testing import CliRunner

    import castex.eval as ev
    from castex import doctor as doc
    from castex.cli import app
    from castex.config import load_config

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "torchmetrics" else real_find_spec(name, *a))
    assert ev.missing_eval_packages("random") == ["torchmetrics"]
    (line,) = [ln for ln in doc.run_checks(load_config("smoke"), tmp_path, evaluation=True) if ln.check == "eval packages"]
    assert line.verdict == "fail" and "torchmetrics" in line.detail and line.hint == ev.EVAL_INSTALL

    run, ref, out = tmp_path / "run", tmp_path / "ref", tmp_path / "eval-out"
    run.mkdir()
    ref.mkdir()
    result = CliRunner().invoke(app, ["eval", str(run), "--reference", str(ref), "-o", str(out)])
    assert result.exit_code == 2, result.output
    assert "torchmetrics" in result.output and "pip install" in result.output
    assert not out.exists()  # refused before any render was written
    monkeypatch.setattr(importlib.util, "find_spec", real_find_spec)
    assert ev.missing_eval_packages("inception") == []  # this machine has both (scripts/setup.sh)
