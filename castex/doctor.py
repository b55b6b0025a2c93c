"""``castex doctor``: can this machine run the chosen preset overnight?

Each check is a small function ``check_x(ctx) -> list[Line]``; :data:`CHECKS`
lists them in the order they print, and :data:`EVAL_CHECKS` runs only with
``--eval``. Add a check by writing a function and appending it. A check never
raises for a broken machine: it says ``fail`` with a hint. Everything here is
local and quick (no network, no model loading): the whole run stays under 5 s.
"""

from __future__ import annotations

import glob
import importlib.util
import os
import platform
import shutil
import struct
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Literal

from .config import CastexConfig, heavy_guidance
from .data import TINY_MODEL_IDS
from .errors import CastexError
from . import plugins
from .eval import EVAL_INSTALL, missing_eval_packages
from .eval.blender import find_blender_python

Verdict = Literal["ok", "warn", "fail"]
GiB = 1024 ** 3

# GPU memory the paper reports for XL+L (DESIGN §4, A100 80GB) by texture size; other cascades: not measured.
PAPER_VRAM_GB = {("DeepFloyd/IF-I-XL-v1.0", "DeepFloyd/IF-II-L-v1.0"): {1024: 10.5, 2048: 10.8, 4096: 12.0}}
CPU_GUIDANCE = ("tiny", "reference")  # no weights to download (castex.api.CPU_GUIDANCE)
MAP_CHANNELS = 8  # one set of maps: kd 3 + roughness 1 + metallic 1 + normal 3


@dataclass(frozen=True)
class Line:
    """One row of the doctor's table."""

    check: str
    verdict: Verdict
    detail: str
    hint: str = ""


@dataclass(frozen=True)
class Context:
    """What the checks look at: the resolved config and the output folder."""

    cfg: CastexConfig
    out: Path
    materials: int = 1  # texture sets per asset (one per material slot unless unwrap.merge_materials)


Check = Callable[[Context], list[Line]]


# --------------------------------------------------------------------------- estimates

def texture_sets(cfg: CastexConfig, materials: int = 1) -> int:
    """Texture sets an asset with ``materials`` material slots trains: one per slot, 1 when merged."""
    return 1 if cfg.unwrap.merge_materials else max(int(materials), 1)


def estimate_run_bytes(cfg: CastexConfig, materials: int = 1) -> int:
    """Upper estimate of one asset's run folder, from the config (texture size, stages, checkpoints kept)
    and the asset's material count (each material trains and exports its own ``size²`` set).

    Per enabled stage: ``CHECKPOINT_KEEP`` checkpoints, each the maps plus Adam's two
    moments of the trained maps, and the stage's ``maps.pt`` — all fp32, ``size²``
    texels. Export: 8-bit PNGs (albedo 3, roughness 1, metallic 1, normal 3, ORM 3
    bytes per texel) counted twice (files + embedded in asset.glb, and the OBJ's
    references), uncompressed as the worst case; previews and the Prefect state are a
    few MB (measured on a smoke run, see the README's cost table).
    """
    from .optimize import CHECKPOINT_KEEP  # lazy: imports torch; `castex doctor` loads before any check and reports a broken torch itself

    texels = cfg.texture.size ** 2 * texture_sets(cfg, materials)
    channels = {"kd": 3, "roughness": 1, "metallic": 1, "normal": 3}
    total = 0
    for name in ("stage_1", "stage_2"):
        stage = getattr(cfg, name)
        if not stage.enabled:
            continue
        trained = sum(channels[m] for m in stage.train_maps)
        total += CHECKPOINT_KEEP * (MAP_CHANNELS + 2 * trained) * 4 * texels  # checkpoints
        total += MAP_CHANNELS * 4 * texels  # maps.pt
    bits = 2 if cfg.export.bit_depth == 16 else 1
    total += 2 * (3 + (1 + 1 + 3 + 3) * bits) * texels  # PNGs + the GLB's embedded copies
    if cfg.export.exr:
        total += 2 * 11 * texels  # half-float EXR maps
    return total + 64 * 1024 ** 2  # previews, meshes, prompt embeddings, Prefect's SQLite state


# --------------------------------------------------------------------------- checks

def check_python(ctx: Context) -> list[Line]:
    v = sys.version_info
    ok = v >= (3, 10)
    return [Line("python", "ok" if ok else "fail", f"{platform.python_version()} ({sys.executable})",
                 "" if ok else "castex needs Python >= 3.10")]


