"""Reading image files someone else made: OpenImageIO, the file's own precision, a pixel budget.

The one image reader of castex. Every image castex reads — MTL maps, glTF
images (embedded or linked), ``refine --diffuse``, map folders given to
``castex render`` — goes through :func:`read_image`, which

1. opens the file with OpenImageIO, which parses the header only;
2. compares the header's width × height with the pixel budget *before* decoding
   (a 1 KB PNG can claim 60000² pixels: a decompression bomb of ~10 GB);
3. decodes in the file's own precision: ``uint8`` (8-bit PNG/JPEG/TIFF),
   ``uint16`` (16-bit PNG/TIFF), ``float32`` (EXR half or float, float TIFF; half
   → float32 is exact). Other integer types are read as float32 in [0, 1].

Pixels are returned as stored: no colour conversion (sRGB stays sRGB-encoded,
EXR stays linear), alpha *unassociated* (OpenImageIO would premultiply PNG
alpha otherwise). Images held in memory (a GLB's embedded PNG) are written to a
file in a private temporary folder first: the OpenImageIO Python binding has no
memory reader.

The budget is ``CASTEX_MAX_IMAGE_PIXELS`` (default 16384², the largest texture
castex writes is 8192²).

Every PNG/EXR castex *writes* (texture maps, stage previews, the contact sheet)
goes through :func:`write_image` (OpenImageIO, atomic). The turntable GIF is the
one exception: it is written by imageio, because OpenImageIO's GIF output needs a
giflib build that the PyPI wheel does not promise.
"""

from __future__ import annotations

import os
import re
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import InputError
from .io import atomic_path, check_regular

DEFAULT_MAX_IMAGE_PIXELS = 16384 * 16384


class ImageTooLarge(InputError):
    """An image header claims more pixels than the decoding budget."""


def max_image_pixels() -> int:
    """The pixel budget: ``$CASTEX_MAX_IMAGE_PIXELS`` or 16384²."""
    raw = os.environ.get("CASTEX_MAX_IMAGE_PIXELS")
    if not raw:
        return DEFAULT_MAX_IMAGE_PIXELS
    try:
        value = int(raw)
        if value < 1:
            raise ValueError
    except ValueError:
        raise InputError(f"must be a positive number of pixels, not {raw!r}", path=None,
                         hint="e.g. CASTEX_MAX_IMAGE_PIXELS=268435456 (16384²)", setting="CASTEX_MAX_IMAGE_PIXELS") from None
    return value


def _is_bytes(source) -> bool:
    return isinstance(source, (bytes, bytearray, memoryview))


def _name(source, name) -> Path | str:
    """What errors call the image: ``name``, else the file, else "image in memory"."""
    if name is not None:
        return name
    return "image in memory" if _is_bytes(source) else Path(source)


_MAGIC = ((b"\x89PNG", ".png"), (b"\xff\xd8\xff", ".jpg"), (b"\x76\x2f\x31\x01", ".exr"),
          (b"II*\x00", ".tif"), (b"MM\x00*", ".tif"), (b"RIFF", ".webp"))


@contextmanager
def _as_file(source: Path | bytes, name: Path | str) -> Iterator[Path]:
    """A path OpenImageIO can open: the file itself, or the bytes in a private temporary folder."""
    if not _is_bytes(source):
        source = Path(source)
        if not source.exists():
            raise InputError("image not found", path=name, hint="check the path")
        check_regular(source, what="image")  # a FIFO would block OpenImageIO's open for ever
        yield source
        return
    with tempfile.TemporaryDirectory(prefix="castex-image-") as tmp:
        data = bytes(source)
        # the extension picks the reader whose errors OpenImageIO reports (unknown: it tries every reader)
        path = Path(tmp) / ("image" + next((ext for magic, ext in _MAGIC if data.startswith(magic)), ""))
        path.write_bytes(data)
        yield path


