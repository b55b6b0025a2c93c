"""`castex eval --protocol paper` without Blender: only the Blender renderer is replaced (by precomputed
RGBA renders), everything after it — view files, the paper protocol's Lanczos resize, compositing on
white, features, FID, KID with the public code's degree-4 kernel and degree 3 beside it, the table — is
castex's own, and its numbers are checked against an independent computation here.

Known answers, written in this file and not taken from castex.eval: straight-alpha PNG compositing on
white (PNG spec), Pillow's Lanczos resize to 256² (the protocol's filter), FID's closed form
|μ₁−μ₂|² + tr(Σ₁ + Σ₂ − 2(Σ₁Σ₂)^½) with scipy, and the unbiased polynomial-kernel MMD² of the public
code's ``polynomial_mmd`` (k = (x·y/d + 1)^degree) in numpy over all images (the subset size is ≥ the
set size, so every KID subset is the whole set and the estimate is exact). The reference set is given
as 16-bit PNGs (values v·257, written by a PNG encoder in this file) whose 8-bit values are known.
The feature network is castex's fixed random CNN (``--feature-extractor random``) in both
computations: it is the one shared piece, and its own fixedness is tested in test_eval_metrics.py.
"""

from __future__ import annotations

import csv
import io
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch
import trimesh
from PIL import Image
from typer.testing import CliRunner

from castex.cli import app
from castex.config import load_config
from castex.eval.metrics import RandomCNN, fid_kid_images
from castex.stages import evaluate

N = 160  # > the random CNN's 128 features, so both covariances have full rank (FID's sqrtm is well posed)
H = 48


def png16(path: Path, px8: np.ndarray) -> None:
    """``[H, W, 4]`` uint8 → a 16-bit RGBA PNG holding ``px8 · 257`` (PNG spec: big-endian samples,
    filter type 0 per row, colour type 6), written here without any image library."""
    h, w, _ = px8.shape
    rows = (px8.astype(">u2") * 257).reshape(h, w * 4)
    raw = b"".join(b"\0" + r.tobytes() for r in rows)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 6, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def disc_renders(n: int, seed: int, shift: float) -> list[np.ndarray]:
    """``n`` RGBA renders: a disc of a random colour (+ ``shift``), random centre and radius, with an
    antialiased semi-transparent rim on a transparent background (what a Cycles film render looks like)."""
    g = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:H] + 0.5
    out = []
    for _ in range(n):
        c = np.clip(g.uniform(0.1, 0.8, 3) + shift, 0, 1)
        cx, cy, r = g.uniform(16, 32), g.uniform(16, 32), g.uniform(8, 15)
        alpha = np.clip(r - np.hypot(xx - cx, yy - cy), 0.0, 1.0)  # 1 px soft edge
        shade = 0.6 + 0.4 * (yy / H)  # a vertical gradient inside the disc
        rgb = c[None, None, :] * shade[..., None]
        px = np.concatenate([rgb, alpha[..., None]], axis=-1)
        out.append(np.rint(px * 255).astype(np.uint8))
    return out


def composite_resize(px: np.ndarray, resize: str = "LANCZOS") -> np.ndarray:
    """Straight alpha over white, rounded to 8 bits, then Pillow's ``resize`` filter (the paper protocol's
    Lanczos, castex's bicubic) to 256² → ``[256, 256, 3]`` uint8."""
    rgb, a = px[..., :3].astype(np.float64), px[..., 3:4].astype(np.float64) / 255.0
    over = np.floor(rgb * a + 255.0 * (1.0 - a) + 0.5).astype(np.uint8)
    return np.asarray(Image.fromarray(over).resize((256, 256), getattr(Image.Resampling, resize)))


def features(renders: list[np.ndarray], resize: str = "LANCZOS") -> np.ndarray:
    """Random-CNN features of RGBA renders, loaded and resized as the protocol says (independently of castex)."""
    x = torch.from_numpy(np.stack([composite_resize(p, resize) for p in renders])).permute(0, 3, 1, 2).contiguous()
    with torch.no_grad():
        return RandomCNN(0)(x).double().numpy()


