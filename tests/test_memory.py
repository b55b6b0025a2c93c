"""Memory that stays flat in map size (issue #15): TextureAdam and the measured growth of a full step.

TextureAdam (castex.texture_adam) keeps a bf16 first moment and a per-texel bf16 second moment
(stochastically rounded; issue #23; a 2×2-block fp32 one before) and, fused, updates each map as
soon as its gradient is complete.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from castex.render.texture_sampling import make_taps, sample_maps
from castex.texture_adam import TextureAdam

REPO = Path(__file__).resolve().parents[1]


def _fit(opt_factory, steps: int = 50, nan_at: int | None = None) -> torch.Tensor:
    """Fit a [64, 32, 3] map whose loss sees it through a 2×2 box filter (as mip level 1 does)."""
    torch.manual_seed(0)
    x0 = torch.rand(64, 32, 3)
    target = torch.rand(32, 16, 3)
    p = x0.clone().requires_grad_(True)
    opt = opt_factory([p])
    for i in range(steps):
        opt.zero_grad()
        level1 = F.avg_pool2d(p.permute(2, 0, 1)[None], 2)[0].permute(1, 2, 0)
        loss = (level1 - target).square().sum() * (math.nan if i == nan_at else 1.0)
        loss.backward()
        opt.step()
    return p.detach()


def test_texture_adam_follows_adam_when_gradients_are_block_constant():
    """Known answer: Adam. With 2×2-constant gradients the block second moment is exact; only the
    bf16 first moment differs. Measured: max |Δ| 0.0022 after 50 steps (maps moved up to 0.45)."""
    adam = _fit(lambda ps: torch.optim.Adam(ps, lr=0.01))
    ours = _fit(lambda ps: TextureAdam(ps, lr=0.01, block=2))
    assert (adam - ours).abs().max() < 0.005
    assert (adam - _fit(lambda ps: torch.optim.SGD(ps, lr=0.0))).abs().max() > 0.3  # it did move


def _fit_texels(opt_factory, steps: int = 100) -> torch.Tensor:
    """Fit a [16, 16, 3] map to a target whose per-texel loss weights differ 100× inside each 2×2 block."""
    torch.manual_seed(0)
    p = torch.rand(16, 16, 3).requires_grad_(True)
    target, weight = torch.rand(16, 16, 3), 10.0 ** (2 * torch.rand(16, 16, 1))
    opt = opt_factory([p])
    for _ in range(steps):
        opt.zero_grad()
        (weight * (p - target).square()).sum().backward()
        opt.step()
    return p.detach()


def test_per_texel_texture_adam_follows_adam_and_the_block_moment_does_not():
    """Known answer: Adam, on gradients that differ inside every 2×2 block (issue #23). The
    per-texel moment (bf16 stochastically rounded, or fp32) follows torch.optim.Adam; the
    2×2-block moment does not (a texel whose neighbour has a 100× larger gradient steps too little).
    Measured max |Δ| vs Adam after 100 steps: 0.0051 bf16, 0.0029 fp32, 0.56 block (maps moved up to 0.76)."""
    adam = _fit_texels(lambda ps: torch.optim.Adam(ps, lr=0.01))
    bf16 = _fit_texels(lambda ps: TextureAdam(ps, lr=0.01))
    fp32 = _fit_texels(lambda ps: TextureAdam(ps, lr=0.01, v_dtype=torch.float32))
    block = _fit_texels(lambda ps: TextureAdam(ps, lr=0.01, block=2))
    assert (adam - bf16).abs().max() < 0.01 and (adam - fp32).abs().max() < 0.01
    assert (adam - block).abs().max() > 0.3


def test_stochastically_rounded_bf16_second_moment_is_an_unbiased_ema():
    """β₂ = 0.999 moves v by 0.1 % per step, under bf16's half-ulp (0.2 %): round-to-nearest
    would never decay. Known answer: the fp32 EMA of g², 200 steps of g = 3 then 400 alternating
    1 and 0.1 (9 → 1.63 → 1.24). Measured relative error of the mean bf16 state: 0.02 %."""
    p = torch.zeros(64, 64, 1, requires_grad=True)
    opt = TextureAdam([p], lr=0.0)
    v = 0.0
    for i in range(600):
        g = 3.0 if i < 200 else (1.0 if i % 2 else 0.1)
        p.grad = torch.full_like(p, g)
        opt.step()
        v = 0.999 * v + 0.001 * g * g
    state = opt.state[p]["exp_avg_sq"]
    assert state.dtype == torch.bfloat16
    rel = abs(float(state.float().mean()) / v - 1)
    assert rel < 0.003, (float(state.float().mean()), v)
    nearest = torch.tensor(1.63, dtype=torch.bfloat16)  # round-to-nearest is stuck there
    assert torch.equal((nearest.float() * 0.999 + 0.001 * 0.01).to(torch.bfloat16), nearest)


def test_state_is_small_typed_tensors_and_a_safetensors_round_trip_resumes_exactly(tmp_path):
    from safetensors.torch import load_file, save_file

    torch.manual_seed(1)
    init = torch.rand(8, 8, 3)
    grads = [torch.randn(8, 8, 3) for _ in range(6)]

    def run(steps, p, opt):
        for g in steps:
            p.grad = g.clone()
            opt.step()

    p = init.clone().requires_grad_(True)
    opt = TextureAdam([p], lr=0.05)
    run(grads, p, opt)
    state = opt.state_dict()["state"][0]
    assert state["exp_avg"].dtype == torch.bfloat16 and state["exp_avg"].shape == (8, 8, 3)
    assert state["exp_avg_sq"].dtype == torch.bfloat16 and state["exp_avg_sq"].shape == (8, 8, 3)

    p2 = init.clone().requires_grad_(True)
    opt2 = TextureAdam([p2], lr=0.05)
    run(grads[:3], p2, opt2)
    save_file({k: v.contiguous() for k, v in opt2.state_dict()["state"][0].items()}, tmp_path / "opt.safetensors")
    resumed_p = p2.detach().clone().requires_grad_(True)
    resumed = TextureAdam([resumed_p], lr=0.05)
    sd = opt2.state_dict()
    sd["state"] = {0: load_file(tmp_path / "opt.safetensors")}
    resumed.load_state_dict(sd)
    assert resumed.state[resumed_p]["exp_avg"].dtype == torch.bfloat16  # not cast to the parameter's fp32
    run(grads[3:], resumed_p, resumed)
    assert torch.equal(resumed_p.detach(), p.detach())


@pytest.mark.slow
def test_peak_memory_of_a_full_step_grows_at_most_1024_mib_from_1k_to_4k_maps():
    """`bench/perf.py --memory --sizes 1024,4096` (tiny model, 8 views, all four maps, fused TextureAdam):
    issue #23's goal, ≤ 1024 MiB growth.

    The acceptance itself, one measured step per size (the reduced 512² → 2048² variant does
    not scale: glibc keeps more freed heap per texel at 2K). What must grow: the maps (8 fp32
    channels, 480 MiB) and the state (bf16 m and v, 480 MiB), 960 MiB. Measured on the 2-core CPU
    (peak RSS, load ~24, 2026-12-23): 963.5 MiB with the blocked sampler (castex.render.texture_sampling:
    no whole level-1/2 pyramid, no full-size gradient; the fused optimizer takes row blocks) and the
    row-blocked normal renormalisation; 1074 MiB with the sampler alone; 1373 MiB before both (1405 on
    2026-12-21); plain Adam: 2399 MiB. RSS peaks move by a few tens of MiB between runs of the same code."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "perf.py"), "--memory", "--sizes", "1024,4096",
                           "--steps", "1", "--json"], capture_output=True, text=True, env=env, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["growth_MiB"] <= 1024, result


