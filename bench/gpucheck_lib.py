"""Shared pieces of the bench/gpu_check_<name>.py sections (bench/gpu_check.sh runs them).

A section is a script that takes ``--cpu-dry-run`` (tiny shapes on CPU, same code
path) and prints one markdown section (``## title`` + lines) to stdout. Everything
it measures goes through here: the spot mesh, the renderer, the guidance models
with the published IF shapes (random weights, castex.guidance.random_if), random
prompt embeddings, a timed SDS step split into its parts, and peak memory.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))
SPOT = REPO / "examples" / "spot" / "spot.obj"
ENVMAP = REPO / "castex" / "data" / "envmaps" / "mud_road_puresky_1k.hdr"

# Paper Table 1 (A100 80GB, 1024² maps): seconds per object, and VRAM of XL+L.
PAPER_SECONDS = {"M": 38.0, "XL": 174.0, "M+L": 628.0, "XL+L": 710.0}
PAPER_VRAM_GB = {1024: 10.5, 2048: 10.8, 4096: 12.0}
STAGE_1_STEPS, STAGE_2_STEPS = 500, 1000


def parse_args(description: str) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--cpu-dry-run", action="store_true", help="tiny shapes on CPU (CI): same code, small numbers")
    args = ap.parse_args()
    args.dry = bool(args.cpu_dry_run)
    return args


def work_dir() -> Path:
    """The scratch folder gpu_check.sh shares between sections (a private temp folder otherwise)."""
    path = os.environ.get("GPU_CHECK_WORK")
    folder = Path(path) if path else Path(tempfile.mkdtemp(prefix="castex-gpu-check-"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def section(title: str, lines: list[str]) -> None:
    """Print one markdown section."""
    print(f"\n## {title}\n")
    print("\n".join(lines))
    sys.stdout.flush()


class Section:
    """A markdown section printed as it is built, so a section killed by its time limit
    still leaves the rows it finished in the results file."""

    def __init__(self, title: str):
        print(f"\n## {title}\n", flush=True)

    def add(self, *lines: str) -> None:
        print("\n".join(lines), flush=True)


_T0 = time.perf_counter()


def log(message: str) -> None:
    """Progress on stderr (gpu_check.sh shows its tail when a section fails or times out)."""
    print(f"[{Path(sys.argv[0]).stem} +{time.perf_counter() - _T0:.1f}s] {message}", file=sys.stderr, flush=True)


def device(dry: bool):
    """CUDA for the real check (refuses to run without it), CPU for a dry run."""
    import torch

    if dry:
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise SystemExit("error: no CUDA device visible; run with --cpu-dry-run on a CPU machine")
    return torch.device("cuda")


def sync(dev) -> None:
    import torch

    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def spot_mesh(texture_size: int = 1024):
    """spot through castex's own load → preprocess → unwrap(keep) stages."""
    from castex.config import MeshConfig, UnwrapConfig
    from castex.mesh import MeshData
    from castex.stages import load, preprocess, unwrap

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        path = load.run(SPOT, out)["mesh"]
        path = preprocess.run(Path(path), MeshConfig(), out)["mesh"]
        path = unwrap.run(Path(path), UnwrapConfig(mode="keep"), texture_size, out)["mesh"]
        return MeshData.load(path)


def rasterizer_for(dev) -> str:
    """nvdiffrast on CUDA when the raster section built it in this check, else Embree (never a JIT
    build inside a timed section); ``auto`` (Embree) on CPU."""
    if dev.type != "cuda":
        return "auto"
    return "nvdiffrast" if (work_dir() / "nvdiffrast_ok").is_file() else "embree"


def renderer(mesh, dev, rasterizer: str | None = None, supersample: int | None = None):
    from castex.config import RenderConfig

    rasterizer = rasterizer or rasterizer_for(dev)
    from castex.render import Renderer
    from castex.render.light import EnvLight

    kw = {"supersample": supersample} if supersample else {}
    cfg = RenderConfig(device=str(dev), envmap=str(ENVMAP), rasterizer=rasterizer, **kw)
    light = EnvLight.from_file(ENVMAP, scale=cfg.envmap_scale, device=dev)
    return Renderer(mesh, light, cfg, dev), cfg


