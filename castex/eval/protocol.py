"""The evaluation protocol's fixed parts: the 20 views, the environment light, and the
two named protocols (``paper`` and ``castex``, :data:`PROTOCOLS`).

The views come from ``castex/data/castex_eval_20_viewpoints.json`` (numbers re-derived from
CasTex's Blender evaluation script): elevation 0° at azimuth 45/135/225/315,
elevations 30° and 60° at every 45°, Blender Z-up azimuths from +X, camera
distance 1.4 for a unit-extent object.

The paper lit its renders with Poly Haven's ``studio_small_06_2k.hdr`` at
strength 0.7. That file is not shipped (nor reachable offline), so when no HDRI
is configured the protocol uses **castex's built-in procedural studio**
(:func:`castex.render.light.procedural_studio`, the same light castex's own
renderer uses by default), written once as a Radiance ``.hdr`` in Blender's
equirectangular orientation. Every report says which light was used; numbers
rendered under the built-in studio are not comparable with the paper's.

Lat-long orientations (derivation): castex's convention (``castex.render.light``)
is ``u_c = atan2(x, −z)/2π`` in the +Y-up glTF world; Blender's is
``u_b = ½ − atan2(Y, X)/2π`` in its Z-up world, and Blender's glTF importer maps
``(X, Y, Z) = (x, −z, y)``. Hence ``u_b = u_c + ¼``: a castex-convention map is
turned into a Blender one by rolling it a quarter turn (``W/4`` columns), or used
as-is in Blender with a +90° rotation of the environment about Z
(:data:`CASTEX_TO_BLENDER_HDRI_ROTATION_DEG`). Both put row 0 at the zenith.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import ConfigError, InputError
from ..io import atomic_path, read_json

DATA_DIR = Path(__file__).resolve().parents[1] / "data"
VIEWS_JSON = DATA_DIR / "castex_eval_20_viewpoints.json"
BUILTIN_STUDIO = "castex built-in procedural studio (castex.render.light.procedural_studio; NOT the paper's studio_small_06 HDRI)"
STUDIO_HEIGHT = 512
# Rotation of the Blender world about Z that makes a castex-convention lat-long map light
# the scene as castex's renderer does (see the module docstring).
CASTEX_TO_BLENDER_HDRI_ROTATION_DEG = 90.0


@dataclass(frozen=True)
class View:
    """One evaluation view: Blender azimuth (from +X toward +Y, Z up) and elevation, degrees."""

    azimuth_deg: float
    elevation_deg: float


def load_views(path: str | Path | None = None) -> tuple[list[View], float]:
    """The evaluation views and the camera distance (for a unit-extent object).

    Returns ``(views, distance)``; 20 views and 1.4 for the shipped file.
    """
    path = Path(path) if path is not None else VIEWS_JSON
    try:
        data = read_json(path)
        views = [View(float(v["azimuth_deg"]), float(v["elevation_deg"])) for v in data["views"]]
        distance = float(data.get("camera_distance", 1.4))
    except FileNotFoundError as exc:
        raise InputError("viewpoint file not found", path=path,
                         hint="pass an existing JSON file laid out like castex/data/castex_eval_20_viewpoints.json") from exc
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"not a usable viewpoint file ({exc})", path=path,
                         hint="expected {'camera_distance': 1.4, 'views': [{'azimuth_deg':..,'elevation_deg':..}, ...]}") from exc
    if not views:
        raise InputError("the viewpoint file lists no views", path=path)
    return views, distance


def view_names(n: int) -> list[str]:
    """File names of the ``n`` view renders: ``view_00.png`` …"""
    return [f"view_{i:02d}.png" for i in range(n)]


def castex_to_blender_latlong(img: np.ndarray) -> np.ndarray:
    """``[H, W, C]`` castex-convention lat-long map → the same light in Blender's convention.

    ``u_b = u_c + ¼`` (module docstring), i.e. a roll by ``W/4`` columns; exact when
    ``W`` is a multiple of 4.
    """
    w = img.shape[1]
    if w % 4:
        raise ValueError(f"lat-long width {w} is not a multiple of 4")
    return np.roll(img, w // 4, axis=1)


def write_hdr(path: str | Path, img: np.ndarray) -> Path:
    """Write ``[H, W, 3]`` float radiance as a Radiance ``.hdr`` file (atomically, OpenImageIO)."""
    import OpenImageIO as oiio

    img = np.ascontiguousarray(img, dtype=np.float32)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise InputError(f"OpenImageIO cannot write HDR files ({oiio.geterror()})", path=path)
        spec = oiio.ImageSpec(img.shape[1], img.shape[0], img.shape[2], oiio.FLOAT)
        if not out.open(str(tmp), spec):
            raise InputError(f"OpenImageIO could not open the file for writing ({out.geterror()})", path=path)
        ok = out.write_image(img)
        out.close()
        if not ok:
            raise InputError(f"writing the HDR failed ({out.geterror()})", path=path)
    return Path(path)


@lru_cache(maxsize=2)
def builtin_studio_blender(height: int = STUDIO_HEIGHT) -> np.ndarray:
    """``[height, 2·height, 3]`` castex's procedural studio in Blender's lat-long orientation (read-only)."""
    from ..render.light import procedural_studio  # lazy: imports torch; `castex eval` checks its protocol before anything renders

    img = castex_to_blender_latlong(procedural_studio(height).numpy())
    img.setflags(write=False)
    return img


def resolve_hdri(hdri: str | Path | None, work_dir: Path) -> tuple[Path, str]:
    """The HDRI file Blender should load, and a description for reports.

    ``hdri`` None → castex's built-in studio, written to ``work_dir/studio_builtin_<sha>.hdr``
    (named by its content; written only when absent). Otherwise the file must exist.
    """
    if hdri is None:
        img = builtin_studio_blender()
        # named by content, so renders made under an older version of the studio are not reused
        digest = hashlib.sha256(img.tobytes()).hexdigest()[:12]
        path = Path(work_dir) / f"studio_builtin_{digest}.hdr"
        if not path.is_file():
            write_hdr(path, img)
        return path, BUILTIN_STUDIO
    path = Path(hdri).expanduser()
    if not path.is_file():
        raise InputError("evaluation HDRI not found", path=path,
                         hint="set eval.hdri to an existing .hdr/.exr lat-long map, or leave it unset for the built-in studio")
    return path.resolve(), str(path.resolve())


# --- the two named protocols ------------------------------------------------------------------
# The public CasTex evaluation code (github.com/thecrazymage/CasTex @ 5f90edc5; docs/evaluation.md
# cites the line of each setting) lit its renders with this file; its git blob hash is what
# `git ls-tree` lists for objaverse_eval/assets/studio_small_06_2k.hdr there.
PAPER_HDRI_NAME = "studio_small_06_2k.hdr"
PAPER_HDRI_BLOB = "8f8b817bf345e9cc022ee2519002a99798e5f097"
PAPER_HDRI_SOURCE = "Poly Haven, CC0: https://polyhaven.com/a/studio_small_06"


@dataclass(frozen=True)
class Protocol:
    """Everything a named evaluation protocol fixes besides views, camera, light, samples and size.

    Render side (:mod:`castex.eval.blender_render` reads these from the job):
    ``view_transform``/``look`` (Blender colour management), ``bounces`` (Cycles light-path
    limits diffuse/glossy/transparent/transmission; None = Blender's defaults), ``filter_width``
    (pixels; None = Blender's 1.5 Blackman-Harris), ``method_denoiser``/``reference_denoiser``
    (``optix`` = OptiX where Cycles has an OptiX device, else OpenImageDenoise stands in and the
    report says so; ``oidn``), ``gltf_merge_vertices``/``smooth_all``/``keep_gltf_lights``
    (the import quirks). Metric side (:mod:`castex.eval.metrics`): ``resize`` (to 256² before
    the network), ``inception_preprocess`` (``torch-fidelity``: uint8, antialiased bilinear to 299,
    (x−128)/128 — as torchmetrics 1.9's NoTrainInceptionV3 does it; ``pytorch-fid``: [0, 1], half-pixel bilinear to 299,
    2x−1), and the KID polynomial kernel k(x, y) = (γ x·y + coef0)^degree with γ = 1/d for
    ``kid_gamma`` None (1/2048 on InceptionV3 pool features). ``kid_degrees``: the degrees reported,
    the first is the protocol's KID.
    """

    name: str
    description: str
    view_transform: str
    look: str
    bounces: tuple[int, int, int, int] | None
    filter_width: float | None
    method_denoiser: str
    reference_denoiser: str
    gltf_merge_vertices: bool
    smooth_all: bool
    keep_gltf_lights: bool
    resize: str
    inception_preprocess: str
    kid_degrees: tuple[int, ...]
    kid_gamma: float | None
    kid_coef0: float
    needs_hdri: bool

    def summary(self) -> str:
        """One line naming every setting (the table prints it above the protocol's rows)."""
        b = ("Blender default bounces" if self.bounces is None
             else "bounces diffuse/glossy/transparent/transmission {}/{}/{}/{}".format(*self.bounces))
        f = "pixel filter Blender default (1.5 px Blackman-Harris)" if self.filter_width is None else f"pixel filter {self.filter_width} px"
        den = {"optix": "OptiX (OIDN where no OptiX)", "oidn": "OIDN"}
        quirks = (f"glTF merge_vertices={self.gltf_merge_vertices}, smooth all={self.smooth_all}, "
                  f"GLB lights {'kept' if self.keep_gltf_lights else 'removed'}")
        kid = ", ".join(f"deg {d}" for d in self.kid_degrees)
        return (f"{self.view_transform} (look {self.look}); {b}; {f}; denoiser methods {den[self.method_denoiser]}, "
                f"reference {den[self.reference_denoiser]}; {quirks}; {self.resize} resize to 256; "
                f"{self.inception_preprocess} Inception preprocessing; KID {kid} "
                f"(gamma {'1/d' if self.kid_gamma is None else self.kid_gamma}, coef0 {self.kid_coef0:g})")

    def as_dict(self) -> dict:
        return asdict(self)


PROTOCOLS: dict[str, Protocol] = {
    "paper": Protocol(
        name="paper",
        description="the public CasTex evaluation code (objaverse_eval/, scripts/render_*frames.sh), "
                    "as far as the installed Blender allows",
        view_transform="Filmic", look="None", bounces=(1, 1, 3, 3), filter_width=0.01,
        method_denoiser="optix", reference_denoiser="oidn",
        gltf_merge_vertices=True, smooth_all=True, keep_gltf_lights=True,
        resize="lanczos", inception_preprocess="pytorch-fid",
        kid_degrees=(4, 3), kid_gamma=None, kid_coef0=1.0, needs_hdri=True,
    ),
    "castex": Protocol(
        name="castex",
        description="castex's own protocol (plain sRGB, Blender's default light paths, torchmetrics' KID)",
        view_transform="Standard", look="None", bounces=None, filter_width=None,
        method_denoiser="oidn", reference_denoiser="oidn",
        gltf_merge_vertices=False, smooth_all=False, keep_gltf_lights=False,
        resize="bicubic", inception_preprocess="torch-fidelity",
        kid_degrees=(3,), kid_gamma=None, kid_coef0=1.0, needs_hdri=False,
    ),
}


def get_protocol(name: str) -> Protocol:
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise ConfigError(f"eval.protocol: unknown protocol {name!r}; use one of {', '.join(PROTOCOLS)}") from None


def git_blob_sha1(path: str | Path) -> str:
    """``git hash-object FILE`` without git: sha1 of ``b"blob <len>\\0" + bytes``."""
    data = Path(path).read_bytes()
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def missing_paper_hdri_error() -> ConfigError:
    """The one-line refusal of ``--protocol paper`` without ``--hdri``."""
    return ConfigError(f"--hdri: --protocol paper needs the public code's light {PAPER_HDRI_NAME} ({PAPER_HDRI_SOURCE}); "
                       f"download it and pass --hdri {PAPER_HDRI_NAME}")


def check_protocol_hdri(protocol: Protocol, hdri: str | Path | None) -> str | None:
    """Refuse a protocol that needs an HDRI without one; → a warning when the file is not the public one.

    Raises :class:`ConfigError` (one line) for ``paper`` without ``hdri``; returns None when the
    file's git blob hash is :data:`PAPER_HDRI_BLOB` (or the protocol names no file).
    """
    if not protocol.needs_hdri:
        return None
    if hdri is None:
        raise missing_paper_hdri_error()
    path = Path(hdri).expanduser()
    if not path.is_file():
        raise InputError("evaluation HDRI not found", path=path, hint=f"pass the path of {PAPER_HDRI_NAME} ({PAPER_HDRI_SOURCE})")
    blob = _blob_of(str(path.resolve()), path.stat().st_size, path.stat().st_mtime_ns)
    if blob == PAPER_HDRI_BLOB:
        return None
    return (f"WARNING: HDRI {path.name} is not the public code's {PAPER_HDRI_NAME} (git blob {blob[:12]} != "
            f"{PAPER_HDRI_BLOB[:12]}); numbers are not comparable with the paper's")


@lru_cache(maxsize=16)
def _blob_of(path: str, size: int, mtime_ns: int) -> str:  # size/mtime: a changed file is hashed again
    return git_blob_sha1(path)
