"""The `paper` / `castex` protocols without Blender (issue #17): KID kernels, Inception
preprocessing, Lanczos resize, the HDRI's git blob hash, tables that keep protocols apart,
and the CLI's refusal of `--protocol paper` without `--hdri`.

Known answers:

- KID degree 4, γ = 1/2048, coef0 = 1 equals a direct NumPy transcription of the public code's
  ``polynomial_mmd`` (``objaverse_eval/metrics/kid_score.py``: sklearn ``polynomial_kernel`` with
  gamma None → 1/d, the unbiased MMD² of ``_mmd2_and_variance``) to relative error < 1e-6
  (measured ~1e-15); degree 3 equals torchmetrics' ``KernelInceptionDistance`` with its defaults on
  the same random subsets (exactly).
- ``pytorch_fid_preprocess`` equals a NumPy half-pixel bilinear resize (src = (i + ½)·in/out − ½,
  clamped at 0) followed by 2x/255 − 1 (abs error < 1e-5).
- ``git hash-object`` of the empty file is e69de29bb2d1d6434b8b29ae775ad8c2e48c5391 (git's constant).
"""

from __future__ import annotations

import csv
import json
import io
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from castex.config import EvalConfig
from castex.errors import ConfigError
from castex.eval import metrics as M
from castex.eval import table
from castex.eval.protocol import (PAPER_HDRI_BLOB, PROTOCOLS, check_protocol_hdri, get_protocol, git_blob_sha1)

REPO = Path(__file__).resolve().parents[1]


# --- KID ---------------------------------------------------------------------------------------
def _public_polynomial_mmd(x: np.ndarray, y: np.ndarray, degree: int = 4, gamma: float | None = None,
                           coef0: float = 1.0) -> float:
    """The public code's polynomial_mmd(..., mmd_est='unbiased') in plain NumPy (k = (γ x·y + c)^d, γ = 1/d by default)."""
    gamma = 1.0 / x.shape[1] if gamma is None else gamma
    k_xx = (gamma * x @ x.T + coef0) ** degree
    k_yy = (gamma * y @ y.T + coef0) ** degree
    k_xy = (gamma * x @ y.T + coef0) ** degree
    m = x.shape[0]
    kt_xx = k_xx.sum() - np.trace(k_xx)
    kt_yy = k_yy.sum() - np.trace(k_yy)
    return float((kt_xx + kt_yy) / (m * (m - 1)) - 2 * k_xy.sum() / (m * m))


@pytest.fixture(scope="module")
def inception_like_features() -> tuple[torch.Tensor, torch.Tensor]:
    """Two sets of 2048-d non-negative features (like InceptionV3's post-ReLU pool), 120 each."""
    g = torch.Generator().manual_seed(0)
    real = torch.rand(120, 2048, generator=g, dtype=torch.float64) * 0.6
    fake = torch.rand(120, 2048, generator=g, dtype=torch.float64) * 0.6 + 0.05 * torch.rand(2048, generator=g, dtype=torch.float64)
    return real, fake


def test_kid_degree_4_matches_public_formula(inception_like_features):
    real, fake = inception_like_features
    want = _public_polynomial_mmd(real.numpy(), fake.numpy(), degree=4, gamma=1 / 2048, coef0=1.0)
    assert want > 0
    for gamma in (None, 1 / 2048):  # None = 1/d = 1/2048, sklearn's default in the public code
        # whole-set subsets: every subset is a permutation of all 120 features, so no sampling noise
        got, std = M.kid_from_features(real, fake, degree=4, gamma=gamma, coef0=1.0, subsets=2, subset_size=120)
        assert abs(got - want) / abs(want) < 1e-6, (got, want)
        assert std == pytest.approx(0.0, abs=1e-12 * abs(want))


def test_kid_degree_3_matches_torchmetrics(inception_like_features):
    real, fake = inception_like_features
    _, KID, _ = M._import_torchmetrics_image()
    ref = KID(feature=M._Precomputed(2048), subsets=7, subset_size=50)  # torchmetrics' defaults: degree 3, γ 1/d, coef 1
    ref.update(real, real=True)
    ref.update(fake, real=False)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        want_mean, want_std = (float(v) for v in ref.compute())
    got_mean, got_std = M.kid_from_features(real, fake, degree=3, subsets=7, subset_size=50, seed=0)
    assert got_mean == pytest.approx(want_mean, rel=1e-12) and got_std == pytest.approx(want_std, rel=1e-9)
    deg4, _ = M.kid_from_features(real, fake, degree=4, subsets=7, subset_size=50, seed=0)
    print(f"KID deg 4 / deg 3 on these features: {deg4 / want_mean:.2f}")


