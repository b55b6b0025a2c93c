"""The texture optimizer's quality, side by side in one run (issue #23): torch.optim.Adam (the public
code's settings: lr from the preset, β 0.9/0.999, ε 1e-8), castex's old TextureAdam (2×2-block second
moment) and the current default (per-texel second moment, bf16 stochastically rounded).

Two known answers, each run once per optimizer with everything else equal (same seed, same views):
- gmm mesh: tests/test_guidance_gmm.py's mesh fit (UV sphere, 3 known albedos, gmm guidance, 120 steps);
  view PSNR vs the prompted texture on the 20 protocol views;
- spot recovery: bench/recovery.py's `bake` run of spot (1024² maps, stage II at 256²: the paper's
  texel-to-pixel ratio); stage-II view PSNR @256 under the training light.

    python bench/optimizer_quality.py            # appends the table to bench/RESULTS.md
    python bench/optimizer_quality.py --no-write --skip-spot
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from benchlib import append_results, commit, machine

REPO = Path(__file__).resolve().parents[1]
VARIANTS = {  # label → OptimConfig.optimizer fields
    "torch.optim.Adam (public code)": {"name": "adam"},
    "TextureAdam, 2×2-block v (castex ≤ #22)": {"name": "texture-adam", "second_moment": "block2"},
    "TextureAdam, per-texel bf16 v (default)": {"name": "texture-adam", "second_moment": "texel",
                                                "second_moment_dtype": "bfloat16"},
    "TextureAdam, per-texel fp32 v": {"name": "texture-adam", "second_moment": "texel",
                                      "second_moment_dtype": "float32"},
}


def gmm_mesh(fields: dict) -> float:
    sys.path.insert(0, str(REPO / "tests"))
    from conftest import make_uv_sphere
    from test_guidance_gmm import mesh_recovery_scores

    from castex.config import OptimizerConfig

    with tempfile.TemporaryDirectory() as tmp:
        return mesh_recovery_scores(make_uv_sphere(), Path(tmp), OptimizerConfig(**fields))[1]


def spot(fields: dict, overrides: list[str]) -> float:
    sys.path.insert(0, str(REPO / "bench"))
    from recovery import recover

    sets = [*overrides, *(f"{st}.optimizer.{k}={v}" for st in ("stage_1", "stage_2") for k, v in fields.items())]
    with tempfile.TemporaryDirectory() as tmp:
        return recover("spot", sets, Path(tmp))["stage_2"]["at_256"]["view_psnr_db"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--skip-spot", action="store_true")
    ap.add_argument("--skip-gmm", action="store_true")
    ap.add_argument("--variants", default="0,1,2,3", help="indices into VARIANTS (0 Adam, 1 block, 2 bf16, 3 fp32)")
    ap.add_argument("--spot-set", dest="spot_overrides", action="append", default=[],
                    help="config override for the spot run, e.g. stage_2.steps=30")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    load_before = Path("/proc/loadavg").read_text().split()[:3]
    rows = {}
    chosen = [list(VARIANTS)[int(i)] for i in args.variants.split(",")]
    for label in chosen:
        fields = VARIANTS[label]
        rows[label] = {"gmm": None if args.skip_gmm else gmm_mesh(fields),
                       "spot": None if args.skip_spot else spot(fields, args.spot_overrides)}
        print(json.dumps({label: rows[label]}), flush=True)
    load_after = Path("/proc/loadavg").read_text().split()[:3]
    adam = rows.get(next(iter(VARIANTS)), {"gmm": None, "spot": None})
    fmt = lambda v: "–" if v is None else f"{v:.2f}"  # noqa: E731
    lines = ["", "## Texture optimizer quality, side by side (bench/optimizer_quality.py, issue #23)", "",
             f"- date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; commit `{commit()}`",
             f"- machine: {machine('cpu')}; load average before/after {' '.join(load_before)} / {' '.join(load_after)}",
             "- gmm mesh: tests/test_guidance_gmm.py's fit (view PSNR vs the prompted texture, 20 protocol views);"
             " spot: bench/recovery.py's `bake` spot run (1024² maps, 150 + 60 steps unless overridden:"
             f" {' '.join(args.spot_overrides) or 'none'}), stage II view PSNR @256",
             "", "| optimizer | gmm mesh (dB) | Δ vs Adam | spot stage II @256 (dB) | Δ vs Adam |", "|---|---|---|---|---|"]
    for label, r in rows.items():
        d = lambda k: "–" if r[k] is None or adam[k] is None else f"{r[k] - adam[k]:+.2f}"  # noqa: E731
        lines.append(f"| {label} | {fmt(r['gmm'])} | {d('gmm')} | {fmt(r['spot'])} | {d('spot')} |")
    lines.append(f"- wall time {time.perf_counter() - t0:.0f} s")
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        append_results(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
