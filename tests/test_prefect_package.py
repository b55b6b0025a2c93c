"""castex installed from a regular (non-editable) wheel next to a user's Prefect project.

Known answers: the wheel's file list (no top-level ``flows`` package: castex's flow code
installs as ``castex_flows``), Python's own import resolution in a throw-away venv (the
user's ``flows/`` folder — a namespace package, as Prefect projects usually have it — is
the ``flows`` that gets imported, castex and castex_flows come from the wheel), and the
Prefect server's REST API: the user's own flow composing castex's ``texture_asset``
completes, and castex's log lines reach the API from it (no PREFECT_LOGGING_EXTRA_LOGGERS).
"""

from __future__ import annotations

import shutil
import subprocess
import sysconfig
import sys
import zipfile
from pathlib import Path

import pytest

from prefect_helpers import MINI, REPO, base_env

pytestmark = pytest.mark.slow

USER_FLOW = '''
from prefect import flow

from castex_flows.texture_asset import texture_asset


@flow(name="user_flow")
def user_flow(mesh: str, out: str, overrides: list[str]) -> str:
    """A user's own flow that composes castex's."""
    result = texture_asset(mesh, "a cow", out, preset="smoke", overrides=overrides)
    return result["out"]
'''

SCRIPT = '''
import json, sys
import castex, castex_flows, flows
from flows.mine import user_flow  # the user's package, not castex's

print("WHERE", json.dumps({"castex": castex.__file__, "castex_flows": list(castex_flows.__path__),
                           "flows": list(flows.__path__)}))
mesh, out, overrides = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
print("OUT", user_flow(mesh, out, overrides))
'''


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """castex's wheel, built from a copy of the working tree (the build must not write into the checkout)."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(REPO / name, src / name)
    for name in ("castex", "flows", "castex_flows"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    dist = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
                    "-w", str(dist), str(src)], check=True, timeout=600, capture_output=True)
    return next(dist.glob("castex-*.whl"))


def test_the_wheel_claims_castex_and_castex_flows_only(wheel):
    tops = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist() if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"castex", "castex_flows"}, tops
    names = set(zipfile.ZipFile(wheel).namelist())
    # guard.py: prefect.yaml's flow-run command (`python -m castex_flows.guard`) runs from the installed castex
    assert {"castex_flows/texture_asset.py", "castex_flows/tasks.py", "castex_flows/library.py",
            "castex_flows/guard.py"} <= names


def test_a_user_project_with_its_own_flows_composes_castex_from_the_wheel(wheel, prefect_server, spot_obj,
                                                                         tiny_cache, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True,
                   timeout=600, capture_output=True)
    if sys.prefix != sys.base_prefix:  # the suite runs in a venv: --system-site-packages gives the base Python's
        # packages, not this venv's, so the throw-away venv sees this one's (castex's dependencies) through a .pth
        # line, after its own site-packages (the wheel's castex comes first; no .pth of this venv runs there), written
        # after the wheel's install (pip would see this venv's castex through it and skip the install)
        site_dir = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  check=True, capture_output=True, text=True).stdout.strip()
        outer = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
        Path(site_dir, "outer-env.pth").write_text("".join(f"{p}\n" for p in sorted(outer)))
    project = tmp_path / "project"
    (project / "flows").mkdir(parents=True)  # no __init__.py: a namespace package, as `prefect init` leaves it
    (project / "flows" / "mine.py").write_text(USER_FLOW)
    (project / "run.py").write_text(SCRIPT)
    env = base_env(PREFECT_API_URL=prefect_server.url, PREFECT_HOME=str(tmp_path / "prefect-home"),
                   CASTEX_CACHE=str(tiny_cache))
    env.pop("PYTHONPATH")  # the wheel's castex, not the checkout's
    env.pop("PREFECT_LOGGING_EXTRA_LOGGERS", None)
    out = tmp_path / "composed"
    proc = subprocess.run([str(python), "run.py", str(spot_obj), str(out), __import__("json").dumps(MINI)],
                          cwd=project, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    import json

    where = json.loads(proc.stdout.split("WHERE ", 1)[1].splitlines()[0])
    site = str(venv / "lib")
    assert where["castex"].startswith(site) and all(p.startswith(site) for p in where["castex_flows"]), where
    assert where["flows"] == [str(project / "flows")], where
    assert (out / "asset.glb").is_file()

    runs = {r["name"]: r for r in prefect_server.flow_runs()}
    parent = next(r for r in runs.values() if r["flow_id"] and r["parameters"].get("out") == str(out)
                  and "overrides" in r["parameters"] and r["name"] != "composed · a cow")
    child = runs["composed · a cow"]
    assert parent["state_type"] == child["state_type"] == "COMPLETED"
    logs = [e for e in prefect_server.logs([child["id"]]) if e["name"].startswith("castex")]
    assert any("stage_1 step 3/3" in e["message"] for e in logs), [e["message"] for e in logs]
    print(f"API evidence (composed user flow): {len(logs)} castex log lines")