def test_both_degrees_side_by_side_on_the_same_subsets():
    """fid_kid_from_features(kid_degrees=(4, 3)): the protocol's KID first, both on the same subsets
    (small 32-d features: FID's eigen-decomposition of a 2048² matrix costs minutes under load)."""
    g = torch.Generator().manual_seed(3)
    real = torch.rand(80, 32, generator=g, dtype=torch.float64)
    fake = torch.rand(80, 32, generator=g, dtype=torch.float64) * 1.1
    both = M.fid_kid_from_features(real, fake, kid_subsets=5, kid_subset_size=30, kid_degrees=(4, 3))
    assert both["kid_degree"] == 4 and both["kid"] == both["kid_by_degree"]["4"]["kid"]
    assert both["kid_gamma"] == pytest.approx(1 / 32)
    with torch.random.fork_rng(devices=[]):  # the subsets torchmetrics draws with seed 0
        torch.manual_seed(0)
        subsets = [(torch.randperm(80)[:30], torch.randperm(80)[:30]) for _ in range(5)]
    for degree in (4, 3):
        mmds = [_public_polynomial_mmd(real[i].numpy(), fake[j].numpy(), degree=degree) for i, j in subsets]
        got = both["kid_by_degree"][str(degree)]
        assert got["kid"] == pytest.approx(np.mean(mmds), rel=1e-6)
        assert got["kid_std"] == pytest.approx(np.std(mmds), rel=1e-6)  # np.std (ddof 0), as the public code


# --- Inception input ---------------------------------------------------------------------------
def _bilinear_half_pixel(img: np.ndarray, out: int) -> np.ndarray:
    """``[H, W]`` → ``[out, out]``: bilinear with half-pixel centres (align_corners=False), NumPy."""
    def axis(n_in: int):
        src = np.maximum((np.arange(out) + 0.5) * n_in / out - 0.5, 0.0)
        i0 = np.minimum(np.floor(src).astype(int), n_in - 1)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, src - i0
    y0, y1, wy = axis(img.shape[0])
    x0, x1, wx = axis(img.shape[1])
    rows = img[y0] * (1 - wy)[:, None] + img[y1] * wy[:, None]
    return rows[:, x0] * (1 - wx) + rows[:, x1] * wx


def test_pytorch_fid_preprocessing_known_values():
    # a constant image resizes to the constant, to float32 rounding: torch's one-thread bilinear kernel gives
    # 1 − 2.4e-7 (2 ulp) where two threads give exactly 1 (measured, torch 2.13 CPU; the suite runs 1 thread)
    ulp = torch.finfo(torch.float32).eps
    torch.testing.assert_close(M.pytorch_fid_preprocess(torch.full((1, 3, 4, 4), 255, dtype=torch.uint8)),
                               torch.ones(1, 3, 299, 299), rtol=0, atol=4 * ulp)
    torch.testing.assert_close(M.pytorch_fid_preprocess(torch.zeros((1, 3, 4, 4), dtype=torch.uint8)),
                               -torch.ones(1, 3, 299, 299), rtol=0, atol=4 * ulp)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (1, 3, 7, 5), dtype=np.uint8)
    got = M.pytorch_fid_preprocess(torch.from_numpy(img)).numpy()
    for c in range(3):
        want = 2 * _bilinear_half_pixel(img[0, c].astype(np.float64) / 255.0, 299) - 1
        assert np.abs(got[0, c] - want).max() < 1e-5


def test_pytorch_fid_wrapper_runs_the_same_network(tmp_path, monkeypatch):
    """With torchmetrics' own preprocessing the layer walk gives back the network's output exactly;
    with pytorch-fid's it gives other (finite, 2048-d) features from the same weights."""
    _, _, NoTrain = M._import_torchmetrics_image()
    import torch_fidelity.feature_extractor_inceptionv3 as fe

    with monkeypatch.context() as mp:  # an architecture-shaped network without any download
        mp.setattr(fe, "load_state_dict_from_url", lambda *a, **k: {})
        mp.setattr(torch.nn.Module, "load_state_dict", lambda self, sd, *a, **k: None)
        net = NoTrain(name="inception-v3-compat", features_list=["2048"])
    torch.manual_seed(0)
    for m in net.modules():
        if isinstance(m, torch.nn.Conv2d):
            torch.nn.init.kaiming_normal_(m.weight, nonlinearity="relu")

    def torchmetrics_style(x):  # NoTrainInceptionV3._torch_fidelity_forward's first lines (antialias=True)
        x = torch.nn.functional.interpolate(x.to(torch.float32), size=(299, 299), mode="bilinear",
                                            align_corners=False, antialias=True)
        return (x - 128) / 128

    x = torch.from_numpy(np.random.default_rng(1).integers(0, 256, (1, 3, 64, 64), dtype=np.uint8))
    with torch.no_grad():
        direct = net(x)
        walked = M.PytorchFidInception(net, preprocess=torchmetrics_style)(x)
        fid_style = M.PytorchFidInception(net)(x)
    assert torch.allclose(walked, direct, rtol=1e-5, atol=1e-6)
    assert fid_style.shape == (1, 2048) and torch.isfinite(fid_style).all() and not torch.allclose(fid_style, direct)


