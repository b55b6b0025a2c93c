"""A library over several workers: GPU pinning, a real Dask cluster by address, resident models.

Known answers: the environment each worker process reports (exactly one
``CUDA_VISIBLE_DEVICES`` value per worker), bit-identical maps between the
thread runner and a real scheduler + 2 worker processes (same seeds,
deterministic CPU math), and the worker names Dask itself reports.
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import threading
import time
from contextlib import closing
from pathlib import Path

import pytest
import torch

from cli_helpers import cli_env, run_cli
from prefect_helpers import MINI, SERVICES_OFF, free_port, seed_home, seeded, start, stop


def test_worker_envs_one_gpu_each_unless_asked():
    from castex_flows.library import worker_envs

    assert worker_envs(["0", "1"]) == [{"CUDA_VISIBLE_DEVICES": "0"}, {"CUDA_VISIBLE_DEVICES": "1"}]
    # more workers than GPUs only when asked (concurrency), round robin
    assert [e["CUDA_VISIBLE_DEVICES"] for e in worker_envs(["0", "1"], concurrency=4)] == ["0", "1", "0", "1"]
    assert worker_envs([], concurrency=3) == [{}, {}, {}]  # CPU: plain workers, same code path


def test_visible_gpus_follows_cuda_visible_devices(monkeypatch):
    from castex_flows.library import visible_gpus

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "3,GPU-8d1e,5")
    assert visible_gpus() == ["3", "GPU-8d1e", "5"]
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    assert visible_gpus() == []


def test_four_fake_gpus_give_four_worker_processes_each_seeing_one():
    """A real local cluster from four fake GPU ids: every worker process reports its own single id."""
    from distributed import Client

    from castex_flows.library import local_cluster

    # each Nanny writes distributed's pre-spawn-environ (OMP/MKL/OPENBLAS_NUM_THREADS=1, PYTHONHASHSEED) into THIS
    # process's os.environ before it spawns (distributed/nanny.py): restored after, else every later castex run of
    # this pytest process differs from its fork server's startup variables and becomes a real exec (≈ 6.5 CPU-s)
    saved = dict(os.environ)
    try:
        with local_cluster(devices=["0", "1", "2", "3"]) as cluster, Client(cluster) as client:
            client.wait_for_workers(4, timeout=180)
            seen = client.run(lambda dask_worker: (os.environ.get("CUDA_VISIBLE_DEVICES"), os.getpid(),
                                                   os.environ.get("MALLOC_TRIM_THRESHOLD_"),
                                                   "profile" in dask_worker.periodic_callbacks))
            info = client.scheduler_info()["workers"]
    finally:
        os.environ.clear()
        os.environ.update(saved)
    assert sorted(v[0] for v in seen.values()) == ["0", "1", "2", "3"]
    # spawned without distributed's MALLOC_TRIM_THRESHOLD_ (flows/library.py: it only serves a memory limit)
    assert [v[2] for v in seen.values()] == [os.environ.get("MALLOC_TRIM_THRESHOLD_")] * 4
    assert not any(v[3] for v in seen.values()), "no profiler sampling a worker's stack every 10 ms"
    assert len({v[1] for v in seen.values()}) == 4, "each worker is its own process"
    assert all(w["nthreads"] == 1 for w in info.values()), "one asset at a time per GPU"


def test_resident_models_load_once_and_evict_least_recently_used():
    from castex.guidance.resident import ResidentModels, tensor_bytes

    made = []

    def loader(tag):
        def load():
            made.append(tag)
            return torch.nn.Linear(256, 256)  # 257 * 256 * 4 bytes = 263168
        return load

    size = tensor_bytes(torch.nn.Linear(256, 256))
    assert size == 257 * 256 * 4
    cache = ResidentModels(budget_bytes=lambda device: 2 * size)
    a = cache.get("a", "cpu", loader("a"))
    assert not a.resident and cache.get("a", "cpu", loader("a")).model is a.model
    cache.get("b", "cpu", loader("b"))
    cache.get("a", "cpu", loader("a"))  # a is now the most recently used
    cache.get("c", "cpu", loader("c"))  # over budget: b goes
    assert made == ["a", "b", "c"] and cache.keys() == ["a", "c"]

    # several threads asking for the same model at once load it once
    slow_made = []

    def slow():
        time.sleep(0.2)
        slow_made.append(1)
        return torch.nn.Linear(2, 2)

    threads = [threading.Thread(target=cache.get, args=("slow", "cpu", slow)) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert slow_made == [1]


def _library(out: Path, manifest: Path, *extra: str, env: dict | None = None) -> subprocess.CompletedProcess:
    # no qa stage: its flags are not what these runs compare (the maps, the workers, the load seconds); it was
    # 2-6 s (wall, loaded 2-core box) of each of the test's 8 asset runs
    args = [a for v in [*MINI, "qa.enabled=false"] for a in ("--set", v)]
    return run_cli(["batch", str(manifest), "-o", str(out), "--preset", "smoke", *args, *extra], timeout=1500,
                   env=env or cli_env())


PROMPTS = ["a cow", "a red cow", "a wooden cow", "a gold cow"]


@pytest.mark.slow
def test_dask_address_with_a_real_scheduler_and_two_workers(spot_obj, tiny_cache, tmp_path):
    """4 assets over `dask scheduler` + 2 `dask worker` processes: same maps as threads, workers named,
    the second asset on a worker gets the guidance models resident (load ≤ 5 % of the first's), and the dask
    run's embedded server kept the library's and every asset's flow run in the one Prefect home's database."""
    manifest = tmp_path / "four.csv"
    manifest.write_text("id,mesh,prompt,overrides\n" + "".join(
        f"a{i},{spot_obj},{p},seed={i}\n" for i, p in enumerate(PROMPTS)))
    pythonpath = os.environ.get("PYTHONPATH", "")
    # the reference (threads) run first, before any Dask process exists: it fills the castex cache (the
    # prefiltered light, prompt embeddings) once in one process, where two workers starting together both
    # missed it and built it at once (the old order: the reference read what the dask run had written). It
    # reports to this process's CLI server (tests/cli_helpers.py): the embedded server is the dask run's
    # point, not the reference's, and a second one cost ≈ 8 CPU-s more
    reference = _library(tmp_path / "threads", manifest, "--concurrency", "2",
                         env={**cli_env(), "CASTEX_CACHE": str(tiny_cache), "PYTHONPATH": pythonpath})
    assert reference.returncode == 0, reference.stdout + reference.stderr
    # the dask run: embedded mode, its one Prefect home a folder of its own that starts with the migrated empty
    # database every test server starts from (prefect_helpers.seed_home; the CLI server above made it if no
    # earlier server had): a fresh home's migrations and block registration were ≈ 11 of its embedded server's
    # ≈ 26 CPU-s (25.8 -> 14.7, measured on a loaded 2-core box), and a new database is test_flows' smoke run's
    # point, not this one's. Its loop services are off as on every test server (prefect_helpers.SERVICES_OFF):
    # no check here reads what they do
    home = seed_home(tmp_path / "prefect-home")
    env = {**cli_env(embedded=True), "PREFECT_HOME": str(home), **seeded(home), **SERVICES_OFF,
           "CASTEX_CACHE": str(tiny_cache), "PYTHONPATH": pythonpath}
    # the workers' Dask config as docs/prefect.md advises a cluster without Dask's memory limit: the nanny
    # spawns no worker with MALLOC_TRIM_THRESHOLD_ (it made every tensor above 128 KiB a fresh page-faulted
    # mmap: ~17 of each worker's ~53 CPU-s were kernel time), as castex's own local cluster does; and, as it
    # does too, no worker profiler and a 1 s event-loop tick (they feed only a dashboard, off here)
    (tmp_path / "dask-config").mkdir()
    (tmp_path / "dask-config" / "castex-test.yaml").write_text(
        "distributed:\n  nanny:\n    pre-spawn-environ:\n      MALLOC_TRIM_THRESHOLD_: null\n"
        "  worker:\n    profile:\n      enabled: false\n  admin:\n    tick:\n      interval: 1s\n")
    dask_env = {**env, "DASK_CONFIG": str(tmp_path / "dask-config")}
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [start([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                    str(port), "--no-dashboard"], dask_env, tmp_path / "scheduler.log")]
    try:
        for name in ("w1", "w2"):
            procs.append(start([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                "--name", name, "--no-dashboard", "--memory-limit", "0"], dask_env,
                               tmp_path / f"{name}.log"))
        from distributed import Client

        with Client(address, timeout=120) as client:
            client.wait_for_workers(2, timeout=180)
            # the config above reached the worker processes (what a user's cluster would check)
            trim = client.run(lambda dask_worker: (os.environ.get("MALLOC_TRIM_THRESHOLD_"),
                                                   "profile" in dask_worker.periodic_callbacks))
        assert list(trim.values()) == [(env.get("MALLOC_TRIM_THRESHOLD_"), False)] * 2, trim
        proc = _library(tmp_path / "dask", manifest, "--runner", "dask", "--dask-address", address, env=env)
    finally:
        for p in reversed(procs):
            stop(p)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "INFO" not in proc.stderr, f"Dask/Prefect INFO lines on the terminal:\n{proc.stderr[-2000:]}"
    # embedded mode (the dask run): the one Prefect home (PREFECT_HOME) holds its runs, the library's and each
    # asset's (reported from the workers), and no run folder has a database of its own
    with closing(sqlite3.connect(home / "prefect.db")) as db:
        names = {name for (name,) in db.execute("SELECT name FROM flow_run")}
    assert {f"a{i} · {p}" for i, p in enumerate(PROMPTS)} <= names and any(n.startswith("four · ") for n in names), names
    assert not list((tmp_path / "threads").rglob("prefect.db")) and not list((tmp_path / "dask").rglob("prefect.db"))

    by_worker: dict[str, list[tuple[float, float]]] = {}
    for i in range(4):
        a = torch.load(tmp_path / "threads" / f"a{i}" / "stage_2" / "maps.pt")
        b = torch.load(tmp_path / "dask" / f"a{i}" / "stage_2" / "maps.pt")
        assert a.keys() == b.keys()
        for name in a:
            # bit-identical, as assert_close(rtol=0, atol=0) checks it, without its first call's import of
            # torch.distributed.tensor and sympy (≈ 1.6 CPU-s in a pytest process that has not called it yet)
            assert (a[name].dtype, a[name].shape) == (b[name].dtype, b[name].shape) and torch.equal(a[name], b[name]), name
        stages = json.loads((tmp_path / "dask" / f"a{i}" / "manifest.json").read_text())["stages"]
        workers = {s["worker"] for s in stages.values()}
        assert len(workers) == 1, workers
        worker = workers.pop()
        assert worker.startswith(("dask:w1@", "dask:w2@")), worker
        finished = (tmp_path / "dask" / f"a{i}" / "stage_1" / "stage_1.json").stat().st_mtime
        by_worker.setdefault(worker.split("@")[0], []).append((finished, stages["stage_1"]["guidance_load_seconds"]))
    assert set(by_worker) == {"dask:w1", "dask:w2"}, by_worker
    loads = {w: [s for _, s in sorted(v)] for w, v in by_worker.items()}
    print("guidance load seconds per worker, in run order:", loads)
    for seconds in loads.values():
        for later in seconds[1:]:
            # a resident hit costs only its key (a stat of the model files): 0.4–4 ms measured; the bar is
            # 5 % of the first load, or 10 ms when the first load of these tiny models was itself that fast
            assert later <= max(0.05 * seconds[0], 0.010), loads
