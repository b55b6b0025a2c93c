"""The qa stage in a library and the review loop (issue #22), end to end through the `castex` CLI.

A smoke library of three assets writes qa/qa.json for each and an index.html with the flags; the page,
served by `castex review` and driven in headless Chromium, rejects one asset (note + new prompt) and
approves another; `castex batch --rerun rejected` then re-textures only the rejected one (its stages
not Cached), answers the undecided one from the cache (every stage Cached) and leaves the approved one's
folder untouched. `castex qa` runs on a GLB another tool (trimesh) wrote.
"""

from __future__ import annotations

import json
import subprocess
import threading
from pathlib import Path

import pytest

from cli_helpers import castex_cli

# one view a step, stage II at 64 px: what the review checks is the qa/decision plumbing, not the maps
FAST = ["--preset", "smoke", "--set", "stage_1.steps=2", "--set", "stage_2.steps=2", "--set", "texture.size=64",
        "--set", "stage_1.views_per_step=1", "--set", "stage_2.views_per_step=1", "--set", "stage_2.resolution=64",
        "--set", "export.turntable=false", "--set", "export.contact_sheet=false", "--set", "qa.resolution=64"]
QA_FLAGS = 8


def stages(run: Path) -> dict[str, str]:
    return {n: s["status"] for n, s in json.loads((run / "manifest.json").read_text())["stages"].items()}


@pytest.fixture(scope="module")
def library(spot_obj, tmp_path_factory):
    root = tmp_path_factory.mktemp("review")
    manifest = root / "assets.csv"
    manifest.write_text("id,mesh,prompt\n" f"cow,{spot_obj},a cow\n" f"red,{spot_obj},a red cow\n"
                        f"blue,{spot_obj},a blue cow\n")
    out = root / "lib"
    proc = castex_cli("batch", str(manifest), "-o", str(out), *FAST, timeout=1800)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return manifest, out


def test_library_writes_qa_for_every_asset(library):
    manifest, out = library
    for asset in ("cow", "red", "blue"):
        rep = json.loads((out / asset / "qa" / "qa.json").read_text())
        assert len(rep["flags"]) == QA_FLAGS and rep["overall"] in ("ok", "warn", "fail")
        assert stages(out / asset)["qa"] == "completed"
        assert 0.0 <= rep["materials"][0]["unseen_fraction"] <= 1.0
        for key in ("unseen_image", "seam_image"):
            assert (out / asset / "qa" / rep["materials"][0][key]).is_file()
    rows = json.loads((out / "library.json").read_text())["assets"]
    assert all(r["qa"] and r["qa"]["overall"] for r in rows)