def test_lanczos_resize_matches_the_public_pipeline(tmp_path):
    """Public code: PIL alpha_composite on white, then torchvision Resize(256, LANCZOS) = PIL LANCZOS."""
    rng = np.random.default_rng(2)
    rgba = rng.integers(0, 256, (512, 512, 4), dtype=np.uint8)
    rgba[..., 3] = np.where(rng.random((512, 512)) < 0.3, 0, 255)
    path = tmp_path / "view.png"
    Image.fromarray(rgba).save(path)
    white = Image.new("RGBA", (512, 512), (255, 255, 255, 255))
    public = np.asarray(Image.alpha_composite(white, Image.open(path)).convert("RGB").resize((256, 256), Image.LANCZOS))
    lanczos = M.load_image(path, 256, "lanczos").astype(int)
    bicubic = M.load_image(path, 256, "bicubic").astype(int)
    assert np.abs(lanczos - public).max() <= 1
    assert np.abs(bicubic - public).max() > 5  # the option matters


# --- the HDRI ----------------------------------------------------------------------------------
def test_git_blob_hash(tmp_path, sky_hdr):
    empty = tmp_path / "empty"
    empty.write_bytes(b"")
    assert git_blob_sha1(empty) == "e69de29bb2d1d6434b8b29ae775ad8c2e48c5391"
    if shutil.which("git"):
        out = subprocess.run(["git", "hash-object", str(sky_hdr)], capture_output=True, text=True, check=True).stdout.strip()
        assert git_blob_sha1(sky_hdr) == out
    assert PAPER_HDRI_BLOB == "8f8b817bf345e9cc022ee2519002a99798e5f097"


def test_protocol_hdri_check(sky_hdr, tmp_path):
    paper, castex = get_protocol("paper"), get_protocol("castex")
    with pytest.raises(ConfigError) as err:
        check_protocol_hdri(paper, None)
    assert "\n" not in str(err.value) and "studio_small_06_2k.hdr" in str(err.value) and "CC0" in str(err.value)
    warning = check_protocol_hdri(paper, sky_hdr)
    assert warning.startswith("WARNING") and PAPER_HDRI_BLOB[:12] in warning
    assert check_protocol_hdri(castex, None) is None
    with pytest.raises(ConfigError, match="unknown protocol"):
        get_protocol("tf")
    with pytest.raises(Exception):
        EvalConfig(protocol="tf")


def test_executables_are_cli_only():
    fields = EvalConfig.model_fields
    for name in ("blender_executable", "blender_python"):
        assert (fields[name].json_schema_extra or {}).get("cli_only") is True


