"""Shared pytest fixtures.

Test data lives inside the repository (licences and provenance in
``tests/data/README.md``): Bob and Blub under ``tests/data/``, Spot is the example
in ``examples/spot/``, and the sky HDRI and the evaluation lists ship inside the
package (``castex/data/``). A test whose file is missing fails — never skips.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# Prefect reads its settings when first imported: give the whole test session one
# private, throw-away Prefect home (ephemeral API + SQLite) before anything imports it.
os.environ.setdefault("PREFECT_HOME", tempfile.mkdtemp(prefix="castex-test-prefect-"))
# Under pytest-xdist (`make test` runs 3 workers) each worker is a session of its own and inherits the
# controller's environment: it gets a Prefect home of its own too (its own SQLite database, which two
# sessions' servers would otherwise write at once), unless the user exported PREFECT_HOME.
_XDIST_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
if not _XDIST_WORKER:
    os.environ.setdefault("CASTEX_TEST_PREFECT_HOME", os.environ["PREFECT_HOME"])  # the home the controller chose
elif os.environ["PREFECT_HOME"] == os.environ.get("CASTEX_TEST_PREFECT_HOME") \
        and Path(os.environ["PREFECT_HOME"]).name.startswith("castex-test-prefect-"):
    os.environ["PREFECT_HOME"] = tempfile.mkdtemp(prefix=f"castex-test-prefect-{_XDIST_WORKER}-")
    os.environ["CASTEX_TEST_PREFECT_HOME"] = ""  # a pytest that this worker's tests start keeps this home

# Every Prefect client (the API client, the events websocket, its server-version check) builds an SSL context that
# loads a CA bundle, certifi's 118 certificates by default, also for an http:// API: 15 of them in a MINI `castex
# texture`, 2.06 CPU-s of it on the slow 2-core box (0.087 s each). Every server the tests start is plain http on
# 127.0.0.1, so no certificate is ever checked: a one-certificate bundle (tests/data/README.md) makes each context
# 0.0017 s (0.18 s a run; measured with a counting wrapper). Set before anything imports Prefect, as PREFECT_HOME.
os.environ.setdefault("PREFECT_API_SSL_CERT_FILE", str(Path(__file__).resolve().parent / "data" / "loopback-ca.pem"))

# Under xdist the workers share the cores: each worker (and the castex, Blender and pytest processes its
# tests start, which inherit this) gets its share of OpenMP threads, unless the user set it. Two workers of
# two torch threads each on the 2-core box spun against each other: a torch-heavy sample of the suite
# (test_light, test_render_shading, test_sds, test_sds_core, test_unwrap; -n 2) took 74 CPU-s and 39 s
# with the default, 43 CPU-s and 25 s with one thread per worker.
if _XDIST_WORKER and os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    os.environ.setdefault("OMP_NUM_THREADS",
                          str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))))

REPO_ROOT = Path(__file__).resolve().parents[1]
DATA_DIR = REPO_ROOT / "tests" / "data"
EXAMPLES_DIR = REPO_ROOT / "examples"
PACKAGE_DATA_DIR = REPO_ROOT / "castex" / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """``tests/data`` (Bob, Blub); fails (not skips) when it is missing."""
    if not DATA_DIR.is_dir():
        pytest.fail(f"test data folder {DATA_DIR} is missing: it is part of the repository", pytrace=False)
    return DATA_DIR


def _need(path: Path) -> Path:
    if not path.is_file():
        pytest.fail(f"test data file {path} is missing", pytrace=False)
    return path


@pytest.fixture(scope="session")
def spot_obj() -> Path:
    """Keenan Crane's Spot: 2930 v / 3225 vt / 5856 triangles, UVs + albedo texture."""
    return _need(EXAMPLES_DIR / "spot" / "spot.obj")


@pytest.fixture(scope="session")
def bob_obj(data_dir: Path) -> Path:
    """Bob the duck: 5344 v / 5647 vt / 10688 triangles, genus 1, UVs + albedo."""
    return _need(data_dir / "bob" / "bob_tri.obj")


@pytest.fixture(scope="session")
def blub_obj(data_dir: Path) -> Path:
    """Blub the fish: 7106 v / 14208 triangles, no UVs."""
    return _need(data_dir / "blub" / "blub_no_texture.obj")


