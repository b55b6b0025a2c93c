"""FID and KID between two folders of images (the protocol of DESIGN §4).

Images are composited on white (straight alpha), resized to 256² (PIL bicubic,
antialiased; or PIL Lanczos as the public CasTex code, ``resize="lanczos"``), and
embedded with InceptionV3's 2048-d pool features — the TensorFlow-compatible port
of torch-fidelity, through torchmetrics' ``NoTrainInceptionV3`` — then torchmetrics'
``FrechetInceptionDistance`` and ``KernelInceptionDistance`` compute the numbers.

Two Inception input preprocessings (``build_extractor(preprocess=...)``):
``torch-fidelity`` (torchmetrics' own: uint8, bilinear to 299, (x − 128)/128) and
``pytorch-fid`` (the public CasTex code's ``inception.py``: [0, 1], half-pixel
bilinear — ``F.interpolate(align_corners=False)``, no antialiasing — to 299, then
2x − 1), both on the same network weights.

KID's polynomial kernel k(x, y) = (γ x·y + coef0)^degree is a parameter: degree 3
(torchmetrics' default, the ``castex`` protocol) and degree 4 (the public code's
``polynomial_mmd(degree=4, gamma=None → 1/d, coef0=1)``); both are computed on the
same features and the same random subsets (``kid_degrees``).

InceptionV3 weights (``weights-inception-2015-12-05-6726825d.pth``, torch-fidelity's
conversion of the official TF weights) are looked up in this order: the
``weights`` argument (``--inception-weights``), ``$CASTEX_INCEPTION_WEIGHTS``,
torch's hub cache (``$TORCH_HOME/hub/checkpoints``, where torch-fidelity's own
download puts them), then torch-fidelity's normal download; if all fail a
:class:`ModelError` says where to put the file.

``feature_extractor="random"`` replaces InceptionV3 by a small CNN with fixed
random weights. It exists **only for tests** on machines without the weights;
every result carries an ``extractor`` field saying which network produced it,
and numbers from the random network are not comparable with anything published.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import types
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..device import resolve_device
from ..errors import InputError, ModelError
from . import require_eval_packages
from ..images import read_image
from .protocol import get_protocol

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp")
INCEPTION_FILE = "weights-inception-2015-12-05-6726825d.pth"
INCEPTION_URL = f"https://github.com/toshas/torch-fidelity/releases/download/v0.2.0/{INCEPTION_FILE}"
RANDOM_EXTRACTOR = "random-cnn (fixed random weights, seed 0; TEST ONLY - not InceptionV3, not comparable with published FID/KID)"
EXTRACTORS = ("inception", "random")
PREPROCESSINGS = ("torch-fidelity", "pytorch-fid")
RESIZES = {"bicubic": "BICUBIC", "lanczos": "LANCZOS"}


# --- images -------------------------------------------------------------------------------
def composite_on_white(img: np.ndarray) -> np.ndarray:
    """``[H, W, 3|4]`` uint8 → ``[H, W, 3]`` uint8: straight-alpha RGBA over a white background."""
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.shape[2] == 3:
        return img
    rgb = img[..., :3].astype(np.float32)
    a = img[..., 3:4].astype(np.float32) / 255.0
    return np.clip(rgb * a + 255.0 * (1.0 - a) + 0.5, 0, 255).astype(np.uint8)


def list_images(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("image folder not found", path=folder, hint="pass a folder of PNG/JPEG renders")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))
    if not files:
        raise InputError("the folder holds no images", path=folder, hint=f"expected files ending in {', '.join(IMAGE_SUFFIXES)}")
    return files


def load_image(path: Path, size: int, resize: str = "bicubic") -> np.ndarray:
    """One file → ``[size, size, 3]`` uint8, composited on white and resized (PIL ``resize``: bicubic or lanczos).

    Decoded by castex's one reader (:func:`castex.images.read_image`: pixel budget,
    OpenImageIO); 16-bit and float files are brought to 8 bits first (what the
    feature extractors see). The resize stays Pillow's: it is the protocol's (pytorch-fid).
    """
    from PIL import Image

    if resize not in RESIZES:
        raise InputError(f"unknown resize filter {resize!r}", hint=f"use one of {', '.join(RESIZES)}")

    px = read_image(Path(path))
    if px.dtype != np.uint8:
        unit = px / 65535.0 if px.dtype == np.uint16 else px.astype(np.float64)
        px = np.rint(np.clip(unit, 0.0, 1.0) * 255.0).astype(np.uint8)
    channels = px.shape[2]
    if channels in (1, 2):  # grey (+ alpha) → RGB (+ alpha)
        px = np.concatenate([np.repeat(px[..., :1], 3, axis=2), px[..., 1:2]], axis=2) if channels == 2 \
            else np.repeat(px, 3, axis=2)
    arr = composite_on_white(np.ascontiguousarray(px[..., :4]))
    if arr.shape[:2] != (size, size):
        arr = np.asarray(Image.fromarray(arr).resize((size, size), getattr(Image.Resampling, RESIZES[resize])))
    return arr


def load_folder(folder: str | Path, size: int = 256, resize: str = "bicubic") -> torch.Tensor:
    """All images of ``folder`` → ``[N, 3, size, size]`` uint8 (sorted by name)."""
    return torch.from_numpy(np.stack([load_image(p, size, resize) for p in list_images(folder)])).permute(0, 3, 1, 2).contiguous()


# --- feature extractors ---------------------------------------------------------------------
class RandomCNN(torch.nn.Module):
    """A fixed random CNN: ``[N, 3, H, W]`` uint8 → ``[N, 128]`` features. TEST ONLY.

    Four stride-2 3×3 conv layers (seeded init) with ReLU and a global average
    pool of the last two layers' responses; enough to see mean shifts and blur,
    nothing like InceptionV3's semantics.
    """

    num_features = 128

    def __init__(self, seed: int = 0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        chans = [3, 16, 32, 64, 64]
        self.convs = torch.nn.ModuleList()
        for cin, cout in zip(chans[:-1], chans[1:]):
            conv = torch.nn.Conv2d(cin, cout, 3, stride=2, padding=1)
            with torch.no_grad():
                conv.weight.copy_(torch.randn(conv.weight.shape, generator=gen) * (2.0 / (cin * 9)) ** 0.5)
                conv.bias.zero_()
            self.convs.append(conv)
        self.requires_grad_(False)
        self.eval()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(torch.float32) / 127.5 - 1.0
        pooled = []
        for i, conv in enumerate(self.convs):
            x = torch.relu(conv(x))
            if i >= 2:
                pooled.append(x.mean(dim=(2, 3)))
        return torch.cat(pooled, dim=1)


def _import_torchmetrics_image():
    """Import torchmetrics' FID/KID, working around torch-fidelity's package import of torchvision.

    torch-fidelity's ``__init__`` imports torchvision (for its datasets and its
    VGG/CLIP extractors), which InceptionV3 does not use; where torchvision is not
    installed (the PyPI wheel is a CUDA build that cannot load against a CPU-only
    torch), we register the package without running its ``__init__`` so that
    ``torch_fidelity.feature_extractor_inceptionv3`` — pure torch — imports.
    """
    if "torch_fidelity" not in sys.modules and importlib.util.find_spec("torch_fidelity") is not None:
        try:
            import torch_fidelity  # noqa: F401
        except ModuleNotFoundError as exc:
            if exc.name != "torchvision":
                raise
            spec = importlib.util.find_spec("torch_fidelity")
            pkg = types.ModuleType("torch_fidelity")
            pkg.__path__ = list(spec.submodule_search_locations or [])
            pkg.__spec__ = spec
            pkg.__file__ = spec.origin
            sys.modules["torch_fidelity"] = pkg
    from torchmetrics.image.fid import FrechetInceptionDistance, NoTrainInceptionV3
    from torchmetrics.image.kid import KernelInceptionDistance

    return FrechetInceptionDistance, KernelInceptionDistance, NoTrainInceptionV3


def find_inception_weights(weights: str | Path | None = None) -> Path | None:
    """The InceptionV3 weight file to use, or None when none is on this machine (see module doc)."""
    if weights is not None:
        path = Path(weights).expanduser()
        if not path.is_file():
            raise ModelError("InceptionV3 weight file not found", path=path,
                             hint=f"pass the torch-fidelity file {INCEPTION_FILE} (from {INCEPTION_URL})")
        return path
    if os.environ.get("CASTEX_INCEPTION_WEIGHTS"):
        return find_inception_weights(os.environ["CASTEX_INCEPTION_WEIGHTS"])
    cached = Path(torch.hub.get_dir()) / "checkpoints" / INCEPTION_FILE
    return cached if cached.is_file() else None


# The layers of torch-fidelity's InceptionV3 from its first convolution to the 2048-d pool, in order
# (FeatureExtractorInceptionV3.forward after its own resize and normalization).
_INCEPTION_LAYERS = ("Conv2d_1a_3x3", "Conv2d_2a_3x3", "Conv2d_2b_3x3", "MaxPool_1", "Conv2d_3b_1x1", "Conv2d_4a_3x3",
                     "MaxPool_2", "Mixed_5b", "Mixed_5c", "Mixed_5d", "Mixed_6a", "Mixed_6b", "Mixed_6c", "Mixed_6d",
                     "Mixed_6e", "Mixed_7a", "Mixed_7b", "Mixed_7c", "AvgPool")


def pytorch_fid_preprocess(x: torch.Tensor, size: int = 299) -> torch.Tensor:
    """``[N, 3, H, W]`` uint8 → ``[N, 3, size, size]`` float32 in [−1, 1], as pytorch-fid's InceptionV3
    (the public CasTex code's ``inception.py``): ToTensor's [0, 1], ``F.interpolate(bilinear,
    align_corners=False)`` to 299 (half-pixel centres, no antialiasing), then ``2x − 1``."""
    x = x.to(torch.float32) / 255.0
    if x.shape[-2:] != (size, size):
        x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
    return 2.0 * x - 1.0


class PytorchFidInception(torch.nn.Module):
    """torch-fidelity's InceptionV3 layers fed with :func:`pytorch_fid_preprocess`'s input:
    ``[N, 3, H, W]`` uint8 → ``[N, 2048]`` pool features.

    The public code loads pytorch-fid's ``pt_inception-2015-12-05-6726825d.pth``; that and
    torch-fidelity's ``weights-inception-2015-12-05-6726825d.pth`` are conversions of the same
    TensorFlow graph (2015-12-05), so only the preprocessing differs, and that is what this
    wrapper changes. ``preprocess`` is a parameter for the tests (torch-fidelity's own
    preprocessing must give back the wrapped network's output).
    """

    def __init__(self, inception: torch.nn.Module, preprocess=pytorch_fid_preprocess):
        super().__init__()
        self.inception = inception
        self.preprocess = preprocess

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.preprocess(x)
        for name in _INCEPTION_LAYERS:
            x = getattr(self.inception, name)(x)
        return torch.flatten(x, 1)


def build_extractor(name: str = "inception", weights: str | Path | None = None,
                    preprocess: str = "torch-fidelity") -> tuple[torch.nn.Module, str]:
    """``(module, description)``: a ``[N, 3, H, W]`` uint8 → ``[N, D]`` feature network.

    ``inception``: InceptionV3 2048-d pool features (weights as in the module doc), its input
    preprocessed the ``torch-fidelity`` or the ``pytorch-fid`` way (module doc);
    ``random``: :class:`RandomCNN` (tests only; ``preprocess`` does not apply).
    """
    if preprocess not in PREPROCESSINGS:
        raise InputError(f"unknown Inception preprocessing {preprocess!r}", hint=f"use one of {', '.join(PREPROCESSINGS)}")
    if name == "random":
        return RandomCNN(0), RANDOM_EXTRACTOR
    if name != "inception":
        raise InputError(f"unknown feature extractor {name!r}", hint=f"use one of {', '.join(EXTRACTORS)}")
    require_eval_packages("inception")
    _, _, NoTrainInceptionV3 = _import_torchmetrics_image()
    path = find_inception_weights(weights)
    try:
        net = NoTrainInceptionV3(name="inception-v3-compat", features_list=["2048"],
                                 feature_extractor_weights_path=str(path) if path else None)
    except (OSError, RuntimeError, ValueError) as exc:  # URLError is an OSError
        where = f"the file {path}" if path else f"torch-fidelity's download ({INCEPTION_URL})"
        raise ModelError(
            f"InceptionV3 weights could not be loaded from {where}: {type(exc).__name__}: {exc}",
            path=path,
            hint=(f"on a machine with internet, download {INCEPTION_URL} and pass it with --inception-weights PATH "
                  f"(or eval.inception_weights / $CASTEX_INCEPTION_WEIGHTS), or copy it to "
                  f"{Path(torch.hub.get_dir()) / 'checkpoints'}/"),
        ) from exc
    source = path if path else Path(torch.hub.get_dir()) / "checkpoints" / INCEPTION_FILE
    if preprocess == "pytorch-fid":
        return (PytorchFidInception(net),
                f"inception-v3-compat 2048-d pool, pytorch-fid preprocessing (torch-fidelity weights {source})")
    return net, f"inception-v3-compat 2048-d pool (torch-fidelity weights {source})"




@torch.no_grad()
def extract_features(images: torch.Tensor, net: torch.nn.Module, *, batch: int = 32, device: str = "auto") -> torch.Tensor:
    """``[N, 3, H, W]`` uint8 → ``[N, D]`` float64 features."""
    dev = resolve_device(device)
    net = net.to(dev)
    out = []
    for i in range(0, images.shape[0], batch):
        f = net(images[i:i + batch].to(dev))
        if isinstance(f, (tuple, list)):
            f = f[0]
        out.append(f.reshape(f.shape[0], -1).to(torch.float64).cpu())
    return torch.cat(out)


class _Precomputed(torch.nn.Module):
    """Identity 'feature network': lets torchmetrics' FID/KID take features we extracted once.

    (torchmetrics runs its feature network on every ``update``; feeding features
    through an identity avoids running InceptionV3 twice, once per metric.)
    """

    def __init__(self, num_features: int):
        super().__init__()
        self.num_features = num_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


def kid_from_features(real: torch.Tensor, fake: torch.Tensor, *, degree: int = 3, gamma: float | None = None,
                      coef0: float = 1.0, subsets: int = 100, subset_size: int = 1000, seed: int = 0) -> tuple[float, float]:
    """KID (mean, std over ``subsets`` random subsets) of ``real [N, D]`` vs ``fake [M, D]`` with the
    polynomial kernel (γ x·y + coef0)^degree, γ = 1/D when None (torchmetrics' unbiased MMD²;
    the subsets depend on ``seed`` only, so two kernels with one seed see the same subsets)."""
    _, KID, _ = _import_torchmetrics_image()
    import warnings

    subset = int(min(subset_size, real.shape[0], fake.shape[0]))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*will save all extracted features.*")
        kid = KID(feature=_Precomputed(int(real.shape[1])), subsets=subsets, subset_size=subset, degree=int(degree),
                  gamma=None if gamma is None else float(gamma), coef=float(coef0))
    kid.update(real.double(), real=True)
    kid.update(fake.double(), real=False)
    with torch.random.fork_rng(devices=[]):  # KID draws random subsets: make them reproducible
        torch.manual_seed(seed)
        kid_mean, kid_std = kid.compute()
    return float(kid_mean), float(kid_std)


def fid_kid_from_features(real: torch.Tensor, fake: torch.Tensor, *, kid_subsets: int = 100,
                          kid_subset_size: int = 1000, seed: int = 0, kid_degrees: Sequence[int] = (3,),
                          kid_gamma: float | None = None, kid_coef0: float = 1.0) -> dict:
    """FID, KID (mean) and KID std between ``real [N, D]`` and ``fake [M, D]`` features.

    ``kid``/``kid_std`` use the first of ``kid_degrees``; ``kid_by_degree`` holds every degree's
    ``{"kid", "kid_std"}`` (same features, same subsets), keyed by the degree as a string.
    """
    if real.shape[0] < 2 or fake.shape[0] < 2:
        raise InputError(f"FID/KID need at least 2 images per set (got {real.shape[0]} and {fake.shape[0]})")
    FID, _, _ = _import_torchmetrics_image()
    d = int(real.shape[1])
    fid = FID(feature=_Precomputed(d), reset_real_features=True)
    fid.set_dtype(torch.float64)
    fid.update(real.double(), real=True)
    fid.update(fake.double(), real=False)
    subset = int(min(kid_subset_size, real.shape[0], fake.shape[0]))
    if not kid_degrees:
        raise ValueError("kid_degrees is empty")
    by_degree = {}
    for degree in kid_degrees:
        mean, std = kid_from_features(real, fake, degree=degree, gamma=kid_gamma, coef0=kid_coef0,
                                      subsets=kid_subsets, subset_size=subset, seed=seed)
        by_degree[str(degree)] = {"kid": mean, "kid_std": std}
    first = by_degree[str(kid_degrees[0])]
    return {"fid": float(fid.compute()), "kid": first["kid"], "kid_std": first["kid_std"],
            "kid_degree": int(kid_degrees[0]), "kid_gamma": kid_gamma if kid_gamma is not None else 1.0 / d,
            "kid_coef0": kid_coef0, "kid_by_degree": by_degree, "kid_subset_size": subset, "kid_subsets": kid_subsets}


def fid_kid(real_dir: Path, fake_dir: Path, *, weights: Path | None = None, feature_extractor: str = "inception",
            image_size: int = 256, kid_subsets: int = 100, kid_subset_size: int = 1000,
            device: str = "auto", protocol: str = "castex") -> dict:
    """FID/KID between the images of two folders, scored the way ``protocol`` says
    (:data:`castex.eval.protocol.PROTOCOLS`: resize filter, Inception preprocessing, KID kernels).

    Returns ``{"fid", "kid", "kid_std", "kid_by_degree", "extractor", "n_real", "n_fake", "image_size", ...}``;
    ``extractor`` names the feature network (InceptionV3 with its weight file, or
    the test-only random CNN).
    """
    out = fid_kid_images(list_images(real_dir), list_images(fake_dir), weights=weights,
                         feature_extractor=feature_extractor, image_size=image_size, kid_subsets=kid_subsets,
                         kid_subset_size=kid_subset_size, device=device, protocol=protocol)
    out.update({"real_dir": str(real_dir), "fake_dir": str(fake_dir)})
    return out


def features_of_files(files: Sequence[Path], net: torch.nn.Module, *, image_size: int = 256, batch: int = 32,
                      device: str = "auto", resize: str = "bicubic") -> torch.Tensor:
    """``[N, D]`` float64 features of image files, loaded batch by batch (8200 renders need not fit in memory)."""
    if not files:
        raise InputError("no images to score")
    out = []
    for i in range(0, len(files), batch):
        chunk = np.stack([load_image(Path(p), image_size, resize) for p in files[i:i + batch]])
        out.append(extract_features(torch.from_numpy(chunk).permute(0, 3, 1, 2).contiguous(), net, batch=batch,
                                    device=device))
    return torch.cat(out)


def fid_kid_images(real: Sequence[Path], fake: Sequence[Path], *, weights: Path | None = None,
                   feature_extractor: str = "inception", image_size: int = 256, kid_subsets: int = 100,
                   kid_subset_size: int = 1000, device: str = "auto", protocol: str = "castex",
                   preprocess: str | None = None) -> dict:
    """:func:`fid_kid` over explicit lists of files (``preprocess`` None = the protocol's)."""
    if not real or not fake:
        raise InputError(f"FID/KID need images in both sets (got {len(real)} reference and {len(fake)} generated)")
    proto = get_protocol(protocol)
    net, desc = build_extractor(feature_extractor, weights, preprocess or proto.inception_preprocess)
    fr = features_of_files(real, net, image_size=image_size, device=device, resize=proto.resize)
    ff = features_of_files(fake, net, image_size=image_size, device=device, resize=proto.resize)
    out = fid_kid_from_features(fr, ff, kid_subsets=kid_subsets, kid_subset_size=kid_subset_size,
                                kid_degrees=proto.kid_degrees, kid_gamma=proto.kid_gamma, kid_coef0=proto.kid_coef0)
    out.update({"extractor": desc, "n_real": int(fr.shape[0]), "n_fake": int(ff.shape[0]), "image_size": image_size,
                "resize": proto.resize, "protocol": proto.name})
    return out


# --- metric plugins (registered in castex.plugins.builtin under kind "metric") ------------
def fid_metric(real_dir: Path, fake_dir: Path, **kwargs) -> dict:
    """Metric plugin ``fid``: ``{"fid", "extractor", "n_real", "n_fake"}`` between two image folders."""
    r = fid_kid(Path(real_dir), Path(fake_dir), **kwargs)
    return {k: r[k] for k in ("fid", "extractor", "n_real", "n_fake")}


def kid_metric(real_dir: Path, fake_dir: Path, **kwargs) -> dict:
    """Metric plugin ``kid``: ``{"kid", "kid_std", "extractor", "n_real", "n_fake"}`` (KID not scaled)."""
    r = fid_kid(Path(real_dir), Path(fake_dir), **kwargs)
    return {k: r[k] for k in ("kid", "kid_std", "extractor", "n_real", "n_fake")}