def _sampled_fit(fused: bool, texs: list[torch.Tensor], steps: int = 4) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(5)
    opt = TextureAdam(texs, lr=0.05, fused=fused)
    for _ in range(steps):
        taps = make_taps(torch.rand(2000, 2, generator=g), torch.rand(2000, generator=g) * 5, tuple(texs[0].shape[:2]))
        loss = (sample_maps(texs, taps) * torch.randn(2000, 8, generator=g)).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return [t.detach().clone() for t in texs]


def test_fused_texture_adam_takes_the_samplers_gradient_in_blocks_and_never_a_full_size_tensor(monkeypatch):
    """Issue #23's memory goal: with fused TextureAdam, the renderer's sampler hands each map's gradient
    over in row blocks (castex.render.texture_sampling.MapGradient) and no full-size gradient exists.
    Known answers: the maps equal (bit for bit) those of the unfused optimizer, which gets whole
    gradients from autograd; the largest single allocation of a backward + step (torch profiler) stays
    below one map (measured: 128000 B, the [2000, 8] float64 bound check, vs a 786432 B kd map), while the
    unfused step allocates a whole map gradient; a map used twice in one backward raises."""
    import castex.render.texture_sampling as ts
    import castex.texture_adam as ta
    from torch.profiler import ProfilerActivity, profile

    monkeypatch.setattr(ts, "BLOCK_ELEMENTS", 1 << 14)
    monkeypatch.setattr(ta, "CHUNK_ELEMENTS", 1 << 14)
    torch.manual_seed(6)
    init = [torch.rand(256, 256, c) for c in (3, 1, 1, 3)]
    fused = _sampled_fit(True, [t.clone().requires_grad_(True) for t in init])
    plain = _sampled_fit(False, [t.clone().requires_grad_(True) for t in init])
    assert all(torch.equal(a, b) for a, b in zip(fused, plain))
    assert min((a - b).abs().max() for a, b in zip(fused, init)) > 0.05  # the maps moved

    map_bytes = 256 * 256 * 3 * 4
    largest = {}
    for is_fused in (True, False):
        texs = [t.clone().requires_grad_(True) for t in init]
        opt = TextureAdam(texs, lr=0.05, fused=is_fused)
        for step in range(2):  # the first step makes the state and the dither table; the second is measured
            taps = make_taps(torch.rand(2000, 2), torch.rand(2000) * 5, (256, 256))
            loss = (sample_maps(texs, taps) * torch.randn(2000, 8)).sum()
            opt.zero_grad()
            with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
                loss.backward()
                assert all(p.grad is None for p in texs) == is_fused
                opt.step()
        largest[is_fused] = max(e.nbytes() for e in prof.profiler.kineto_results.events() if e.name() == "[memory]")
    assert largest[True] < map_bytes / 4, largest
    assert largest[False] >= map_bytes, largest

    texs = [t.clone().requires_grad_(True) for t in init]
    opt = TextureAdam(texs, lr=0.05, fused=True)
    taps = make_taps(torch.rand(10, 2), None, (256, 256))
    with pytest.raises(RuntimeError, match="sampled twice"):
        (sample_maps(texs, taps).sum() + sample_maps(texs, taps).sum()).backward()
    opt.zero_grad()
    with pytest.raises(RuntimeError, match="second gradient"):
        (sample_maps(texs, taps).sum() + texs[0].sum()).backward()