@pytest.fixture(scope="session")
def sky_hdr() -> Path:
    """Poly Haven's mud_road_puresky 1k (1024×512 Radiance HDR, CC0), shipped in the package."""
    return _need(PACKAGE_DATA_DIR / "envmaps" / "mud_road_puresky_1k.hdr")


@pytest.fixture(scope="session")
def objaverse_subset_csv() -> Path:
    """The 410-object Objaverse evaluation list (Text2Tex / CasTex), shipped in the package."""
    return _need(PACKAGE_DATA_DIR / "text2tex_objaverse_subset.csv")


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory) -> Path:
    """A private castex cache with the tiny IF-shaped test models built once per session.

    Use with ``monkeypatch.setenv("CASTEX_CACHE", str(tiny_cache))`` so the
    guidance loaders find ``castex/tiny-if-I`` / ``-II`` there.
    """
    from castex.guidance.tiny import TINY_MODEL_IDS, ensure_tiny_model

    root = tmp_path_factory.mktemp("castex-cache")
    for model_id in TINY_MODEL_IDS:
        ensure_tiny_model(model_id, root=root / "models")
    return root


# --- export tests (castex/export): external tools and exported runs ----------------
JS_DIR = REPO_ROOT / "tests" / "js"


MISSING_TOOL = "missing tool: "  # prefix of every skip reason _missing_tool gives (the summary groups on it)


def pytest_addoption(parser) -> None:
    parser.addoption(
        "--require-tools", action="store_true", default=False,
        help="fail (instead of skip) the tests whose external tool is missing: node, npm packages, "
             "Chromium, Blender's bpy, Mitsuba's libLLVM 19 (`make test` passes it after scripts/setup.sh)")


def _missing_tool(what: str, why: str = "") -> None:
    """A tool scripts/setup.sh installs is absent: fail under ``--require-tools``, else skip.

    One rule, no environment variable: ``make test`` runs set-up and then
    ``pytest --require-tools``, so there a missing tool is a broken set-up; a
    developer's plain ``pytest`` skips and the terminal summary says what and why.
    ``what`` names the tool (one line, it goes into the summary); ``why`` adds detail.
    """
    msg = f"{what} is not installed: run `bash scripts/setup.sh` (it installs it)" + (f"; {why}" if why else "")
    if _REQUIRE_TOOLS[0]:
        pytest.fail(f"{msg} [--require-tools]", pytrace=False)
    pytest.skip(MISSING_TOOL + msg)


_REQUIRE_TOOLS = [False]


def pytest_configure(config) -> None:
    _REQUIRE_TOOLS[0] = bool(config.getoption("--require-tools"))
    config.addinivalue_line("markers", "requires_cuda: needs a CUDA device (hardware, not an installable tool)")


# Hardware is not a tool: no set-up can install a GPU, so a test marked `requires_cuda` skips where there is
# none, also under --require-tools, and the summary counts it apart from missing tools. What such a test needs
# besides the device (e.g. the `cuda` extra) it asserts itself, so on a CUDA machine a missing package fails.
NO_HARDWARE = "hardware not present: "


def pytest_runtest_setup(item) -> None:
    if item.get_closest_marker("requires_cuda") is not None:
        import torch

        if not torch.cuda.is_available():
            pytest.skip(NO_HARDWARE + "a CUDA device (torch.cuda.is_available() is False)")
    # The shared CLI Prefect server (tests/cli_helpers.py) starts here, in set-up, before a module that runs
    # `castex` asks for it: never inside a test's timed region (refusal timings), never as a fixture (the
    # xdist grouping would put every CLI test on one worker). One per pytest process; stopped at exit.
    # The same for this process's castex fork server (tests/cli_helpers.py: ≈ 5.6 CPU-s, 20-40 s wall loaded).
    module = item.module
    if any(getattr(module, name, None) is not None for name in ("cli_env", "castex_cli", "run_cli")):
        from prefect_helpers import cli_server

        cli_server()
        if os.environ.get("CASTEX_TEST_FORK", "1") != "0":
            from cli_helpers import fork_server

            fork_server()