def check_torch(ctx: Context) -> list[Line]:
    import torch

    build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "CPU-only build"
    return [Line("torch", "ok", f"{torch.__version__} ({build})")]


def _needs_gpu(cfg: CastexConfig) -> bool:
    return bool(heavy_guidance(cfg)) or str(cfg.render.device).startswith("cuda")


def _vram_need_gb(cfg: CastexConfig, materials: int = 1) -> float | None:
    models = (cfg.stage_1.guidance.model_id, cfg.stage_2.guidance.model_id if cfg.stage_2.enabled else None)
    table = PAPER_VRAM_GB.get(models)  # type: ignore[arg-type]
    if not table:
        return None
    # M sets of S² texels are one strip of M·S² texels: the paper's entry nearest to that many texels
    side = cfg.texture.size * texture_sets(cfg, materials) ** 0.5
    return table[min(table, key=lambda s: abs(s - side))]


def check_cuda(ctx: Context) -> list[Line]:
    import torch

    if not torch.cuda.is_available():
        if _needs_gpu(ctx.cfg):
            return [Line("cuda", "fail", "no CUDA device",
                         f"preset {ctx.cfg.preset!r} needs an NVIDIA GPU: install a CUDA build of torch (README, "
                         "'Torch and GPUs'), or use --preset smoke; --device cpu runs it on the CPU (days per asset)")]
        return [Line("cuda", "warn", "no CUDA device", f"preset {ctx.cfg.preset!r} runs on the CPU")]
    need = _vram_need_gb(ctx.cfg, ctx.materials)
    lines = []
    for i in range(torch.cuda.device_count()):
        free, total = torch.cuda.mem_get_info(i)
        detail = f"cuda:{i} {torch.cuda.get_device_name(i)}: {free / GiB:.1f} GiB free of {total / GiB:.1f} GiB"
        if need is not None and free / GiB < need:
            lines.append(Line("cuda", "warn", detail, f"the paper measured {need} GB for this cascade at "
                                                      f"{_sets_text(ctx)}; free memory or set guidance.cpu_offload"))
        else:
            lines.append(Line("cuda", "ok", detail + (f" (paper: {need} GB needed)" if need else "")))
    return lines


def _sets_text(ctx: Context) -> str:
    sets = texture_sets(ctx.cfg, ctx.materials)
    return f"{ctx.cfg.texture.size}²" + (f" × {sets} texture sets" if sets > 1 else "")


def check_rasterizer(ctx: Context) -> list[Line]:
    import torch

    from .render.rasterizer import _plugin_available, select_backend  # lazy: imports torch; `castex doctor` loads before any check and reports a broken torch itself

    device = ctx.cfg.render.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        chosen = select_backend(ctx.cfg.render.rasterizer, device, _plugin_available)
    except CastexError as exc:
        return [Line("rasterizer", "fail", exc.what, exc.hint or "")]
    if chosen == "torch" and ctx.cfg.render.rasterizer == "auto":
        return [Line("rasterizer", "warn", f"{chosen} on {device} (the slow reference)",
                     "pip install embreex (CPU) or castex's cuda extra for nvdiffrast (CUDA): pip install -e '.[cuda]'")]
    return [Line("rasterizer", "ok", f"{chosen} on {device}")]


