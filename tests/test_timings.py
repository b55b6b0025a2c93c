"""Timings that cannot lie (issue #26): a fully cached rerun shows what the result cost, not the lookup.

Known answer: the first (computing) run's stage seconds, measured by the flow and written into its
manifest. After a rerun in which every stage is Cached, the manifest's ``cost_seconds`` of every
stage, its ``timing.cost_s``, the report's total, the library index's seconds cell and ``castex eval``'s
runtime column all equal those first-run seconds (± the rounding of each view), while the rerun's own
``seconds`` (the cache lookups) are a small fraction of them. The runs go to the session's real Prefect
server (no embedded server per CLI process).
"""

from __future__ import annotations

import csv
import html
import io
import json
import re
import subprocess
from pathlib import Path

import pytest

from prefect_helpers import REPO
from cli_helpers import run_cli

FAST = ["--preset", "smoke", "--set", "stage_1.steps=3", "--set", "stage_2.steps=2", "--set", "texture.size=64",
        "--set", "stage_2.resolution=64", "--set", "export.turntable=false", "--set", "export.contact_sheet=false",
        "--set", "qa.resolution=64"]


def batch(prefect_server, manifest: Path, out: Path) -> subprocess.CompletedProcess:
    proc = run_cli(["batch", str(manifest), "-o", str(out), *FAST], timeout=1800, cwd=REPO,
                   env=prefect_server.client_env())
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def manifest_of(run: Path) -> dict:
    return json.loads((run / "manifest.json").read_text())


@pytest.fixture(scope="module")
def cached_rerun(prefect_server, spot_obj, tmp_path_factory):
    """A one-asset smoke library run twice: → (asset folder, first manifest, rerun manifest, rerun stdout)."""
    root = tmp_path_factory.mktemp("timings")
    manifest = root / "assets.csv"
    manifest.write_text("id,mesh,prompt\n" f"cow,{spot_obj},a cow\n")
    out = root / "lib"
    first_proc = batch(prefect_server, manifest, out)
    first = manifest_of(out / "cow")
    second_proc = batch(prefect_server, manifest, out)
    return out, first, manifest_of(out / "cow"), second_proc.stdout, first_proc.stderr


def test_cached_rerun_manifest_keeps_the_cost_of_the_result(cached_rerun):
    _, first, second, _, _ = cached_rerun
    assert {s["status"] for s in first["stages"].values()} == {"completed"}, first["stages"]
    assert {s["status"] for s in second["stages"].values()} == {"cached"}, second["stages"]
    for name, s in first["stages"].items():  # a computing run: this run's seconds are the cost
        assert s["cost_seconds"] == s["seconds"], (name, s)
    for name, s in second["stages"].items():  # the stage record kept the producing run's seconds
        assert s["cost_seconds"] == pytest.approx(first["stages"][name]["seconds"], abs=1e-3), name
    total = sum(s["seconds"] for s in first["stages"].values())
    assert first["timing"]["cost_s"] == pytest.approx(total, abs=2e-3)
    assert second["timing"]["cost_s"] == pytest.approx(total, abs=2e-3)
    # this run's own seconds are the lookups: measured 0.1-0.2 s against ~10 s of work on the 2-core box
    assert second["timing"]["this_run_s"] < 0.2 * total, second["timing"]


