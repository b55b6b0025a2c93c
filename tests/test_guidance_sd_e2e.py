"""The whole DAG with the SD cascade's tiny models on CPU: `castex texture ... --preset sd+x4-smoke`."""

from __future__ import annotations

import json
import time

import pytest

from cli_helpers import castex_cli


@pytest.mark.slow
def test_sd_x4_smoke_runs_the_dag_and_exports_a_valid_glb(spot_obj, tmp_path, tiny_cache, monkeypatch, gltf_validate):
    """Stage I through `stable-diffusion`, stage II through `sd-x4-upscaler` (castex/tiny-sd, castex/tiny-sd-x4),
    export, Khronos validator 0 errors / 0 warnings. Measured on the shared 2-core machine under heavy load
    (load average 15-18): 437 s wall for this test (8 + 6 steps); an earlier 12 + 8-step run used 2 min 54 s
    of CPU in 12 min wall."""
    monkeypatch.setenv("CASTEX_CACHE", str(tiny_cache))  # the tiny SD models are built there on first use
    out = tmp_path / "run"
    t0 = time.monotonic()
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(out), "--preset", "sd+x4-smoke", timeout=1500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seconds = time.monotonic() - t0
    s1 = json.loads((out / "stage_1" / "stage_1.json").read_text())
    s2 = json.loads((out / "stage_2" / "stage_2.json").read_text())
    assert (s1["guidance"], s1["model_id"], s1["steps"]) == ("stable-diffusion", "castex/tiny-sd", 8)
    assert (s2["guidance"], s2["model_id"], s2["steps"]) == ("sd-x4-upscaler", "castex/tiny-sd-x4", 6)
    assert all(h["noise_level"] == 175 for h in s2["history"])
    assert all(20 <= h["t"] <= 500 for h in s1["history"])  # the sd preset's window [0.02, 0.50]·T
    emb = json.loads((out / "prompt" / "embeddings.json").read_text())
    assert emb["text_encoder_id"] == "castex/tiny-sd" and emb["shape"] == [77, 32]  # CLIP, shared by both stages
    report = gltf_validate(out / "asset.glb")[0]
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report
    print(f"sd+x4-smoke: {seconds:.0f} s wall")