def hub_cache_dir() -> Path:
    """The Hugging Face hub cache as the environment names it now: HF_HUB_CACHE, else HF_HOME/hub, else the default."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]).expanduser() / "hub"
    from huggingface_hub import constants

    return Path(constants.HF_HUB_CACHE)


def unreadable_weights(folder: Path) -> list[str]:
    """Weight files under ``folder`` that cannot be read or whose safetensors header does not match their size.

    Reads each ``*.safetensors`` header (8-byte length + JSON) only: a truncated
    download shows as a file shorter than its header says. No tensor is loaded.
    """
    import json

    bad = []
    for path in sorted(folder.rglob("*.safetensors")):
        try:
            with open(path, "rb") as fh:
                (n,) = struct.unpack("<Q", fh.read(8))
                header = json.loads(fh.read(n))
            end = max((t["data_offsets"][1] for k, t in header.items() if k != "__metadata__"), default=0)
            if os.path.getsize(path) < 8 + n + end:
                bad.append(f"{path.relative_to(folder)} (truncated)")
        except (OSError, ValueError, KeyError, TypeError, struct.error) as exc:
            bad.append(f"{path.relative_to(folder)} ({type(exc).__name__})")
    return bad


def _weights_line(label: str, model_id: str, model_path: str | None, components: tuple[str, ...],
                  setting: str) -> Line:
    from .guidance.deepfloyd import cached_model_dir, missing_parts  # lazy: imports torch; `castex doctor` loads before any check and reports a broken torch itself

    hint = (f"accept the licence at https://huggingface.co/{model_id}, `hf auth login`, then "
            f"`hf download {model_id}`; or --set {setting}=DIR")
    if model_path:
        folder = Path(model_path).expanduser()
        missing = missing_parts(folder, components) if folder.is_dir() else ["the folder"]
        if missing:
            return Line(label, "fail", f"{model_path} lacks {', '.join(missing)}", hint)
    else:
        cache = hub_cache_dir()
        try:
            found = cached_model_dir(model_id, components, cache_dir=cache)
        except CastexError as exc:
            return Line(label, "fail", exc.what, exc.hint or hint)
        if found is None:
            return Line(label, "fail", f"{model_id} ({'/'.join(components)}) is not in the Hugging Face cache {cache}",
                        hint)
        folder = found
    bad = unreadable_weights(folder)
    if bad:
        return Line(label, "fail", f"{model_id}: unreadable weights in {folder}: {', '.join(bad)}",
                    "delete the files and download them again")
    return Line(label, "ok", f"{model_id} in {folder}")


def check_weights(ctx: Context) -> list[Line]:
    """Each enabled stage's guidance weights, and the text encoder that encode_prompt uses."""
    from .guidance.deepfloyd import STAGE_COMPONENTS, TEXT_COMPONENTS  # lazy: imports torch; `castex doctor` loads before any check and reports a broken torch itself
    from .stages.encode_prompt import text_encoder_source  # lazy: imports torch; `castex doctor` loads before any check and reports a broken torch itself

    lines = []
    cfg = ctx.cfg
    for n, name in ((1, "stage_1"), (2, "stage_2")):
        stage = getattr(cfg, name)
        if not stage.enabled:
            continue
        g = stage.guidance
        label = f"weights {name}"
        if g.name in CPU_GUIDANCE or g.model_id in TINY_MODEL_IDS:
            lines.append(Line(label, "ok", f"{g.name}: no weights to download (built or computed locally)"))
        elif g.name == "deepfloyd-if":
            lines.append(_weights_line(label, g.model_id, g.model_path, STAGE_COMPONENTS[n],
                                       f"{name}.guidance.model_path"))
        else:  # a third-party guidance plugin finds its own weights
            lines.append(Line(label, "warn", f"plugin {g.name!r}: castex doctor cannot tell where its weights are"))
    text = cfg.stage_1.guidance if cfg.stage_1.enabled else cfg.stage_2.guidance
    if text.name == "deepfloyd-if" and text.text_encoder_id not in TINY_MODEL_IDS:
        encoder_id, encoder_path = text_encoder_source(text)
        lines.append(_weights_line("weights text encoder", encoder_id, encoder_path, TEXT_COMPONENTS,
                                   "stage_1.guidance.model_path"))
    return lines


def check_licences(ctx: Context) -> list[Line]:
    """The licence each guidance plugin declares (``PluginInfo.license``, when the registry has it)."""
    infos = {info.name: info for info in plugins.all_plugins() if info.kind == "guidance"}
    lines = []
    seen = set()
    for name in ("stage_1", "stage_2"):
        stage = getattr(ctx.cfg, name)
        g = stage.guidance.name
        if not stage.enabled or g in seen:
            continue
        seen.add(g)
        info = infos.get(g)
        licence = getattr(info, "license", None)
        if licence:
            lines.append(Line(f"licence {g}", "ok", str(licence)))
    return lines


def _existing_parent(path: Path) -> Path:
    path = path.resolve()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_disk(ctx: Context) -> list[Line]:
    need = estimate_run_bytes(ctx.cfg, ctx.materials)
    where = _existing_parent(ctx.out)
    free = shutil.disk_usage(where).free
    detail = f"{free / GiB:.1f} GiB free at {where}; one asset ({_sets_text(ctx)}) needs about {need / GiB:.2f} GiB"
    if free < need:
        return [Line("disk", "fail", detail, "free space or choose another -o folder")]
    if free < 10 * need:
        return [Line("disk", "warn", detail + f" (room for {free // need} assets)",
                     "a library run needs this per asset")]
    return [Line("disk", "ok", detail)]