@contextmanager
def _open(source: Path | bytes, name: Path | str):
    """An open ``oiio.ImageInput`` (header parsed, nothing decoded)."""
    import OpenImageIO as oiio

    with _as_file(source, name) as path:
        config = oiio.ImageSpec()
        config.attribute("oiio:UnassociatedAlpha", 1)  # pixels as stored, never premultiplied
        inp = oiio.ImageInput.open(str(path), config)
        if inp is None:
            detail = _one_line(oiio.geterror()) or "unknown format"
            if "header claims" in detail:  # OpenImageIO's own size-vs-file check fired first
                raise ImageTooLarge(f"image {detail[detail.index('header claims'):]}: refused before decoding, "
                                    f"like any image over the decoding budget of {max_image_pixels()} pixels",
                                    path=name, hint="the file is corrupt or a decompression bomb; re-export it")
            if any(w in detail for w in ("claimed to be", "may not exceed", "exceeds the")):  # OpenImageIO's own limits
                raise ImageTooLarge(f"image header claims more pixels than OpenImageIO will decode ({detail}): refused "
                                    f"before decoding (castex's decoding budget: {max_image_pixels()} pixels)",
                                    path=name, hint="the file is corrupt or a decompression bomb; re-export it smaller")
            cut = any(w in detail.lower() for w in ("end of file", "truncated", "premature"))
            raise InputError(f"is not a readable image ({detail})", path=name,
                             hint="the file is probably truncated; re-export it" if cut
                             else "re-export it as PNG, JPEG, TIFF or EXR")
        try:
            _check_png_claim(inp, path, name)
            yield inp
        finally:
            inp.close()


# deflate's best case is ~1032:1 (RFC 1951: a 258-byte match per 2-bit code), so a PNG's compressed data
# cannot be smaller than its decoded scanlines / 1032: a 100-byte file claiming 16384² is a bomb or truncated
PNG_MAX_RATIO = 1032


def _check_png_claim(inp, path: Path, name: Path | str) -> None:
    if inp.format_name() != "png":
        return
    spec = inp.spec()
    depth = 2 if str(spec.format) in ("uint16", "int16") else 1
    raw = spec.height * (spec.width * spec.nchannels * depth + 1)  # +1: the filter byte of each row
    size = path.stat().st_size
    if size * PNG_MAX_RATIO < raw:
        raise ImageTooLarge(f"PNG header claims {spec.width}×{spec.height} pixels, but the file holds only {size} bytes "
                            f"(at least {raw // PNG_MAX_RATIO} needed): refused before decoding", path=name,
                            hint="the file is truncated or a decompression bomb; re-export it")


def _one_line(message: str) -> str:
    """OpenImageIO's (often multi-line) error as one line, without the temporary file's name."""
    lines = [ln.strip() for ln in message.strip().splitlines() if ln.strip()]
    text = "; ".join(dict.fromkeys(lines))
    return re.sub(r'"?/[^"]*castex-image-[^"/]*/image"?', "the image", text)


def _check_budget(size: tuple[int, int], name: Path | str) -> None:
    width, height = size
    budget = max_image_pixels()
    if width * height > budget:
        raise ImageTooLarge(
            f"image header claims {width}×{height} pixels, over the decoding budget of {budget} pixels",
            path=name, hint="downscale the image, or raise CASTEX_MAX_IMAGE_PIXELS if it is genuine")


def _checked_spec(inp, name: Path | str):
    spec = inp.spec()
    if spec.width < 1 or spec.height < 1 or spec.nchannels < 1:
        raise InputError(f"is not a readable image (header claims {spec.width}×{spec.height}×{spec.nchannels})",
                         path=name, hint="re-export it")
    _check_budget((spec.width, spec.height), name)
    return spec


def check_image(source: Path | bytes, name: Path | str | None = None) -> tuple[int, int]:
    """Header-only check of an image file or bytes → ``(width, height)``; raises :class:`InputError`."""
    name = _name(source, name)
    with _open(source, name) as inp:
        spec = _checked_spec(inp, name)
        return int(spec.width), int(spec.height)


def check_budget_only(source: Path | bytes, name: Path | str | None = None) -> None:
    """Refuse an image over the pixel budget; leave unreadable ones to the reader (which warns)."""
    try:
        check_image(source, name)
    except ImageTooLarge:
        raise
    except InputError:
        pass


