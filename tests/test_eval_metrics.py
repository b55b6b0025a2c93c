"""FID/KID (castex.eval.metrics): closed forms, self-distance, blur monotonicity, weights handling.

The feature network is InceptionV3 when its weights are on this machine, else the
fixed random CNN (TEST ONLY) — each test prints which one it used.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch
from PIL import Image, ImageDraw, ImageFilter

from castex.errors import InputError, ModelError
from castex.eval import metrics as M

EXTRACTOR = "inception" if M.find_inception_weights() is not None else "random"
N_IMAGES = 24
KID_SUBSETS = 10  # fewer random subsets than the protocol's 100: these sets are small and CI is, too


def _poly_kid_self(x: torch.Tensor) -> float:
    """Closed form of the unbiased KID estimate of a set against itself (whole-set subsets):
    with k = (x.y/d + 1)^3, KID(X, X) = -(2/m) (mean_i k(x_i, x_i) - mean_{i!=j} k(x_i, x_j)) -> 0 as 1/m."""
    k = ((x @ x.T) / x.shape[1] + 1.0) ** 3
    m = x.shape[0]
    diag = float(torch.diagonal(k).sum())
    off = float(k.sum()) - diag
    return -(2.0 / m) * (diag / m - off / (m * (m - 1)))


def _shapes(n: int, size: int = 128, seed: int = 0, bg: tuple[int, int, int] = (0, 0, 0)) -> list[Image.Image]:
    """``n`` RGBA images: random coloured ellipses/rectangles on a transparent background of colour ``bg``."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        im = Image.new("RGBA", (size, size), bg + (0,))
        d = ImageDraw.Draw(im)
        for _ in range(int(rng.integers(3, 7))):
            x0, y0 = rng.integers(0, size - 24, 2)
            w, h = rng.integers(12, size // 2, 2)
            fill = tuple(int(c) for c in rng.integers(0, 256, 3)) + (255,)
            (d.ellipse if rng.random() < 0.5 else d.rectangle)([int(x0), int(y0), int(x0 + w), int(y0 + h)], fill=fill)
        out.append(im)
    return out


def _save(images: list[Image.Image], folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, im in enumerate(images):
        im.save(folder / f"img_{i:03d}.png")
    return folder


@pytest.fixture(scope="session")
def shape_sets(tmp_path_factory) -> dict[str, Path]:
    """Reference shapes, the same shapes over another (hidden) background, and blurred copies."""
    root = tmp_path_factory.mktemp("fid")
    base = _shapes(N_IMAGES, seed=1)
    sets = {"real": _save(base, root / "real"),
            "other_bg": _save(_shapes(N_IMAGES, seed=1, bg=(200, 30, 90)), root / "other_bg")}
    for sigma in (1, 2, 4, 8):  # blur the composited image: what the protocol's images look like
        blurred = []
        for im in base:
            flat = Image.alpha_composite(Image.new("RGBA", im.size, (255, 255, 255, 255)), im).convert("RGB")
            blurred.append(flat.filter(ImageFilter.GaussianBlur(sigma)))
        sets[f"blur{sigma}"] = _save(blurred, root / f"blur{sigma}")
    return sets


def test_composite_on_white_known_values():
    img = np.array([[[10, 20, 30, 0], [10, 20, 30, 255], [0, 0, 0, 128]]], dtype=np.uint8)
    out = M.composite_on_white(img)
    assert out.tolist() == [[[255, 255, 255], [10, 20, 30], [127, 127, 127]]]
    assert M.composite_on_white(img[..., :3]).tolist() == img[..., :3].tolist()
    # straight alpha, a colour at a = 128/255: c·a + 255·(1 − a), by hand 227.39 / 177.69 / 152.60 → 227 177 152
    assert M.composite_on_white(np.array([[[200, 100, 50, 128]]], np.uint8)).tolist() == [[[227, 177, 152]]]


def test_fid_matches_closed_form_on_gaussian_features():
    """FID = |mu1-mu2|^2 + tr(S1 + S2 - 2 (S1 S2)^1/2) from sample stats, computed here with scipy."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(300, 8, generator=g, dtype=torch.float64)
    b = torch.randn(300, 8, generator=g, dtype=torch.float64) * 1.5 + 0.7
    got = M.fid_kid_from_features(a, b, kid_subsets=10, kid_subset_size=100)["fid"]
    x, y = a.numpy(), b.numpy()
    s1, s2 = np.cov(x, rowvar=False), np.cov(y, rowvar=False)
    covmean = scipy.linalg.sqrtm(s1 @ s2).real
    want = float(((x.mean(0) - y.mean(0)) ** 2).sum() + np.trace(s1 + s2 - 2 * covmean))
    assert got == pytest.approx(want, rel=1e-6)


def test_kid_of_a_set_with_itself_matches_closed_form_and_vanishes_as_1_over_m():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(400, 16, generator=g, dtype=torch.float64)
    kids = []
    for m in (50, 100, 200, 400):
        r = M.fid_kid_from_features(x[:m], x[:m], kid_subsets=3, kid_subset_size=1000)
        assert r["kid"] == pytest.approx(_poly_kid_self(x[:m]), rel=1e-9)
        assert r["kid_std"] == pytest.approx(0.0, abs=1e-12)
        assert abs(r["fid"]) < 1e-8
        kids.append(abs(r["kid"]))
    assert kids[-1] < kids[0] / 6  # ~1/m: 8x more samples, at least 6x smaller
    # independent samples of another distribution are far away
    y = torch.randn(400, 16, generator=g, dtype=torch.float64) + 1.0
    assert M.fid_kid_from_features(x, y, kid_subsets=3)["kid"] > 100 * kids[-1]


def test_fid_kid_folder_against_itself_is_zero(shape_sets):
    r = M.fid_kid(shape_sets["real"], shape_sets["real"], feature_extractor=EXTRACTOR, kid_subsets=KID_SUBSETS)
    blurred = M.fid_kid(shape_sets["real"], shape_sets["blur8"], feature_extractor=EXTRACTOR, kid_subsets=KID_SUBSETS)
    print(f"extractor: {r['extractor']}\nFID(self)={r['fid']:.3g} KID(self)={r['kid']:.3g}; "
          f"blur 8: FID={blurred['fid']:.3g} KID={blurred['kid']:.3g}")
    assert r["n_real"] == r["n_fake"] == N_IMAGES and r["image_size"] == 256
    assert (EXTRACTOR == "random") == r["extractor"].startswith("random-cnn")
    assert abs(r["fid"]) < 1e-6 + 1e-4 * blurred["fid"]
    net, _ = M.build_extractor(EXTRACTOR)
    feats = M.extract_features(M.load_folder(shape_sets["real"]), net)
    assert r["kid"] == pytest.approx(_poly_kid_self(feats), rel=1e-6, abs=1e-12)
    assert abs(r["kid"]) < blurred["kid"]


def test_compositing_hides_the_transparent_background(shape_sets):
    """Same shapes, different RGB under alpha = 0: after compositing on white the sets are identical."""
    r = M.fid_kid(shape_sets["real"], shape_sets["other_bg"], feature_extractor=EXTRACTOR, kid_subsets=KID_SUBSETS)
    assert abs(r["fid"]) < 1e-6


def test_fid_grows_monotonically_with_blur(shape_sets):
    fids, kids = [], []
    for s in (1, 2, 4, 8):
        r = M.fid_kid(shape_sets["real"], shape_sets[f"blur{s}"], feature_extractor=EXTRACTOR, kid_subsets=KID_SUBSETS)
        fids.append(r["fid"])
        kids.append(r["kid"])
    print(f"extractor: {r['extractor']}\nFID vs blur sigma 1,2,4,8: {fids}\nKID: {kids}")
    assert all(b > a for a, b in zip(fids, fids[1:])), fids
    assert fids[0] > 0
    assert kids[-1] > kids[0]


def test_random_extractor_is_fixed():
    imgs = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8)
    a = M.extract_features(imgs, M.RandomCNN(0))
    b = M.extract_features(imgs, M.RandomCNN(0))
    assert a.shape == (3, M.RandomCNN.num_features)
    assert torch.equal(a, b)


def test_inception_code_path_with_a_weights_file(tmp_path, monkeypatch):
    """The real InceptionV3 loading path, fed a file of random weights of the right architecture."""
    FID, KID, NoTrain = M._import_torchmetrics_image()
    import torch_fidelity.feature_extractor_inceptionv3 as fe

    with monkeypatch.context() as mp:  # build an architecture-shaped state dict without any download
        mp.setattr(fe, "load_state_dict_from_url", lambda *a, **k: {})
        mp.setattr(torch.nn.Module, "load_state_dict", lambda self, sd, *a, **k: None)
        net = NoTrain(name="inception-v3-compat", features_list=["2048"])
    torch.manual_seed(0)
    for m in net.modules():  # He init keeps activations alive through the 94 conv layers
        if isinstance(m, torch.nn.Conv2d):
            torch.nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
    weights = tmp_path / "random-inception.pth"
    torch.save(net.state_dict(), weights)

    # InceptionV3 at 299² costs seconds per image on this CPU, and FID on 2048-d features an
    # eigen-decomposition of a 2048² matrix (~25 s here): the FID arithmetic is checked above on
    # small features; here, that the weights file is what gets loaded and yields 2048-d features.
    net2, desc = M.build_extractor("inception", weights)
    assert desc.startswith("inception-v3") and str(weights) in desc
    assert torch.equal(net2.Conv2d_1a_3x3.conv.weight, net.Conv2d_1a_3x3.conv.weight)
    files = M.list_images(_save(_shapes(2, size=64, seed=3), tmp_path / "a"))
    feats = M.features_of_files(files, net2, image_size=64)
    assert feats.shape == (2, 2048) and torch.isfinite(feats).all()
    assert not torch.equal(feats[0], feats[1]) and feats.abs().sum() > 0


def test_missing_inception_weights_is_a_clear_model_error(tmp_path, no_inception_weights):
    no_inception_weights()
    assert M.find_inception_weights() is None
    with pytest.raises(ModelError, match="--inception-weights"):
        M.build_extractor("inception")
    with pytest.raises(ModelError, match="not found"):
        M.build_extractor("inception", tmp_path / "nope.pth")


def test_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="not found"):
        M.fid_kid(tmp_path / "missing", tmp_path, feature_extractor="random")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no images"):
        M.fid_kid(tmp_path / "empty", tmp_path / "empty", feature_extractor="random")
    with pytest.raises(InputError, match="unknown feature extractor"):
        M.build_extractor("vgg")
