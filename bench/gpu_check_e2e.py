"""gpu_check section `e2e`: a 20-step `castex texture` run on CUDA with M-shaped random models.

Builds, with random weights and no downloads, a stage-I folder (IF-I-M-shaped UNet,
a 1-layer T5 encoder of IF's width 4096 and castex's tiny tokenizer) and a stage-II
folder (IF-II-L-shaped UNet), saved with ``save_pretrained`` like the IF repositories,
then runs the real CLI on spot: every stage (load … stage_1, stage_2, export) through
the same ``from_pretrained`` loading a user's weights take, 20 steps per stage, 8
views, 1024² maps, rasterizer nvdiffrast (Embree when the raster section could not
build it). Checks the exported files. Dry run: the tiny shapes on CPU, 1 step,
1 view, 64² maps.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from gpucheck_lib import ENVMAP, REPO, SPOT, log, parse_args, rasterizer_for, run_module, section, work_dir


def t5_encoder(vocab_size: int, width: int):
    """A 1-layer T5 encoder of hidden size ``width`` (IF: 4096), random weights."""
    from transformers import T5Config, T5EncoderModel

    cfg = T5Config(vocab_size=vocab_size, d_model=width, d_kv=64, d_ff=256, num_layers=1, num_heads=max(1, width // 64),
                   feed_forward_proj="gated-gelu", dropout_rate=0.0, pad_token_id=0, eos_token_id=1,
                   decoder_start_token_id=0, is_encoder_decoder=False, use_cache=False)
    return T5EncoderModel(cfg).eval()


def build_folders(root: Path, dry: bool) -> tuple[Path, Path]:
    import torch

    from castex.guidance import tiny
    from castex.guidance.random_if import random_if_stage_1, random_if_stage_2

    dev = torch.device("cpu") if dry else torch.device("cuda")
    tokenizer = tiny.build_tokenizer()
    folders = []
    for stage in (1, 2):
        if dry:
            from diffusers import UNet2DConditionModel

            unet, width = UNet2DConditionModel(**tiny.unet_kwargs(stage)).eval(), tiny.T5_DIM
        else:
            build = random_if_stage_1 if stage == 1 else random_if_stage_2
            unet = build("M" if stage == 1 else "L", dev, torch.float16).unet
            width = int(unet.config.encoder_hid_dim)
        components = {"unet": unet, "text_encoder": t5_encoder(len(tokenizer), width), "tokenizer": tokenizer,
                      **tiny.build_schedulers(stage)}
        shape = ("tiny-I" if stage == 1 else "tiny-II") if dry else ("IF-I-M" if stage == 1 else "IF-II-L")
        folder = root / f"random-{shape}"
        tiny.save_components(components, folder, stage)
        index = json.loads((folder / "model_index.json").read_text())
        index["_castex"] = {"random_shape": folder.name, "note": "random weights with a published IF shape (gpu_check)"}
        (folder / "model_index.json").write_text(json.dumps(index, indent=2) + "\n")
        folders.append(folder)
        del components, unet
        if dev.type == "cuda":
            torch.cuda.empty_cache()
    return folders[0], folders[1]


def main() -> int:
    args = parse_args(__doc__)
    root = work_dir() / "e2e"
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    log("building the model folders")
    stage_1_dir, stage_2_dir = build_folders(root, args.dry)
    t_build = time.perf_counter() - t0
    if args.dry:
        steps, views, size, res2, raster = 1, 1, 64, 64, "auto"
    else:
        steps, views, size, res2 = 20, 8, 1024, 256
        import torch

        raster = rasterizer_for(torch.device("cuda"))
    out = root / "run"
    sets = {"stage_1.steps": steps, "stage_2.steps": steps, "stage_1.views_per_step": views,
            "stage_2.views_per_step": views, "stage_2.resolution": res2,
            "stage_1.guidance.model_id": stage_1_dir, "stage_1.guidance.text_encoder_id": stage_1_dir,
            "stage_2.guidance.model_id": stage_2_dir, "stage_2.guidance.text_encoder_id": stage_1_dir,
            "stage_1.checkpoint_every": steps, "stage_2.checkpoint_every": steps,
            "render.rasterizer": raster, "render.envmap": ENVMAP, "render.device": "cpu" if args.dry else "cuda",
            "export.turntable": "false"}
    if args.dry:
        sets["stage_2.condition_resolution"] = 32
    cmd = [sys.executable, "-m", "castex.cli", "texture", str(SPOT), "a cow made of marble", "-o", str(out),
           "--preset", "m+l", "--texture-size", str(size), "--uv", "keep", "--no-resume"]
    for k, v in sets.items():
        cmd += ["--set", f"{k}={v}"]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # a loaded CI machine can take minutes to start Prefect's ephemeral server
    env.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "300")
    t1 = time.perf_counter()
    log("running " + " ".join(cmd[3:8]) + " ...")
    proc = run_module("castex.cli", cmd[3:], env=env, cwd=str(REPO), dry=args.dry)  # dry run: forked (gpucheck_lib)
    t_run = time.perf_counter() - t1
    expected = ["asset.glb", "stage_1/maps.pt", "stage_2/maps.pt"]
    present = {p: (out / p).is_file() for p in expected}
    maps_dir = sorted(str(p.relative_to(out)) for p in out.rglob("*.png") if "maps" in str(p.parent))[:8]
    ok = proc.returncode == 0 and all(present.values())
    lines = [f"- models: {stage_1_dir.name}, {stage_2_dir.name} (random weights; built and saved in {t_build:.1f} s)",
             f"- command: `castex texture spot.obj ... --preset m+l --texture-size {size} --uv keep` with "
             f"{steps} steps per stage, {views} views, rasterizer {raster}, device {'cpu' if args.dry else 'cuda'}",
             f"- exit code {proc.returncode}; wall time {t_run:.1f} s (all stages, incl. start-up and export)",
             "- outputs: " + ", ".join(f"{p} {'yes' if v else 'MISSING'}" for p, v in present.items())
             + (f"; map images: {', '.join(maps_dir)}" if maps_dir else ""),
             f"- end to end: {'passed' if ok else 'FAILED'}"]
    if not ok:
        lines += ["", "```", *(proc.stdout + proc.stderr).strip().splitlines()[-25:], "```"]
    section("End-to-end texture run", lines)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