def fid(x: np.ndarray, y: np.ndarray) -> float:
    mu1, mu2 = x.mean(0), y.mean(0)
    s1, s2 = np.cov(x, rowvar=False), np.cov(y, rowvar=False)
    covmean = scipy.linalg.sqrtm(s1 @ s2).real
    return float(((mu1 - mu2) ** 2).sum() + np.trace(s1 + s2 - 2 * covmean))


def kid(x: np.ndarray, y: np.ndarray, degree: int) -> float:
    """The public code's polynomial_mmd (unbiased MMD², k = (x·y/d + 1)^degree) on the whole sets."""
    d, m = x.shape[1], x.shape[0]
    kxx, kyy, kxy = (((a @ b.T) / d + 1.0) ** degree for a, b in ((x, x), (y, y), (x, y)))
    return float((kxx.sum() - np.trace(kxx)) / (m * (m - 1)) + (kyy.sum() - np.trace(kyy)) / (m * (m - 1))
                 - 2.0 * kxy.mean())


@pytest.fixture(scope="module")
def paper_eval(tmp_path_factory, sky_hdr):
    root = tmp_path_factory.mktemp("paper_eval")
    run, ref = root / "method", root / "reference"
    run.mkdir()
    ref.mkdir()
    trimesh.creation.box().export(run / "asset.glb")  # what the (stubbed) renderer would have drawn
    (run / "config.yaml").write_text(load_config("paper").to_yaml())
    views = root / "views.json"
    views.write_text(json.dumps({"camera_distance": 1.4, "views": [
        {"azimuth_deg": 360.0 * i / N, "elevation_deg": 15.0 * (i % 3)} for i in range(N)]}))
    method = disc_renders(N, seed=1, shift=0.0)
    reference = disc_renders(N, seed=2, shift=0.15)  # another set: a brighter, shifted colour distribution
    for i, px in enumerate(reference):
        png16(ref / f"ref_{i:03d}.png", px)
    calls = []

    def fake_render_glb(glb, out_dir, views, *, names, protocol, role, **kw):
        """Stands in for Blender only: writes the precomputed renders where Blender would have."""
        calls.append({"protocol": protocol, "role": role, "n_views": len(views), **kw})
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        for name, px in zip(names, method):
            Image.fromarray(px).save(out_dir / name)
        return {"blender": "precomputed (test stub)", "blender_kind": "stub", "device": "cpu", "cycles": {},
                "total_s": 0.0, "render_s": [0.0] * len(names)}

    mp = pytest.MonkeyPatch()
    mp.setattr(evaluate, "render_glb", fake_render_glb)
    mp.setattr(evaluate, "blender_version", lambda cfg: "precomputed")
    out = root / "out"
    try:
        res = CliRunner().invoke(app, ["eval", str(run), "--reference", str(ref), "-o", str(out),
                                       "--protocol", "paper", "--hdri", str(sky_hdr), "--feature-extractor", "random",
                                       "--set", f"eval.views_file={views}", "--set", "eval.kid_subset_size=1000"])
    finally:
        mp.undo()
    assert res.exit_code == 0, res.output
    return {"out": out, "method": method, "reference": reference, "calls": calls, "run": run,
            "real": features(reference), "fake": features(method)}


def test_paper_protocol_reaches_the_renderer(paper_eval):
    (call,) = paper_eval["calls"]
    p = call["protocol"]
    assert (p.name, call["role"], call["n_views"]) == ("paper", "method", N)
    assert (p.view_transform, p.bounces, p.filter_width) == ("Filmic", (1, 1, 3, 3), 0.01)
    assert (p.resize, p.kid_degrees) == ("lanczos", (4, 3))


