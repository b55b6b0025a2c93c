"""bench/gpu_check.sh, the one prepared device check (issue #15): its CPU dry run, its runner, the CUDA extra.

The dry run executes every section script on tiny shapes on the CPU, so the script a
GPU session runs unprepared cannot rot. Most of a section's CPU time was importing torch, diffusers and
castex (each section alone, 2-core CI box under load: env 3.2, raster 9.8, step 15.3, memory 19.4, oom 16.0,
sd 12.8 CPU-s), so the dry run forks every section from one interpreter that imported them once
(bench/gpucheck_forkserver.py). Wall time under load from other jobs is several minutes, so the time
limits are raised here (a dry-run section is capped by the budget and GPU_CHECK_TIMEOUT_S, not the GPU
limits) and the format is what is checked.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from cli_helpers import cli_env

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "bench" / "gpu_check.sh"


def _run(*args: str, env: dict | None = None, timeout: float = 1500) -> subprocess.CompletedProcess:
    full = dict(os.environ, PYTHON=sys.executable, **(env or {}))
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, env=full, timeout=timeout,
                          cwd=REPO)


@pytest.mark.slow
def test_cpu_dry_run_writes_every_section_in_the_results_format(tmp_path):
    out = tmp_path / "RESULTS-gpu.md"
    # its end-to-end section's `castex texture` reports to the tests' shared CLI Prefect server (cli_helpers)
    proc = _run("--cpu-dry-run", "--out", str(out), env={"GPU_CHECK_BUDGET_S": "1400", "GPU_CHECK_TIMEOUT_S": "600",
                                                          "PREFECT_API_URL": cli_env()["PREFECT_API_URL"]})
    text = out.read_text()
    assert proc.returncode == 0, text + proc.stderr[-3000:]
    assert not (REPO / "bench" / "RESULTS-gpu.md").exists() or "CPU dry run" not in (REPO / "bench" / "RESULTS-gpu.md").read_text()
    assert text.startswith("# GPU check (CPU dry run")
    for heading in ("## Environment", "## SDS step time", "## Peak memory of a full step", "## Rasterizer agreement",
                    "## End-to-end texture run", "## OOM fallback"):
        assert heading in text, heading
    for field in ("- machine:", "- commit:", "- torch ", "torch CUDA", "- GPU:"):
        assert field in text, field
    summary = re.findall(r"^\| (\w+) \| (\w+) \| \d+ \|$", text, flags=re.M)
    assert {name for name, _ in summary} >= {"env", "step", "memory", "raster", "e2e", "oom"}
    assert all(status == "ok" for _, status in summary), summary
    # the two independent CPU rasterizers agree (the acceptance the GPU run applies to nvdiffrast)
    agree = [float(x) for x in re.findall(r"\| \d+² \| torch reference \(dry run\) vs embree \| \d+ \| ([0-9.]+) \|", text)]
    assert len(agree) == 2 and min(agree) >= 0.999, agree
    # the extrapolation table has a ratio per configuration, the e2e run exported its asset
    assert re.search(r"\| tiny-I \| [0-9.]+ \| 38 \| [0-9.]+ \|", text)
    assert "- end to end: passed" in text and "asset.glb yes" in text
    assert "- fallback worked" in text


def test_a_failing_or_hanging_section_is_reported_and_the_others_still_run(tmp_path):
    sections = tmp_path / "sections"
    sections.mkdir()
    (sections / "gpu_check_env.py").write_text("print('\\n## Environment\\n\\n- machine: test')\n")
    (sections / "gpu_check_boom.py").write_text("import sys\nprint('partial line')\nsys.exit('boom: broken section')\n")
    (sections / "gpu_check_hang.py").write_text("import time\ntime.sleep(60)\n")
    (sections / "gpu_check_zz.py").write_text("import sys\nassert sys.argv[1:] == ['--cpu-dry-run']\nprint('\\n## Last\\n\\n- ran')\n")
    out = tmp_path / "r.md"
    proc = _run("--cpu-dry-run", "--out", str(out), env={"GPU_CHECK_DIR": str(sections), "GPU_CHECK_TIMEOUT_S": "5"},
                timeout=120)
    text = out.read_text()
    assert proc.returncode == 1, text
    # fixed order: the known sections first, then the others by name
    assert [m for m in re.findall(r"^\| (\w+) \| ", text, flags=re.M) if m != "section"] == ["env", "boom", "hang", "zz"]
    assert "| boom | FAILED | " in text and "boom: broken section" in text and "partial line" in text
    assert "| hang | TIMEOUT | " in text
    assert "## Last" in text and "- ran" in text


def test_the_cuda_extra_names_an_installable_nvdiffrast_and_cpu_is_refused_cleanly():
    """pyproject's `cuda` extra: nvdiffrast is not on PyPI; diffrp-nvdiffrast provides the `nvdiffrast` module.
    Asking nvdiffrast for a CPU device is refused in one line on every machine (with or without CUDA/package)."""
    import tomllib

    from castex.errors import ConfigError
    from castex.render.rasterizer import make_rasterizer

    extra = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]["cuda"]
    assert any(req.startswith("diffrp-nvdiffrast") for req in extra) and "nvdiffrast" not in extra
    with pytest.raises(ConfigError, match="needs a CUDA device"):
        make_rasterizer("nvdiffrast", torch.zeros(3, 3), torch.tensor([[0, 1, 2]]), "cpu")


@pytest.mark.requires_cuda  # conftest: skips as "hardware not present" without CUDA, also under --require-tools
def test_on_a_cuda_machine_the_cuda_extra_is_installed_and_nvdiffrast_is_available():
    """Where CUDA is, the install is `pip install -e ".[cuda]"` (README): the extra must be there, its
    `nvdiffrast` module importable, and the backend available (a missing package fails here, never skips)."""
    from importlib.metadata import PackageNotFoundError, distribution

    try:
        dist = distribution("diffrp-nvdiffrast")
    except PackageNotFoundError:
        pytest.fail('CUDA is present but the cuda extra is not installed: pip install -e ".[cuda]"', pytrace=False)
    assert "nvdiffrast" in (dist.read_text("top_level.txt") or "").split()
    import nvdiffrast.torch  # noqa: F401

    from castex.render.backend_nvdiffrast import NvdiffrastRasterizer

    assert NvdiffrastRasterizer.available()
