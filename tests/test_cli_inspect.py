"""`castex inspect MESH [--json]`: the report is the files' truth, errors are one clean message."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from castex.cli import app
from cli_helpers import run_cli

runner = CliRunner()


def _inspect_json(path):
    res = runner.invoke(app, ["inspect", str(path), "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_json_report_spot(spot_obj):
    r = _inspect_json(spot_obj)
    # numbers from the file itself (independently counted lines) and from topology
    lines = spot_obj.read_text().splitlines()
    assert r["file_counts"]["v"] == sum(ln.startswith("v ") for ln in lines) == 2930
    assert r["file_counts"]["vt"] == sum(ln.startswith("vt ") for ln in lines) == 3225
    assert r["faces"] == sum(ln.startswith("f ") for ln in lines) == 5856
    assert r["vertices"] == 3225 and r["uv"]["present"] and r["uv"]["faces_with_uv"] == 5856
    v = [[float(x) for x in ln.split()[1:4]] for ln in lines if ln.startswith("v ")]
    assert r["bbox_min"] == [min(p[i] for p in v) for i in range(3)]
    assert r["bbox_max"] == [max(p[i] for p in v) for i in range(3)]
    assert r["genus"] == 0 and r["watertight"] and r["components"] == 1
    assert r["textures"]["base_color"]["file"] == "spot_texture.png"
    assert [m["name"] for m in r["materials"]] == ["initialShadingGroup"]


def test_text_report_bob_and_blub(bob_obj, blub_obj):
    res = runner.invoke(app, ["inspect", str(bob_obj)])
    assert res.exit_code == 0, res.output
    assert "genus 1" in res.stdout and "Euler characteristic 0" in res.stdout
    assert "triangles 10688" in res.stdout and "5344 v, 5647 vt" in res.stdout
    assert "texture base_color: 2048x2048 (bob_diffuse.png)" in res.stdout
    res = runner.invoke(app, ["inspect", str(blub_obj)])
    assert res.exit_code == 0, res.output
    assert "UVs: none" in res.stdout and "xatlas" in res.stdout and "textures: none" in res.stdout
    assert "triangles 14208" in res.stdout


def test_inspect_bad_input_is_a_clean_error(tmp_path):
    missing = tmp_path / "missing.glb"
    res = runner.invoke(app, ["inspect", str(missing)])
    assert res.exit_code == 2
    assert str(missing) in res.output and "does not exist" in res.output
    assert "Traceback" not in res.output


def test_console_script(spot_obj):
    proc = run_cli(["inspect", str(spot_obj), "--json"], timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["faces"] == 5856


@pytest.mark.parametrize("name", ["spot", "bob"])
def test_warnings_are_empty_for_clean_assets(name, spot_obj, bob_obj):
    r = _inspect_json({"spot": spot_obj, "bob": bob_obj}[name])
    assert r["warnings"] == [] and r["degenerate_faces"] == 0 and r["duplicate_faces"] == 0


def test_entry_point_exits_without_nanobind_leak_lines():
    """`python -m castex.cli` (what `make demo` runs) leaves through castex.cli.main: after OpenImageIO has read
    spot's texture, stderr holds no `nanobind: leaked` report (43 lines before the fix), and exit codes survive."""
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    ok = run_cli(["inspect", "examples/spot/spot.obj"], cwd=repo, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "spot_texture.png" in ok.stdout or "texture" in ok.stdout
    assert "nanobind" not in ok.stderr and "leaked" not in ok.stderr, ok.stderr[:500]
    bad = run_cli(["inspect", "no_such_mesh.obj"], cwd=repo, timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("error: no_such_mesh.obj"), (bad.returncode, bad.stderr)