# --- tables keep protocols apart ----------------------------------------------------------------
def test_tables_never_mix_protocols(tmp_path):
    paper_row = table.Row("ours-paper", "400M", 30.0, 5e-3, 40, notes="n1", protocol="paper",
                          extra={"kid_by_degree": {4: 5e-3, 3: 3e-3}, "blender": "5.0.1"},
                          settings=PROTOCOLS["paper"].summary())
    castex_row = table.Row("ours-castex", "400M", 28.0, 2e-3, 40, notes="n2", protocol="castex",
                           extra={"kid_by_degree": {3: 2e-3}, "blender": "5.0.1"})
    md = table.to_markdown([castex_row, paper_row])
    sections = md.split("## Protocol ")[1:]
    assert [s.split("`")[1] for s in sections] == ["castex", "paper"]
    castex_sec, paper_sec = sections
    assert "NOT comparable" in castex_sec and "(paper)" not in castex_sec and "ours-paper" not in castex_sec
    assert "Standard (look None)" in castex_sec and "Filmic (look None)" in paper_sec
    assert "| ours-paper | 400M | 30.00 | 5.00 | 3.00 | 40 s | 5.0.1 | n1 |" in paper_sec
    assert "| ours-castex | 400M | 28.00 | — | 2.00 | 40 s | 5.0.1 | n2 |" in castex_sec
    assert "| CasTex XL+L (paper) | 4.3B+1.2B | 19.50 | 3.00 | — | 710 s | 3.3.21 |" in paper_sec
    modified = table.Row("ours-modified", protocol="paper", settings=PROTOCOLS["paper"].summary() + "; MODIFIED: view transform Standard")
    md3 = table.to_markdown([paper_row, modified])
    assert md3.count("## Protocol `paper`") == 2
    mod_sec = md3.split("## Protocol ")[2]
    assert "ours-modified" in mod_sec and "NOT comparable" in mod_sec and "(paper)" not in mod_sec
    rows = list(csv.DictReader(io.StringIO(table.to_csv([castex_row, paper_row]))))
    by = {r["method"]: r for r in rows}
    assert by["ours-castex"]["protocol"] == "castex" and by["ours-paper"]["protocol"] == "paper"
    assert float(by["ours-paper"]["KIDx1e3_deg4"]) == pytest.approx(5.0) and float(by["ours-paper"]["KIDx1e3_deg3"]) == pytest.approx(3.0)
    assert by["ours-castex"]["KIDx1e3_deg4"] == "" and by["CasTex M (paper)"]["blender"] == "3.3.21"
    assert all(r["settings"] for r in rows)


# --- the CLI refusal ----------------------------------------------------------------------------
def test_cli_paper_without_hdri_exits_2_fast(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "asset.glb").write_bytes(b"glTF")
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "castex.cli", "eval", str(run), "--protocol", "paper"],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    seconds = time.perf_counter() - t0
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: --hdri:"), res.stderr
    assert "studio_small_06_2k.hdr" in lines[0] and "Poly Haven" in lines[0] and "CC0" in lines[0]
    assert seconds < 5, f"took {seconds:.1f} s"  # measured ~1.8 s (2-core machine, under load)
    assert not (tmp_path / "castex-eval").exists() and not (run / "eval").exists()


# --- method inputs like Text2Tex's --------------------------------------------------------------
def test_eval_prepare_writes_text2tex_inputs(tmp_path, spot_obj):
    """Known answer: the public preprocessing's output is the source's triangles, centred, largest extent 1,
    with xatlas UVs in [0, 1] and no normals or materials."""
    import trimesh
    from typer.testing import CliRunner

    from castex.cli import app
    from castex.eval.prepare import PREPARED_NAME, method_inputs

    manifest = tmp_path / "manifest.csv"
    manifest.write_text(f"id,mesh,prompt\nspot cow,{spot_obj},a cow\n")
    res = CliRunner().invoke(app, ["eval-prepare", str(manifest), "-o", str(tmp_path / "prep")])
    assert res.exit_code == 0, res.output
    obj = tmp_path / "prep" / "spot_cow" / PREPARED_NAME
    text = obj.read_text()
    assert "mtllib" not in text and "usemtl" not in text and "\nvn " not in text and "\nvt " in text
    src = trimesh.load(spot_obj, force="mesh")
    got = trimesh.load(obj, force="mesh", process=False)
    assert len(got.faces) == len(src.faces)
    v = np.asarray(got.vertices)
    assert np.abs((v.max(0) + v.min(0)) / 2).max() < 1e-5 and (v.max(0) - v.min(0)).max() == pytest.approx(1.0, abs=1e-5)
    uv = np.asarray(got.visual.uv)
    assert uv.min() >= 0 and uv.max() <= 1
    rows = list(csv.DictReader(io.StringIO((tmp_path / "prep" / "manifest.csv").read_text())))
    assert rows == [{"id": "spot cow", "mesh": f"spot_cow/{PREPARED_NAME}", "prompt": "a cow"}]
    run = tmp_path / "run"
    run.mkdir()
    (run / "manifest.json").write_text(json.dumps({"inputs": {"mesh": {"path": str(obj)}}}))
    assert method_inputs(run).startswith("Text2Tex-style")
    (run / "manifest.json").write_text(json.dumps({"inputs": {"mesh": {"path": "spot.obj"}}}))
    assert method_inputs(run) == "as given (raw mesh)"


def test_pipeline_config_refuses_paper_without_hdri(sky_hdr):
    from castex.config import load_config

    with pytest.raises(ConfigError, match="studio_small_06_2k.hdr"):
        load_config("paper", ["eval.enabled=true", "eval.protocol=paper"])
    assert load_config("paper", ["eval.enabled=true", "eval.protocol=paper", f"eval.hdri={json.dumps(str(sky_hdr))}"]).eval.protocol == "paper"