def test_cached_rerun_report_and_index_show_the_original_seconds(cached_rerun):
    out, first, second, stdout, _ = cached_rerun
    total = sum(s["seconds"] for s in first["stages"].values())
    report = (out / "cow" / "report.html").read_text()
    cost_cell = re.search(r'id="total-cost">([^<]+)<', report).group(1)
    assert float(cost_cell) == pytest.approx(total, rel=1e-3, abs=0.01), (cost_cell, total)
    this_run = float(re.search(r'id="total-this-run">this run ([^ ]+) s<', report).group(1))
    assert this_run < 0.2 * total, (this_run, total)
    # the longest stage's row shows its producing run's seconds (4 significant digits)
    name, longest = max(first["stages"].items(), key=lambda kv: kv[1]["seconds"])
    row = re.search(rf'<td>{name}</td><td class="ok">cached</td><td class="num">([^<]+)</td>', report).group(1)
    assert float(row) == pytest.approx(longest["seconds"], rel=1e-3), (name, row)
    index = (out / "index.html").read_text()
    seconds = re.search(r'data-id="cow"[^>]*data-seconds="([^"]+)"', html.unescape(index)).group(1)
    assert float(seconds) == pytest.approx(total, rel=1e-3, abs=0.01), (seconds, total)
    rows = json.loads((out / "library.json").read_text())["assets"]
    # the row's cost is the producing run's; its own seconds are this rerun's wall time for the asset, which holds
    # its stages' cache lookups plus the subflow (18.8 s against a 12.6 s cost on the quiet box: not "< cost")
    assert rows[0]["cost_seconds"] == pytest.approx(total, abs=2e-3), rows[0]
    assert rows[0]["seconds"] >= second["timing"]["this_run_s"] and rows[0]["seconds"] != rows[0]["cost_seconds"], rows[0]
    assert f"(cost {total:.1f} s)" in stdout, stdout


def test_cached_rerun_eval_runtime_is_the_cost_of_the_result(cached_rerun, prefect_server, bpy_python, tmp_path):
    out, first, _, _, _ = cached_rerun
    total = sum(s["seconds"] for n, s in first["stages"].items() if n != "evaluate")
    proc = run_cli(["eval", str(out / "cow"), "-o", str(tmp_path / "ev"), "--samples", "1", "--resolution", "64",
                    "--set", "eval.denoise=false", "--feature-extractor", "random"], timeout=1800, cwd=REPO,
                   env=prefect_server.client_env())
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = list(csv.DictReader(io.StringIO((tmp_path / "ev" / "results.csv").read_text())))
    assert float(rows[0]["runtime_s"]) == pytest.approx(total, abs=2e-3), (rows[0], total)


def test_batch_progress_bars_name_the_asset(cached_rerun):
    """Issue #26 item 8: a batch's optimization bars say whose stage they count (castex.log.progress_bar)."""
    *_, first_stderr = cached_rerun
    assert "cow · stage_1:" in first_stderr and "cow · stage_2:" in first_stderr, first_stderr[-2000:]
    # the batch's own bar over the stage bars: its last line counts every asset and names the last one
    bars = [seg for seg in re.split(r"[\r\n]", first_stderr) if "batch assets.csv:" in seg]
    assert bars and "1/1" in bars[-1] and "cow" in bars[-1], bars[-3:] or first_stderr[-2000:]
    assert "0/1" in bars[0] and "asset" in bars[0], bars[:3]


def test_batch_bar_counts_assets_and_names_the_one_waited_on(capsys, tmp_path):
    """castex_flows.library._collect's bar (castex.log.progress_bar's style) on three finished assets:
    each asset is named while it is waited on and the bar ends at 3/3."""
    from castex_flows import library

    class Future:
        def __init__(self, row):
            self.row = row

        def result(self, timeout=None):
            return self.row

    assets = [{"id": n, "mesh": "m.obj", "prompt": "p", "overrides": []} for n in ("cow", "chair", "lamp")]
    rows, stopped = library._collect([Future({"id": a["id"], "status": "ok"}) for a in assets], assets,
                                     tmp_path / "lib", "batch lib.csv")
    assert not stopped and [r["id"] for r in rows] == ["cow", "chair", "lamp"]
    bars = [seg for seg in re.split(r"[\r\n]", capsys.readouterr().err) if seg.startswith("batch lib.csv:")]
    assert "3/3" in bars[-1] and "lamp" in bars[-1], bars
    for i, name in enumerate(("cow", "chair", "lamp")):  # named while it was the one waited on (i done)
        assert any(f"{i}/3" in b and name in b for b in bars), (name, bars)