def test_review_in_chromium_then_rerun_only_the_rejected(library, node_js_dir, tmp_path):
    from castex.review import decisions_path, make_server

    manifest, out = library
    server = make_server(out, 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/index.html"
        proc = subprocess.run(["node", str(node_js_dir / "review_library.cjs"), url, "red", "cow",
                               "shadows painted on the back", "a green cow"], capture_output=True, text=True,
                              timeout=180)
    finally:
        server.shutdown()
        server.server_close()
    assert proc.returncode == 0, proc.stderr[-3000:]
    page = json.loads(proc.stdout)
    assert not page["errors"], page["errors"]
    assert {r["id"] for r in page["before"]} == {"cow", "red", "blue"}
    for row in page["before"]:
        assert len(row["flags"]) == QA_FLAGS and all(f in ("ok", "warn", "fail") for f in row["flags"])
        assert row["images"] and all(i["ok"] for i in row["images"]), row
    assert page["byName"] == ["blue", "cow", "red"]
    after = {r["id"]: r["decision"] for r in page["after"]}
    assert after == {"red": "rejected", "cow": "approved", "blue": "pending"}
    saved = json.loads(decisions_path(manifest).read_text())["decisions"]
    assert saved["red"]["prompt"] == "a green cow" and saved["red"]["note"] == "shadows painted on the back"
    assert decisions_path(manifest).parent == manifest.parent

    approved_manifest = (out / "cow" / "manifest.json").stat().st_mtime_ns
    proc = castex_cli("batch", str(manifest), "-o", str(out), *FAST, "--rerun", "rejected", timeout=1800)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    red = stages(out / "red")
    for stage in ("encode_prompt", "stage_1", "stage_2", "export", "qa"):
        assert red[stage] == "completed", red
    assert red["load"] == "cached"  # the mesh did not change
    assert set(stages(out / "blue").values()) == {"cached"}
    assert (out / "cow" / "manifest.json").stat().st_mtime_ns == approved_manifest  # never touched again
    assert json.loads((out / "red" / "manifest.json").read_text())["inputs"]["prompt"]["text"] == "a green cow"
    rec = json.loads(decisions_path(manifest).read_text())["decisions"]["red"]
    assert rec["decision"] == "pending" and rec["reruns"] == 1 and rec["applied"] == {"prompt": "a green cow"}
    assert {r["id"] for r in json.loads((out / "library.json").read_text())["assets"]} == {"cow", "red", "blue"}


def test_review_server_refuses_what_is_not_a_decision_or_a_library_file(tmp_path):
    import urllib.error
    import urllib.request

    from castex.review import make_server

    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "library.json").write_text(json.dumps({"manifest": str(tmp_path / "m.csv"), "assets": [{"id": "a"}]}))
    (lib / "index.html").write_text("<html></html>")
    (tmp_path / "secret.txt").write_text("no")
    (lib / "link.txt").symlink_to(tmp_path / "secret.txt")
    server = make_server(lib, 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        assert urllib.request.urlopen(base + "/index.html").status == 200
        for bad in ("/../secret.txt", "/%2e%2e/secret.txt", "/link.txt"):
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(base + bad)
            assert err.value.code == 404
        for body in ({"id": "zzz", "decision": "rejected"}, {"id": "a", "decision": "burn"}, [1]):
            req = urllib.request.Request(base + "/api/decisions", json.dumps(body).encode(), method="POST")
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(req)
            assert err.value.code == 400
        req = urllib.request.Request(base + "/api/decisions", json.dumps({"id": "a", "decision": "approved"}).encode(),
                                     method="POST")
        assert json.loads(urllib.request.urlopen(req).read())["decision"] == "approved"
        assert json.loads((tmp_path / "m.review.json").read_text())["decisions"]["a"]["decision"] == "approved"
    finally:
        server.shutdown()
        server.server_close()


def test_castex_qa_on_a_glb_castex_did_not_make(spot3_glb, tmp_path):
    proc = castex_cli("qa", str(spot3_glb["path"]), "-o", str(tmp_path / "qa"), "--preset", "smoke")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert len(rep["materials"]) == 3 and set(rep["flags"]) and rep["overall"] in ("ok", "warn", "fail")
    # constant 16² textures: nothing above half-Nyquist, so the detail is the coarsest size tried
    assert all(m["effective_resolution"] <= 16 for m in rep["materials"])
    assert (tmp_path / "qa" / "qa.json").is_file()
    bad = castex_cli("qa", str(tmp_path / "missing.glb"))
    assert bad.returncode == 2 and bad.stderr.startswith("error:") and "Traceback" not in bad.stderr


def test_rerun_plan_changes_only_the_rejected_rows(tmp_path):
    """apply_decisions / mark_rerun without Prefect: rejected → new prompt or next seed, approved → untouched,
    undecided → as it was; after the rerun the row is pending and later batches keep what was applied."""
    from castex.review import apply_decisions, mark_rerun, read_decisions, record_decision

    manifest = tmp_path / "assets.csv"
    assets = [{"id": i, "mesh": "m.obj", "prompt": f"a {i}", "overrides": []} for i in ("a", "b", "c", "d")]
    record_decision(manifest, "a", {"decision": "approved", "note": "", "prompt": ""})
    record_decision(manifest, "b", {"decision": "rejected", "note": "too dark", "prompt": ""})
    record_decision(manifest, "c", {"decision": "rejected", "note": "", "prompt": "a green c"})
    rows, rerun, skip = apply_decisions(assets, read_decisions(manifest), "rejected", lambda a: 7)
    by_id = {r["id"]: r for r in rows}
    assert skip == {"a"} and rerun == ["b", "c"]
    assert by_id["b"]["overrides"] == ["seed=8"] and by_id["b"]["prompt"] == "a b"
    assert by_id["c"]["prompt"] == "a green c" and by_id["c"]["overrides"] == []
    assert by_id["d"] == assets[3]
    mark_rerun(manifest, rows, rerun)
    saved = read_decisions(manifest)
    assert saved["b"]["decision"] == "pending" and saved["b"]["reruns"] == 1 and saved["b"]["applied"] == {"seed": 8}
    # a plain batch later applies the rerun's seed/prompt (so its result stays cached) and reruns nothing
    rows, rerun, skip = apply_decisions(assets, read_decisions(manifest), None, lambda a: 7)
    assert rerun == [] and skip == set()
    assert {r["id"]: (r["prompt"], r["overrides"]) for r in rows} == {
        "a": ("a a", []), "b": ("a b", ["seed=8"]), "c": ("a green c", []), "d": ("a d", [])}
    # rejected again: the seed moves on from the applied one
    record_decision(manifest, "b", {"decision": "rejected", "note": "", "prompt": ""})
    rows, rerun, _ = apply_decisions(assets, read_decisions(manifest), "rejected", lambda a: 7)
    assert rerun == ["b"] and {r["id"]: r for r in rows}["b"]["overrides"] == ["seed=9"]