def test_paper_fid_and_kid_equal_an_independent_computation(paper_eval):
    doc = json.loads((paper_eval["out"] / "results.json").read_text())
    scores = doc["methods"][0]["scores"]
    assert doc["protocol_name"] == "paper" and scores["n_real"] == N and scores["n_fake"] == N
    assert scores["resize"] == "lanczos" and scores["kid_subset_size"] == N
    real, fake = paper_eval["real"], paper_eval["fake"]
    want_fid, want_k4, want_k3 = fid(real, fake), kid(real, fake, 4), kid(real, fake, 3)
    assert want_fid > 1e-3 and want_k4 > 1e-4  # different sets: a bug that zeroes both sides cannot pass
    assert scores["fid"] == pytest.approx(want_fid, rel=1e-5)
    assert scores["kid"] == pytest.approx(want_k4, rel=1e-6)  # the paper protocol's KID: degree 4
    assert scores["kid_by_degree"]["4"]["kid"] == pytest.approx(want_k4, rel=1e-6)
    assert scores["kid_by_degree"]["3"]["kid"] == pytest.approx(want_k3, rel=1e-6)
    assert scores["kid_std"] == pytest.approx(0.0, abs=1e-9 * want_k4)  # every subset is the whole set
    rows = list(csv.DictReader(io.StringIO((paper_eval["out"] / "results.csv").read_text())))
    ours = rows[0]
    assert ours["protocol"] == "paper" and ours["method"] == "method"
    assert float(ours["FID"]) == pytest.approx(want_fid, rel=1e-3, abs=1e-2)
    assert float(ours["KIDx1e3_deg4"]) == pytest.approx(1e3 * want_k4, rel=1e-3, abs=1e-2)


def test_the_same_renders_as_reference_score_their_closed_form(paper_eval):
    """Identical sets: FID = 0, and the unbiased KID of a set with itself is
    2·[(ΣK − tr K)/(m(m−1)) − ΣK/m²] < 0 (diagonal left out on one side only), through the same scoring."""
    from castex.eval.metrics import fid_kid_images

    files = sorted((paper_eval["run"] / "eval" / "views").glob("view_*.png"))
    assert len(files) == N
    r = fid_kid_images(files, files, feature_extractor="random", protocol="paper", kid_subset_size=N)
    x = paper_eval["fake"]
    assert abs(r["fid"]) < 1e-6 and r["kid_degree"] == 4
    assert r["kid"] == pytest.approx(kid(x, x, 4), rel=1e-6) and kid(x, x, 4) < 0


def test_paper_kid_of_a_few_16bit_renders_equals_an_independent_computation(tmp_path):
    """The paper protocol's scoring alone, cheaply (castex.eval.metrics.fid_kid_images; no CLI, no 2×160 renders):
    8 reference renders as 16-bit PNGs against 8 method renders as 8-bit PNGs. Its KID of degree 4 (the paper's,
    reported first) and of degree 3 equal the public code's polynomial_mmd over the whole sets (subset size ≥ set
    size: exact, std 0) on random-CNN features of the PNG-spec composite on white and Pillow's Lanczos resize,
    computed here. So it pins the same four things as the 160-render test above (Lanczos, degree 4 first, the
    whole set as the subset, 16-bit values brought to 8 bits without a gamma) at unit-test cost; bench/mutants.py
    kills those four bugs with it. FID needs > 128 images per set (full-rank covariances): it stays above."""
    n = 8
    method, reference = disc_renders(n, seed=1, shift=0.0), disc_renders(n, seed=2, shift=0.15)
    fake_files, real_files = [tmp_path / f"view_{i:03d}.png" for i in range(n)], [tmp_path / f"ref_{i:03d}.png" for i in range(n)]
    for px, path in zip(method, fake_files):
        Image.fromarray(px).save(path)
    for px, path in zip(reference, real_files):
        png16(path, px)
    r = fid_kid_images(real_files, fake_files, feature_extractor="random", protocol="paper", kid_subset_size=1000)
    real, fake = features(reference), features(method)
    want_k4, want_k3 = kid(real, fake, 4), kid(real, fake, 3)
    assert want_k4 > 1e-4 and want_k3 > 1e-4  # different sets: a bug that zeroes both sides cannot pass
    assert r["kid"] == pytest.approx(want_k4, rel=1e-6)  # the paper protocol's KID: degree 4
    assert r["kid_by_degree"]["4"]["kid"] == pytest.approx(want_k4, rel=1e-6)
    assert r["kid_by_degree"]["3"]["kid"] == pytest.approx(want_k3, rel=1e-6)
    assert r["kid_std"] == pytest.approx(0.0, abs=1e-9 * want_k4)  # every subset is the whole set
    assert (r["n_real"], r["n_fake"], r["kid_subset_size"], r["kid_degree"], r["resize"]) == (n, n, n, 4, "lanczos")