# --- pytest-xdist: which tests must share a worker (`make test`: -n 3 --dist loadgroup) -------------
# A fixture wider than a function is computed once per worker, so the tests using one (a module's smoke
# run, export_runs, the session's Prefect server) go to one worker, in their file order. A file's tests
# stay together on one worker, except in XDIST_SPLIT_FILES (long end-to-end tests, each on its own
# tmp_path and fixtures, checked to not depend on one another): there each test (or fixture group) goes
# wherever a worker is free. Cheap session fixtures (paths, a mesh in memory, the tiny models) may be
# built once per worker instead.
CHEAP_SHARED_FIXTURES = {"data_dir", "spot_obj", "bob_obj", "blub_obj", "sky_hdr", "objaverse_subset_csv",
                         "uv_sphere", "node_js_dir", "gltf_validate", "bpy_python", "tiny_cache"}
XDIST_SPLIT_FILES = {"test_flows.py", "test_gpu_check.py", "test_prefect_dask.py", "test_recovery.py",
                     "test_api.py", "test_guidance_gmm.py", "test_memory.py"}
# handed out first, in this order: longest group first (a whole file, or for XDIST_SPLIT_FILES its longest test),
# by the wall seconds of the last whole-suite `--durations` (2026-12-24, 826 s in all: prefect_server 155, bad_input
# 137, recovery's bake 127, gpu_check's dry run 118, ... timings 38). Longest first keeps the three workers finishing
# together: the earlier order left test_review (98 s) for the end, one worker finishing 90 s after the other two
# (that run's durations replayed through xdist's loadgroup hand-out: 812 s for the last worker with the old
# order, 748 s with this one).
# Only an order: a file missing here just runs later.
XDIST_SLOW_FIRST = ("test_prefect_server.py", "test_bad_input.py", "test_recovery.py", "test_gpu_check.py",
                    "test_prefect_dask.py", "test_blender_addon.py", "test_review.py", "test_mutants.py",
                    "test_prefect_worker_sigterm.py", "test_prefect_settings_cli.py", "test_prefect_timeouts.py",
                    "test_prefect_package.py", "test_flows.py", "test_roundtrip_corpus.py", "test_forkserver.py",
                    "test_multi_material.py", "test_hard_edges.py", "test_timings.py")


def _xdist_groups(items) -> list[str]:
    """One group name per item (union-find: a file's tests, and the users of one fixture instance)."""
    parent: dict[str, str] = {}

    def find(x: str) -> str:
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    keys = []
    for item in items:
        key = "test:" + item.nodeid
        find(key)
        if item.path.name not in XDIST_SPLIT_FILES:
            parent[find(key)] = find(f"file:{item.path}")
        info = getattr(item, "_fixtureinfo", None)
        for name, defs in (info.name2fixturedefs.items() if info else ()):
            fixturedef = defs[-1]
            if fixturedef.scope == "function" or not fixturedef.baseid or name in CHEAP_SHARED_FIXTURES:
                continue  # per test, or pytest's / a plugin's own (tmp_path_factory, ...), or cheap
            where = item.path if fixturedef.scope in ("module", "class") else ""
            parent[find(key)] = find(f"fixture:{name}@{where}")
        keys.append(key)
    return [find(k) for k in keys]


def pytest_collection_modifyitems(config, items) -> None:
    """Under xdist: mark each test's group and hand out the slow groups first; the order of the tests
    within a group is unchanged (and nothing changes without xdist)."""
    if not hasattr(config, "workerinput"):  # not an xdist worker (a pytest a test starts inherits the env var)
        return
    groups = _xdist_groups(items)
    rank: dict[str, tuple[int, int]] = {}
    for item, group in zip(items, groups):
        file_rank = XDIST_SLOW_FIRST.index(item.path.name) if item.path.name in XDIST_SLOW_FIRST else len(XDIST_SLOW_FIRST)
        slow = 0 if item.get_closest_marker("slow") else 1
        rank[group] = min(rank.get(group, (file_rank, slow)), (file_rank, slow))
        item.add_marker(pytest.mark.xdist_group(group))
    order = {id(item): (*rank[group], i) for i, (item, group) in enumerate(zip(items, groups))}
    items.sort(key=lambda item: order[id(item)])