def guidance_model(name: str, dev, dtype=None, **kwargs):
    """``name``: IF-I-M, IF-I-XL, IF-II-L (random weights, published shapes) or tiny-I / tiny-II."""
    import torch

    from castex.config import GuidanceConfig
    from castex.guidance.deepfloyd import DeepFloydGuidance, resolve_dtype

    stage = 2 if "II" in name else 1
    gcfg = GuidanceConfig(name="deepfloyd-if", model_id=f"random/{name}", cfg_scale=15.0 if stage == 1 else 10.0)
    if name.startswith("tiny"):
        return DeepFloydGuidance(gcfg, stage, dev, model_id=f"castex/{name.replace('tiny', 'tiny-if')}", **kwargs)
    from castex.guidance.random_if import random_if_stage_1, random_if_stage_2

    dtype = dtype or resolve_dtype("auto", dev)
    size = name.split("-")[-1]
    build = random_if_stage_1 if stage == 1 else random_if_stage_2
    with torch.no_grad():
        model = build(size, dev, dtype)
    return DeepFloydGuidance(gcfg, stage, dev, model=model, **kwargs)


def embeddings(dim: int, dev, seed: int = 0):
    import torch

    from castex.guidance.base import PromptEmbeddings

    g = torch.Generator().manual_seed(seed)
    cond = {n: torch.randn(77, dim, generator=g) for n in ("front", "side", "back", "top", "bottom")}
    return PromptEmbeddings("gpu check", "random", cond, torch.randn(77, dim, generator=g)).to(dev)


def unet_params_m(guidance) -> float:
    return sum(p.numel() for p in guidance.model.unet.parameters()) / 1e6


@dataclass
class StepTimes:
    """Seconds of one SDS step, by part (see :func:`sds_step`)."""

    render: float
    guidance: float
    backward: float
    optimizer: float

    @property
    def renderer(self) -> float:  # forward + backward through the renderer
        return self.render + self.backward

    @property
    def total(self) -> float:
        return self.render + self.guidance + self.backward + self.optimizer


def sds_step(renderer_, guidance, emb, maps, optimizer, views, resolution: int, frac: float, generator,
             condition_maps=None) -> StepTimes:
    """One optimization step as castex.optimize runs it, timed by part.

    render: one visibility pass + shading of the current maps (+ the frozen condition
    maps, stage II) and encoding; guidance: resize, noise, UNet on 2·B images (CFG),
    x̂0, loss; backward: through the renderer into the maps (a fused optimizer also
    updates the maps here); optimizer: ``step()`` + projection of the maps.
    """
    import torch

    from castex.render.encoding import to_guidance

    dev = renderer_.device
    sync(dev)
    t0 = time.perf_counter()
    gb = renderer_.rasterize(views.cameras, resolution)
    out = renderer_.render(maps, views.cameras, resolution, light_rotation_deg=views.light_rotation_deg,
                           background=views.background, gbuffer=gb)
    images = to_guidance(out.rgb)
    condition = None
    if condition_maps is not None:
        with torch.no_grad():
            cond = renderer_.render(condition_maps, views.cameras, resolution,
                                    light_rotation_deg=views.light_rotation_deg, background=views.background,
                                    gbuffer=gb)
            condition = to_guidance(cond.rgb)
    sync(dev)
    t1 = time.perf_counter()
    result = guidance(images, emb, views.cameras.azimuth_deg, views.cameras.elevation_deg, frac,
                      condition=condition, views=views, generator=generator)
    sync(dev)
    t2 = time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    result.loss.backward()
    sync(dev)
    t3 = time.perf_counter()
    optimizer.step()
    maps.project_()
    sync(dev)
    t4 = time.perf_counter()
    return StepTimes(t1 - t0, t2 - t1, t3 - t2, t4 - t3)