def find_libllvm19() -> str | None:
    """Debian libllvm19's libLLVM shared library (what Mitsuba's LLVM variant needs), or None."""
    try:
        files = subprocess.run(["dpkg", "-L", "libllvm19"], capture_output=True, text=True, check=False,
                               timeout=10).stdout.split()
    except (OSError, subprocess.SubprocessError):
        files = []
    cands = [f for f in files if "libLLVM" in os.path.basename(f) and ".so" in f]
    cands += glob.glob("/usr/lib/*/libLLVM-19.so*") + glob.glob("/usr/lib/llvm-19/lib/libLLVM*.so*")
    cands = [c for c in cands if os.path.isfile(c)]
    return sorted(cands, key=len)[0] if cands else None


def check_mitsuba(ctx: Context) -> list[Line]:
    if importlib.util.find_spec("mitsuba") is None:
        return [Line("mitsuba", "warn", "not installed (only the renderer cross-check tests use it)",
                     "pip install -e '.[test]'")]
    lib = find_libllvm19()
    if lib is None:
        return [Line("mitsuba", "fail", "installed, but libLLVM 19 (Debian libllvm19) is missing for llvm_ad_rgb",
                     "apt-get install libllvm19 (scripts/setup.sh does it)")]
    return [Line("mitsuba", "ok", f"llvm_ad_rgb with {lib}")]


def check_eval_packages(ctx: Context) -> list[Line]:
    """FID/KID's Python packages for the configured feature extractor (found, not imported)."""
    missing = missing_eval_packages(ctx.cfg.eval.feature_extractor)
    if missing:
        return [Line("eval packages", "fail", f"missing: {', '.join(m.replace('_', '-') for m in missing)}", EVAL_INSTALL)]
    return [Line("eval packages", "ok", f"torchmetrics, torch-fidelity ({ctx.cfg.eval.feature_extractor} features)")]


def check_blender(ctx: Context) -> list[Line]:
    try:
        python, version = find_blender_python(ctx.cfg.eval.blender_python)
    except CastexError as exc:
        return [Line("blender", "fail", exc.what, exc.hint or "")]
    return [Line("blender", "ok", f"bpy {version} via {python}")]


def check_prefect(ctx: Context) -> list[Line]:
    """Where runs go: the user's Prefect server / Cloud, or castex's embedded server (castex_flows.env decides;
    reading the settings imports no Prefect)."""
    import importlib

    mode = importlib.import_module("castex_flows.env").prefect_mode()  # lazy: flows load only where Prefect is checked
    if mode["mode"] == "embedded":
        return [Line("prefect", "ok", f"embedded server, home {mode['home']}",
                     "runs stay on this machine; set PREFECT_API_URL (or a profile) to use your Prefect server")]
    return [Line("prefect", "ok", f"{mode['mode']} {mode['api_url']} ({mode['source']})")]


CHECKS: list[Check] = [check_python, check_torch, check_cuda, check_rasterizer, check_weights, check_licences,
                       check_disk, check_prefect]
EVAL_CHECKS: list[Check] = [check_eval_packages, check_mitsuba, check_blender]


def run_checks(cfg: CastexConfig, out: Path, *, evaluation: bool = False, materials: int = 1) -> list[Line]:
    """Every check's lines, in order; a check that crashes is itself a failed line.
    ``materials``: material slots of the assets (each trains its own texture set)."""
    ctx = Context(cfg, Path(out), materials)
    lines: list[Line] = []
    for check in CHECKS + (EVAL_CHECKS if evaluation else []):
        try:
            lines += check(ctx)
        except Exception as exc:  # a doctor must report, not crash
            name = check.__name__.removeprefix("check_")
            lines.append(Line(name, "fail", f"the check crashed: {type(exc).__name__}: {exc}",
                              "please report this as a castex bug"))
    return lines


def format_table(lines: list[Line]) -> str:
    """A plain-text table: check, verdict, detail, hint."""
    rows = [("check", "verdict", "detail", "hint")] + [(ln.check, ln.verdict, ln.detail, ln.hint) for ln in lines]
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    return "\n".join(f"{r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]:<{widths[2]}}  {r[3]}".rstrip() for r in rows)


def as_json(lines: list[Line], cfg: CastexConfig, out: Path) -> dict:
    return {"preset": cfg.preset, "out": str(out), "ok": not any(ln.verdict == "fail" for ln in lines),
            "checks": [asdict(ln) for ln in lines]}


__all__ = ["Line", "Context", "CHECKS", "EVAL_CHECKS", "run_checks", "format_table", "as_json",
           "estimate_run_bytes", "texture_sets", "hub_cache_dir", "unreadable_weights", "find_libllvm19"]