def pytest_collection_finish(session) -> None:
    """Freeze what collection built (the test modules, torch, Prefect, ... : most of a worker's heap) out of the
    cyclic collector's full passes, as castex's CLI does after its imports (castex/startup_gc.py): every later
    full collection walked it again. CASTEX_TEST_GC_FREEZE=0 leaves the collector as it is, e.g. to compare."""
    if os.environ.get("CASTEX_TEST_GC_FREEZE", "1") != "0":
        import gc

        gc.freeze()


def pytest_unconfigure(config) -> None:
    """The frozen heap back to the collector before the interpreter's final collection, so exit frees what a
    plain pytest's exit frees (nanobind reports what is still alive then as "leaked" lines)."""
    import gc

    gc.unfreeze()


def _skip_reason(report) -> str:
    longrepr = report.longrepr
    reason = longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)
    return reason.removeprefix("Skipped: ")


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    """One line: how many tests were skipped for a missing tool, and which tools."""
    counts: dict[str, int] = {}
    for report in terminalreporter.stats.get("skipped", []):
        reason = _skip_reason(report)
        if reason.startswith(MISSING_TOOL):
            tool = reason[len(MISSING_TOOL):].split(" is not installed")[0].splitlines()[0]
            counts[tool] = counts.get(tool, 0) + 1
    hardware = [r for r in terminalreporter.stats.get("skipped", []) if _skip_reason(r).startswith(NO_HARDWARE)]
    if hardware:
        what = sorted({_skip_reason(r)[len(NO_HARDWARE):].split(" (")[0] for r in hardware})
        terminalreporter.write_line(f"castex: skipped {len(hardware)} tests for hardware not present here: "
                                    f"{'; '.join(what)} (not a missing tool; they run where it is)", yellow=True)
    if counts:
        tools = "; ".join(f"{tool} ({n})" for tool, n in counts.items())
        terminalreporter.write_line(
            f"castex: skipped {sum(counts.values())} tests needing tools that are not installed: {tools} "
            f"-- `make test` installs them and fails instead (pytest --require-tools)", yellow=True)


@pytest.fixture(scope="session")
def node_js_dir() -> Path:
    """tests/js with its node_modules (gltf-validator, playwright-core) installed."""
    import shutil

    if shutil.which("node") is None:
        _missing_tool("node (Debian nodejs)")
    for pkg in ("gltf-validator", "playwright-core"):
        if not (JS_DIR / "node_modules" / pkg / "package.json").is_file():
            _missing_tool(f"npm package {pkg} (tests/js/node_modules)")
    return JS_DIR


