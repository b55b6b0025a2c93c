"""gpu_check section `oom`: the CUDA out-of-memory fallback, exercised for real.

castex_flows.tasks._halving_views_on_oom reruns a stage with half the views per step when
CUDA runs out of memory. Here the stage is real SDS steps with an IF-I-M-shaped
fp16 UNet on 1024² maps; the process is limited with
``torch.cuda.set_per_process_memory_fraction`` to a quarter of the way from the
measured peak allocation of a 4-view step to that of an 8-view step: 8 views cannot
fit (they need more allocated memory than the cap), so the fallback must finish with
fewer (4, or 2 if the allocator's slack makes 4 miss too). Dry run (CPU cannot cap memory): the same fallback code around
a stage that raises ``torch.OutOfMemoryError`` above 2 views — a simulation, said so.
"""

from __future__ import annotations

import gc
import logging

from gpucheck_lib import (device, embeddings, guidance_model, log, parse_args, renderer, sds_step, section, spot_mesh,
                          trainable_maps)


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def main() -> int:
    args = parse_args(__doc__)
    import torch

    from castex.config import load_config
    from castex.optimize import make_texture_optimizer, sample_views
    from castex_flows import tasks

    dev = device(args.dry)
    records = _Records()
    logging.getLogger().addHandler(records)
    size = 128 if args.dry else 1024
    mesh = spot_mesh(size)
    rend, rcfg = renderer(mesh, dev)
    guidance = guidance_model("tiny-I" if args.dry else "IF-I-M", dev, resolution=64)
    emb = embeddings(guidance.text_dim, dev)
    g = torch.Generator().manual_seed(0)
    attempts: list[tuple[int, str]] = []

    def steps(views: int, n: int = 2) -> None:
        log(f"{n} steps with {views} views")
        maps, params = trainable_maps(size, dev)
        optimizer = make_texture_optimizer(params, 0.01)
        for i in range(n):
            sds_step(rend, guidance, emb, maps, optimizer, sample_views(views, rcfg, g).to(dev), 64, 0.5, g)

    def peak_of(views: int) -> float:
        gc.collect()
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(dev)
        steps(views, 1)
        return torch.cuda.max_memory_allocated(dev)

    lines = []
    if args.dry:
        def stage(cfg):
            views = cfg.stage_1.views_per_step
            if views > 2:
                attempts.append((views, "OutOfMemoryError (simulated: CPU)"))
                raise torch.OutOfMemoryError(f"simulated: {views} views do not fit")
            steps(views)
            attempts.append((views, "finished"))
            return {"views": views}
        lines.append("- dry run: CPU memory cannot be capped; the stage raises torch.OutOfMemoryError above 2 views")
    else:
        p8, p4 = peak_of(8), peak_of(4)
        total = torch.cuda.get_device_properties(dev).total_memory
        cap = p4 + 0.25 * (p8 - p4)
        gc.collect()
        torch.cuda.empty_cache()
        torch.cuda.set_per_process_memory_fraction(cap / total, dev)
        lines.append(f"- measured peaks: 8 views {p8 / 2**30:.2f} GiB, 4 views {p4 / 2**30:.2f} GiB; "
                     f"cap set to {cap / 2**30:.2f} GiB ({cap / total:.4f} of {total / 2**30:.1f} GiB)")

        def stage(cfg):
            views = cfg.stage_1.views_per_step
            try:
                steps(views)
            except torch.OutOfMemoryError:
                attempts.append((views, "OutOfMemoryError"))
                raise
            attempts.append((views, "finished"))
            return {"views": views}

    cfg = load_config("paper", ["stage_1.views_per_step=8"])
    result = tasks._halving_views_on_oom(stage, cfg, "stage_1")
    if not args.dry:
        torch.cuda.set_per_process_memory_fraction(1.0, dev)
    lines += ["", "| views per step | outcome |", "|---|---|"] + [f"| {v} | {o} |" for v, o in attempts]
    warned = [m for m in records.messages if "out of memory" in m]
    lines += ["", f"- finished with {result['views']} views per step; fallback warnings logged: {len(warned)}"]
    lines += [f"  - `{m}`" for m in warned]
    ok = result["views"] < 8 and attempts[0] == (8, attempts[0][1]) and "OutOfMemory" in attempts[0][1] and warned
    lines.append(f"- fallback {'worked' if ok else 'DID NOT behave as expected'}")
    section("OOM fallback", lines)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
