"""Guidance benchmark: seconds per SDS step and peak memory.

Cases (each in its own subprocess so peak memory is per case):

- ``tiny-I``:  the tiny stage-I model (castex/tiny-if-I), 8 views at 64², CFG → 16 through the UNet
- ``tiny-II``: the tiny stage-II model (castex/tiny-if-II), 8 views at 256² + condition, CFG → 16
- ``if-i-m``:  a randomly initialised UNet shaped like IF-I-M (model_channels 192 × (1,2,3,4),
  3 res blocks per level, simple cross-attention at 32/16/8, head dim 64, T5-XXL 4096-d text
  projection, 6 output channels; castex.guidance.random_if), 8 views at 64², CFG → 16 — the
  cost of a real stage-I step without the gated weights.

A step is one full guidance call (resize, noise, UNet with CFG, x̂0, loss) plus the
backward pass into the image tensor. Peak memory: ``torch.cuda.max_memory_allocated``
on CUDA, the process's peak RSS (``ru_maxrss``) on CPU.

Usage::

    python bench/guidance_bench.py                       # all cases, appends to bench/RESULTS.md
    python bench/guidance_bench.py --cases tiny-I --steps 20 --no-write
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchlib import commit, machine

REPO = Path(__file__).resolve().parents[1]
CASES = ("tiny-I", "tiny-II", "if-i-m")
VIEWS = 8


def _worker(case: str, steps: int, device_name: str, views: int = VIEWS) -> dict:
    import torch

    from castex.config import GuidanceConfig
    from castex.guidance.base import PromptEmbeddings
    from castex.guidance.deepfloyd import DeepFloydGuidance, resolve_device, resolve_dtype
    from castex.guidance.tiny import T5_DIM

    device = resolve_device(device_name)
    stage = 2 if case == "tiny-II" else 1
    gcfg = GuidanceConfig(name="tiny" if case.startswith("tiny") else "deepfloyd-if", cfg_scale=15.0 if stage == 1 else 10.0,
                          model_id={"tiny-I": "castex/tiny-if-I", "tiny-II": "castex/tiny-if-II"}.get(case, "random/IF-I-M"))
    t0 = time.perf_counter()
    if case == "if-i-m":
        from castex.guidance.random_if import random_if_stage_1

        model = random_if_stage_1("M", device, resolve_dtype("auto", device))
        guidance = DeepFloydGuidance(gcfg, 1, device, model=model)
        dim = 4096
    else:
        guidance = DeepFloydGuidance(gcfg, stage, device, model_id=gcfg.model_id)
        dim = T5_DIM
    load_s = time.perf_counter() - t0
    params = sum(p.numel() for p in guidance.model.unet.parameters())
    g = torch.Generator().manual_seed(0)
    names = ["front", "side", "back", "top", "bottom"]
    emb = PromptEmbeddings("bench", gcfg.model_id, {n: torch.randn(77, dim, generator=g) for n in names},
                           torch.randn(77, dim, generator=g))
    res = guidance.resolution
    images = torch.rand(views, 3, res, res, generator=g, device="cpu").to(device).requires_grad_(True)
    condition = torch.rand(views, 3, res, res, generator=g).to(device) if stage == 2 else None
    az, el = torch.rand(views, generator=g) * 360, torch.rand(views, generator=g) * 120 - 60
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    def step(i: int) -> None:
        out = guidance(images, emb, az, el, i / max(steps, 1), condition=condition, generator=g)
        images.grad = None
        out.loss.backward()

    step(0)  # warm-up (allocator, kernels)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    times = []
    for i in range(steps):
        t = time.perf_counter()
        step(i + 1)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t)
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) / 2**20
        peak_kind = "CUDA max allocated"
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
        peak_kind = "peak RSS"
    times.sort()
    return {"case": case, "device": str(device), "dtype": str(guidance.model.dtype).replace("torch.", ""),
            "params_M": round(params / 1e6, 2), "views": views, "unet_batch": 2 * views, "resolution": res,
            "steps": steps, "s_per_step_median": round(times[len(times) // 2], 4),
            "s_per_step_mean": round(sum(times) / len(times), 4), "s_per_step_min": round(times[0], 4),
            "load_s": round(load_s, 2), "peak_MiB": round(peak, 1), "peak_kind": peak_kind,
            "threads": torch.get_num_threads()}






def section(rows: list[dict], steps: int, views: int = VIEWS) -> str:
    lines = [
        "## Guidance",
        "",
        f"- date: {dt.datetime.now(dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- machine: {machine()}",
        f"- commit: {commit()}",
        f"- load average at the end (1/5/15 min): {' / '.join(f'{x:.1f}' for x in os.getloadavg())} "
        f"(other jobs share this machine; timings are inflated when it exceeds the core count)",
        f"- command: `python bench/guidance_bench.py --steps {steps} --views {views}`",
        f"- a step = guidance call (resize, noise, UNet with CFG, x̂0, loss) + backward into the renders; "
        f"{views} views, CFG doubles the UNet batch; median of {steps} timed steps after 1 warm-up",
        "",
        "| case | device | dtype | UNet params (M) | UNet batch × res | s/step (median) | s/step (min) | peak memory (MiB) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['case']} | — | — | — | — | failed: {r['error']} | — | — |")
            continue
        lines.append(f"| {r['case']} | {r['device']} | {r['dtype']} | {r['params_M']} | {r['unet_batch']} × {r['resolution']}² "
                     f"| {r['s_per_step_median']} | {r['s_per_step_min']} | {r['peak_MiB']} ({r['peak_kind']}) |")
    lines += ["", "IF-I-M-shaped = random weights with IF-I-M's layout (see bench/guidance_bench.py); "
              "the tiny models are castex/tiny-if-I / -II (tests, smoke preset).", ""]
    return "\n".join(lines)


def append_section(path: Path, text: str) -> None:
    """Append (never overwrite others' sections)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    old = path.read_text() if path.exists() else "# castex benchmark results\n\n"
    if not old.endswith("\n"):
        old += "\n"
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(old + "\n" + text)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--views", type=int, default=VIEWS, help="views per step (the UNet batch is twice this)")
    ap.add_argument("--results", type=Path, default=REPO / "bench" / "RESULTS.md")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(_worker(args.worker, args.steps, args.device, args.views)))
        return 0
    rows = []
    cache = os.environ.get("CASTEX_CACHE") or tempfile.mkdtemp(prefix="castex-bench-cache-")
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        if case not in CASES:
            ap.error(f"unknown case {case!r}; cases: {', '.join(CASES)}")
        proc = subprocess.run([sys.executable, __file__, "--worker", case, "--steps", str(args.steps),
                               "--device", args.device, "--views", str(args.views)], capture_output=True, text=True,
                              env={**os.environ, "CASTEX_CACHE": cache})
        if proc.returncode != 0:
            rows.append({"case": case, "error": proc.stderr.strip().splitlines()[-1][:200] if proc.stderr else "?"})
        else:
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    text = section(rows, args.steps, args.views)
    print(text)
    if not args.no_write:
        append_section(args.results, text)
        print(f"appended to {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