@pytest.fixture(scope="session")
def gltf_validate(node_js_dir: Path):
    """``validate(*paths) -> list[report]``: the Khronos glTF validator run with node."""
    import json
    import subprocess

    def validate(*paths: Path) -> list[dict]:
        proc = subprocess.run(["node", str(node_js_dir / "validate_gltf.cjs"), *map(str, paths)],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, f"gltf-validator failed to run: {proc.stderr[-2000:]}"
        return json.loads(proc.stdout)

    return validate


@pytest.fixture(scope="session")
def bpy_python() -> Path:
    """A Python with Blender's ``bpy``: the venv scripts/setup.sh makes (castex.eval.blender finds it)."""
    from castex.errors import CastexError
    from castex.eval.blender import find_blender_python

    try:
        return find_blender_python()[0]
    except CastexError as exc:
        _missing_tool("Blender's bpy", str(exc))


def make_test_maps(size: int, seed: int = 0):
    """Deterministic, non-trivial PBR maps ``size``² (smooth colour, gradient, checker, tilted normals)."""
    import math

    import torch

    from castex.textures import PBRMaps

    y, x = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    kd = torch.stack([0.5 + 0.4 * torch.sin(2 * math.pi * (3 * x + seed)),
                      0.5 + 0.4 * torch.cos(2 * math.pi * 2 * y),
                      0.3 + 0.6 * x * y], dim=-1)
    rough = (0.05 + 0.9 * x)[..., None]
    metal = (((x * 8).floor() + (y * 8).floor()) % 2 * 0.8 + 0.1)[..., None]
    n = torch.stack([0.3 * torch.sin(2 * math.pi * 4 * x), 0.3 * torch.cos(2 * math.pi * 4 * y), torch.ones_like(x)], -1)
    return PBRMaps(kd, rough, metal, n / n.norm(dim=-1, keepdim=True))


@pytest.fixture(scope="session")
def export_runs(tmp_path_factory, spot_obj: Path, blub_obj: Path) -> dict:
    """Spot (UVs kept) and Blub (xatlas atlas) through load → preprocess → unwrap → export at 256².

    ``{"spot": {...}, "blub": {...}}`` each with ``run`` (run folder), ``source``,
    ``outputs`` (the export stage's ``{name: path}``), ``maps`` (the PBRMaps saved).
    Previews are off here (tests/test_export_previews.py renders them).
    """
    from castex.config import load_config
    from castex.stages import export, load, preprocess, unwrap

    cfg = load_config("smoke")
    runs = {}
    for name, src, mode in (("spot", spot_obj, "keep"), ("blub", blub_obj, "auto")):
        run = tmp_path_factory.mktemp(f"export-{name}")
        a = load.run(src, run)
        b = preprocess.run(a["mesh"], cfg.mesh, run)
        c = unwrap.run(b["mesh"], cfg.unwrap.model_copy(update={"mode": mode}), 256, run)
        maps = make_test_maps(256, seed=len(name))
        maps_path = maps.save(run / "stage_1" / "maps.pt")
        ecfg = cfg.export.model_copy(update={"contact_sheet": False, "turntable": False})
        out = export.run(c["mesh"], maps_path, ecfg, run, metadata={"prompt": f"a {name}", "seed": 7, "name": name})
        runs[name] = {"run": run, "source": src, "outputs": out, "maps": maps, "uv_mesh": c["mesh"]}
    return runs


# --- renderer test geometry (issue #3) ------------------------------------------------
def make_uv_sphere(n_lat: int = 32, n_lon: int = 64, radius: float = 1.0):
    """A UV sphere with analytic normals, UVs (u = longitude, v = latitude, seam duplicated)
    and tangents along +u (w = +1: bitangent = cross(n, t) points along +v, up).

    u = 0.5 + atan2(x, z) / 2π, v = 0.5 + asin(y) / π; triangles counter-clockwise seen
    from outside.
    """
    import numpy as np

    from castex.mesh import MeshData

    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)  # v = 0 .. 1
    lon = np.linspace(-np.pi, np.pi, n_lon + 1)  # u = 0 .. 1
    th, ph = np.meshgrid(lat, lon, indexing="ij")  # [n_lat+1, n_lon+1]
    n = np.stack([np.cos(th) * np.sin(ph), np.sin(th), np.cos(th) * np.cos(ph)], -1).reshape(-1, 3)
    uv = np.stack([(ph + np.pi) / (2 * np.pi), (th + np.pi / 2) / np.pi], -1).reshape(-1, 2)
    t = np.stack([np.cos(ph), np.zeros_like(ph), -np.sin(ph)], -1).reshape(-1, 3)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    pos = n * radius
    area = np.linalg.norm(np.cross(pos[faces[:, 1]] - pos[faces[:, 0]], pos[faces[:, 2]] - pos[faces[:, 0]]), axis=1)
    faces = faces[area > 1e-12]  # drop the degenerate pole triangles
    tangents = np.concatenate([t, np.ones((len(t), 1))], 1)
    return MeshData(pos, faces, uv, n, tangents, meta={"source": "uv sphere (tests)"})


@pytest.fixture(scope="session")
def uv_sphere():
    """Unit UV sphere, 32 × 64 (see :func:`make_uv_sphere`)."""
    return make_uv_sphere()


@pytest.fixture
def no_inception_weights(tmp_path, monkeypatch):
    """Call it to make InceptionV3 weights unavailable: empty TORCH_HOME, no env path, no network."""
    import urllib.error

    def apply() -> None:
        from castex.eval import metrics

        monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch-home"))
        monkeypatch.delenv("CASTEX_INCEPTION_WEIGHTS", raising=False)
        metrics._import_torchmetrics_image()
        import torch_fidelity.feature_extractor_inceptionv3 as fe

        def offline(*a, **k):
            raise urllib.error.URLError("no network (simulated)")

        monkeypatch.setattr(fe, "load_state_dict_from_url", offline)

    return apply