def trainable_maps(size: int, dev):
    from castex.textures import PBRMaps

    maps = PBRMaps.constant(size, device=dev)
    params = list(maps.tensors().values())
    for p in params:
        p.requires_grad_(True)
    return maps, params


def peak_memory_mib(dev) -> tuple[float, str]:
    """CUDA max allocated since the last reset, or this process's peak RSS on CPU."""
    import torch

    if dev.type == "cuda":
        return torch.cuda.max_memory_allocated(dev) / 2**20, "torch.cuda.max_memory_allocated"
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "peak RSS (process lifetime)"


def nvidia_smi_used_mib() -> float | None:
    """This process's GPU memory as nvidia-smi reports it (context + allocator cache), or None."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-compute-apps=pid,used_memory", "--format=csv,noheader,nounits"],
                             capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    for line in out.splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) == 2 and parts[0] == str(os.getpid()):
            try:
                return float(parts[1])
            except ValueError:
                return None
    return None


def fmt(x: float | None, digits: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def run_module(module: str, args: list[str], *, env: dict[str, str], cwd: str, dry: bool) -> subprocess.CompletedProcess:
    """``python -m MODULE ARGS`` → its exit code, stdout, stderr (text).

    A dry run forks it from this section's interpreter, which already imported torch, diffusers, transformers
    and castex (the fork server's and the section's own imports: in the e2e section's `castex texture` they were
    about 40 % of the CLI's samples, py-spy, 2-core box); the child becomes ``python -m MODULE`` (cwd first on
    sys.path, argv, the environment replaced, stdin empty, exit status as the interpreter maps SystemExit, atexit
    handlers run) as bench/gpucheck_forkserver.py's children do. Only while this process has a single thread (no
    intra-op pool: a child would inherit locks of threads it does not have) and has not imported Prefect (it reads
    its settings, PREFECT_API_URL among them, when imported: the child must do that in its own environment);
    otherwise, with GPU_CHECK_FORK_SERVER=0, and on a GPU run, a fresh interpreter, as a user runs it."""
    fork = (dry and os.environ.get("GPU_CHECK_FORK_SERVER", "1") != "0" and len(os.listdir("/proc/self/task")) == 1
            and "prefect" not in sys.modules)
    if not fork:
        return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, env=env, cwd=cwd,
                              check=False)
    tmp = tempfile.mkdtemp(prefix="gpucheck-run-")  # not a TemporaryDirectory: the child's exit would remove it
    try:
        out_path, err_path = Path(tmp, "stdout"), Path(tmp, "stderr")
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the child: never returns into the section
            code = 1
            try:
                import atexit
                import runpy
                import traceback
                import weakref

                for fin in list(weakref.finalize._registry):  # the section's objects: its own exit cleans them up
                    fin.atexit = False
                for fd, path, flags in ((0, os.devnull, os.O_RDONLY), (1, out_path, os.O_WRONLY | os.O_CREAT),
                                        (2, err_path, os.O_WRONLY | os.O_CREAT)):
                    new = os.open(path, flags, 0o600)
                    os.dup2(new, fd)
                    os.close(new)
                os.chdir(cwd)
                os.environ.clear()
                os.environ.update(env)
                sys.argv = [module, *args]
                sys.path[0] = cwd
                try:
                    runpy.run_module(module, run_name="__main__", alter_sys=True)
                    code = 0
                except SystemExit as exc:
                    if exc.code is None or isinstance(exc.code, int):
                        code = exc.code or 0
                    else:
                        print(exc.code, file=sys.stderr)
                except BaseException:  # noqa: BLE001 - as the interpreter: the traceback on stderr, status 1
                    traceback.print_exc()
                atexit._run_exitfuncs()
            finally:
                try:
                    sys.stdout.flush()
                    sys.stderr.flush()
                finally:
                    os._exit(code)
        _, status = os.waitpid(pid, 0)
        return subprocess.CompletedProcess([sys.executable, "-m", module, *args], os.waitstatus_to_exitcode(status),
                                           out_path.read_text(errors="replace"), err_path.read_text(errors="replace"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