def read_image(source: Path | str | bytes, name: Path | str | None = None) -> np.ndarray:
    """Decode an image file (or bytes) within the pixel budget → ``[H, W, C]`` pixels as stored.

    dtype: ``uint8`` / ``uint16`` for 8- / 16-bit files, ``float32`` for half and
    float files (and any other integer type, scaled to [0, 1]).
    """
    import OpenImageIO as oiio

    source = source if _is_bytes(source) else Path(source)
    name = _name(source, name)
    with _open(source, name) as inp:
        spec = _checked_spec(inp, name)
        fmt = spec.format
        if fmt == oiio.UINT8:
            want = oiio.UINT8
        elif fmt == oiio.UINT16:
            want = oiio.UINT16
        else:
            want = oiio.FLOAT
        data = inp.read_image(0, 0, 0, spec.nchannels, want)
        if data is None:  # a good header with truncated / corrupt data after it
            raise InputError(f"is not a readable image ({_one_line(inp.geterror()) or 'decoding failed'})", path=name,
                             hint="the file is probably truncated; re-export it")
    return np.ascontiguousarray(np.asarray(data).reshape(spec.height, spec.width, spec.nchannels))


def to_unit(pixels: np.ndarray) -> np.ndarray:
    """``[H, W, C]`` uint8 / uint16 / float pixels → float32 in the file's scale ([0, 1] for integers)."""
    if pixels.dtype.kind == "u":
        return pixels.astype(np.float32) / np.float32(np.iinfo(pixels.dtype).max)
    return pixels.astype(np.float32)


def rgb(pixels: np.ndarray) -> np.ndarray:
    """The first three channels of ``[H, W, C]`` pixels; grey (C = 1 or 2: grey + alpha) repeated to RGB."""
    if pixels.shape[2] >= 3:
        return pixels[..., :3]
    return np.repeat(pixels[..., :1], 3, axis=2)


def resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``[H, W, C]`` float image → ``[h, w, C]`` float32 with OpenImageIO's filtered resize.

    ``size`` is ``(h, w)``. The default filter (Lanczos-3 when shrinking,
    Blackman-Harris when growing) is OpenImageIO's choice; done in float so 16-bit
    and float inputs keep their precision.
    """
    import OpenImageIO as oiio

    h, w = int(size[0]), int(size[1])
    image = np.ascontiguousarray(image, dtype=np.float32)
    if image.shape[:2] == (h, w):
        return image.copy()
    src = oiio.ImageBuf(image)
    out = oiio.ImageBufAlgo.resize(src, roi=oiio.ROI(0, w, 0, h, 0, 1, 0, image.shape[2]))
    if out.has_error:
        raise ValueError(f"resize failed: {out.geterror()}")
    return np.asarray(out.get_pixels(oiio.FLOAT)).reshape(h, w, image.shape[2])


def write_image(path: str | Path, pixels: np.ndarray, *, color: bool = False) -> Path:
    """Write ``[H, W, C]`` uint8 / uint16 (PNG) or float (EXR, stored as half) atomically.

    ``color`` marks base colour: a PNG is tagged sRGB, an EXR linear Rec.709; data
    maps get no colour tag (OpenImageIO's "data" colour space writes no PNG chunk).
    """
    import OpenImageIO as oiio

    path = Path(path)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    h, w, c = pixels.shape
    if path.suffix.lower() == ".exr":
        fmt, data = oiio.HALF, np.ascontiguousarray(pixels, dtype=np.float32)
    elif pixels.dtype == np.uint8:
        fmt, data = oiio.UINT8, np.ascontiguousarray(pixels)
    elif pixels.dtype == np.uint16:
        fmt, data = oiio.UINT16, np.ascontiguousarray(pixels)
    else:
        raise ValueError(f"PNG pixels must be uint8 or uint16, got {pixels.dtype}")
    spec = oiio.ImageSpec(w, h, c, fmt)
    if c == 4:  # a 4th channel is data (smoothness), not alpha: without this OIIO un-premultiplies RGB by it
        spec.attribute("oiio:UnassociatedAlpha", 1)
    if path.suffix.lower() == ".exr":
        spec.attribute("oiio:ColorSpace", "lin_rec709_scene" if color else "data")
        spec.attribute("compression", "zip")
    else:
        spec.attribute("oiio:ColorSpace", "srgb_rec709_scene" if color else "data")
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise InputError(f"OpenImageIO cannot write this format: {oiio.geterror()}", path=path)
        ok = out.open(str(tmp), spec) and out.write_image(data)
        out.close()
        if not ok:
            raise InputError(f"could not write image: {out.geterror()}", path=path)
    return path