def install_distribution(root: Path, name: str, version: str, entry_points: dict[str, str], package: str,
                         source: str) -> Path:
    """Build and ``pip install --target`` a one-package distribution declaring ``castex.plugins`` entry points
    (no network); → the site folder to put on PYTHONPATH / sys.path."""
    import subprocess
    import sys

    src = root / f"{name}-src"
    (src / package).mkdir(parents=True)
    eps = "\n".join(f'"{k}" = "{v}"' for k, v in entry_points.items())
    (src / "pyproject.toml").write_text(
        '[build-system]\nrequires = ["setuptools>=61"]\nbuild-backend = "setuptools.build_meta"\n\n'
        f'[project]\nname = "{name}"\nversion = "{version}"\n\n[project.entry-points."castex.plugins"]\n{eps}\n\n'
        f'[tool.setuptools]\npy-modules = []\npackages = ["{package}"]\n')
    (src / package / "__init__.py").write_text(source)
    site = root / f"{name}-site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-index", "--no-deps",
                           "--no-build-isolation", "--target", str(site), str(src)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return site


# --- a multi-material asset (issue #16) ---------------------------------------------
SPOT3_COLOURS = ((220, 40, 30), (40, 200, 60), (30, 60, 220))  # sRGB base colour of each material


def make_spot3_glb(spot_obj: Path, path: Path) -> dict:
    """Spot split into 3 face groups by the x of each face's centroid (thirds of the
    x-range), one glTF primitive and material each, written by trimesh (an independent
    writer). Each material ``spot3_m<k>`` has a constant base-colour texture
    (:data:`SPOT3_COLOURS`, 16×16) and its own UV islands: spot's UVs of that group
    mapped affinely onto [0.05, 0.95]² (an affine map keeps spot's islands from
    overlapping). → {"path", "groups" ``[F]`` (group of each face in spot.obj's order),
    "centroids" ``[F, 3]``, "uvs" [per group ``[F_k, 3, 2]`` corner UVs as written],
    "names"}.
    """
    import numpy as np
    import trimesh
    from PIL import Image

    spot = trimesh.load(str(spot_obj), process=False, force="mesh")
    v, f = np.asarray(spot.vertices), np.asarray(spot.faces)
    uv = np.asarray(spot.visual.uv)
    centroids = v[f].mean(axis=1)
    x = centroids[:, 0]
    cuts = np.quantile(x, [1 / 3, 2 / 3])
    groups = np.digitize(x, cuts)
    scene = trimesh.Scene()
    corner_uvs, names = [], []
    for k in range(3):
        faces_k = f[groups == k]
        used, local = np.unique(faces_k, return_inverse=True)
        uv_k = uv[used]
        lo, hi = uv_k.min(axis=0), uv_k.max(axis=0)
        uv_k = 0.05 + 0.9 * (uv_k - lo) / (hi - lo)
        image = Image.fromarray(np.full((16, 16, 3), SPOT3_COLOURS[k], np.uint8))
        name = f"spot3_m{k}"
        material = trimesh.visual.material.PBRMaterial(name=name, baseColorTexture=image, metallicFactor=0.0,
                                                       roughnessFactor=1.0)
        part = trimesh.Trimesh(v[used], local.reshape(-1, 3), process=False,
                               visual=trimesh.visual.TextureVisuals(uv=uv_k, material=material))
        scene.add_geometry(part, geom_name=f"part{k}", node_name=f"part{k}")
        corner_uvs.append(uv_k[local.reshape(-1, 3)])
        names.append(name)
    path.write_bytes(scene.export(file_type="glb"))
    return {"path": path, "groups": groups, "centroids": centroids, "uvs": corner_uvs, "names": names}


@pytest.fixture(scope="session")
def spot3_glb(tmp_path_factory, spot_obj: Path) -> dict:
    """The 3-material Spot GLB (:func:`make_spot3_glb`)."""
    return make_spot3_glb(spot_obj, tmp_path_factory.mktemp("spot3") / "spot3.glb")


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory):
    """ONE real ``prefect server start`` (free localhost port, stopped by PID) for the whole session."""
    from prefect_helpers import PrefectServer

    root = tmp_path_factory.mktemp("prefect-server")
    srv = PrefectServer(root / "home", root)
    yield srv
    srv.stop()
