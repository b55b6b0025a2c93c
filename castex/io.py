"""File helpers shared by every stage: atomic writes and content hashes.

A stage never leaves a half-written file under its final name: everything is
written to a temporary sibling and ``os.replace``-d into place, so a crash or a
SIGKILL leaves either the old file, the new file, or nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import stat
import struct
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .errors import DISK_FULL_ERRNOS, InputError, _disk_error  # noqa: F401  (both read from here too)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success move it into place.

    The temporary keeps ``path``'s suffix so libraries that pick a format from the
    extension (PIL, OpenImageIO, trimesh) still work. On any exception the
    temporary is removed and ``path`` is untouched.
    """
    path = Path(path)
    _refuse_symlinked_destination(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # mkstemp: O_CREAT|O_EXCL, so a planted name is never opened; os.replace swaps a planted symlink itself
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    except OSError as exc:
        raise _disk_error(exc, path) from None
    os.close(fd)
    tmp = Path(tmp_name)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs get the usual permissions
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        _refuse_symlinked_destination(path)  # again: a symlink can be planted while the file was being written
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
            raise _disk_error(exc, path) from None
        raise


RUN_LOCK_NAME = ".castex.lock"  # marks a run folder (-o); castex.lock.LOCK_NAME is this name


def _refuse_symlinked_destination(path: Path) -> None:
    """Refuse to write ``path`` when it, or a folder between it and its run folder (the nearest ancestor
    holding the run lock, -o), is a symlink: -o is checked for symlinks when a run starts
    (castex.validate), this catches one planted while the run goes on. Outside a run folder only ``path``
    itself is checked (symlinks above -o, like a symlinked home, are the user's own)."""
    if os.path.islink(path):
        raise InputError("is a symlink castex did not create; refusing to write through it", path=path,
                         hint="remove the symlink and run the same command again")
    chain = []
    for folder in path.parents:
        chain.append(folder)
        if os.path.lexists(folder / RUN_LOCK_NAME):
            break
    else:
        return  # not inside a run folder
    for folder in chain:
        if os.path.islink(folder):
            raise InputError(f"lies under {folder}, a symlink castex did not create; refusing to write through it",
                             path=path, hint="remove the symlink and run the same command again")


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # read once: os.umask is process-wide, not safe to toggle from threads


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "model_dump"):
        return obj.model_dump(mode="json")
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def read_json(path: str | Path) -> Any:
    """A JSON file castex (or someone) left in a run folder → its value.

    Raises what ``json.loads(Path.read_text())`` raised (``OSError``, ``ValueError``), so callers keep
    their ``except``; a FIFO/device instead of the file, or nesting deeper than :data:`MAX_JSON_DEPTH`,
    raises :class:`NotRegularJSON` — an :class:`~castex.errors.InputError` that is also a ``ValueError``.
    """
    fd, mode = _regular_fd(path)
    if fd is None:
        raise NotRegularJSON(f"is {_kind(mode)}, not a regular file", path=path,
                             hint="remove it; castex writes only regular files here")
    with os.fdopen(fd, "rb") as f:
        raw = f.read()
    try:
        return loads_json(raw.decode("utf-8"), path)
    except InputError as exc:  # the depth limit
        raise NotRegularJSON(exc.what, path=path, hint=exc.hint) from None


def gltf_json(path: str | Path) -> dict[str, Any]:
    """The JSON document of a .gltf / .glb file ({} when it cannot be read): the loader's and the asset-id reader's
    one way in (stdlib only, so castex.names can ask it on the fast path)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
        if path.suffix.lower() == ".glb":
            length, kind = struct.unpack_from("<II", raw, 12)
            if kind != 0x4E4F534A:  # "JSON"
                return {}
            doc = loads_json(raw[20:20 + length], path)
        else:
            doc = loads_json(raw, path)
    except (OSError, ValueError, struct.error):
        return {}
    return doc if isinstance(doc, dict) else {}


def read_glb_json(path: str | Path) -> dict[str, Any]:
    """The JSON chunk of a GLB file, strictly (for tests, the report and ``castex export``; not a GLB → ValueError).
    Here, not in :mod:`castex.export.glb`, so reading a GLB's extras needs neither the writer nor torch."""
    raw = Path(path).read_bytes()
    magic, _, _ = struct.unpack_from("<III", raw, 0)
    if magic != 0x46546C67:  # "glTF"
        raise ValueError(f"{path} is not a GLB file")
    length, kind = struct.unpack_from("<II", raw, 12)
    return loads_json(raw[20:20 + length].decode("utf-8"), path)


class NotRegularJSON(InputError, ValueError):
    """A JSON file castex reads back is not a regular file or is nested too deep."""


# --------------------------------------------------------------------------- hostile input
# Every file castex (or a library it calls) reads is opened here first: a FIFO, a device or a socket
# would block or stream for ever in open()/read(), so it is refused on the opened descriptor (fstat).
MAX_JSON_DEPTH = 512  # documents nested deeper are refused (Python's json recursion would fail near 1000)


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device")):
        if test(mode):
            return name
    return "not a regular file"


def open_regular(path: str | Path, *, what: str = "file", referrer: str | Path | None = None) -> int:
    """``os.open`` a file for reading → its descriptor, refused unless it is a regular file.

    Opened ``O_NONBLOCK`` (opening a FIFO with no writer would otherwise block for
    ever), then checked with ``fstat`` on the descriptor itself, so a file swapped
    for a FIFO after a ``stat`` is still caught. Raises
    :class:`~castex.errors.InputError` naming ``referrer`` (the file that named
    ``path``) or ``path``.
    """
    path = Path(path)
    subject = referrer if referrer is not None else path
    label = f"{what} {str(path)!r}: " if referrer is not None else ""
    try:
        fd, mode = _regular_fd(path)
    except FileNotFoundError:
        raise InputError(f"{label}not found", path=subject, hint="check the path") from None
    except IsADirectoryError:
        raise InputError(f"{label}is a folder, not a file", path=subject, hint="pass a file") from None
    except OSError as exc:
        raise InputError(f"{label}cannot be read ({exc.strerror})", path=subject,
                         hint="check the file and its permissions") from None
    if fd is None:
        raise InputError(f"{label}is {_kind(mode)}, not a regular file", path=subject,
                         hint="castex reads only regular files; copy the data into a file")
    return fd


def _regular_fd(path: str | Path) -> tuple[int | None, int]:
    """``os.open`` for reading (``O_NONBLOCK``: a FIFO without writer cannot block it), ``fstat`` the
    descriptor → ``(fd, mode)``, blocking again; ``fd`` None (closed) unless a regular file. Open errors raise."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        return None, mode
    os.set_blocking(fd, True)
    return fd, mode


def check_regular(path: str | Path, *, what: str = "file", referrer: str | Path | None = None) -> Path:
    """:func:`open_regular`, then close: ``path`` is (now) a readable regular file → ``path``."""
    os.close(open_regular(path, what=what, referrer=referrer))
    return Path(path)


def check_regular_if_present(path: str | Path, *, what: str = "file", referrer: str | Path | None = None) -> None:
    """Like :func:`check_regular`, but a missing file passes (the caller warns about it): for optional files
    handed to a library that opens them itself (trimesh opens an OBJ's ``mtllib`` and a glTF's image URIs)."""
    if os.path.exists(path):
        check_regular(path, what=what, referrer=referrer)


def read_regular(path: str | Path, *, what: str = "file", max_bytes: int | None = None,
                 referrer: str | Path | None = None) -> bytes:
    """The bytes of a regular file (:func:`open_regular`), refused above ``max_bytes``."""
    fd = open_regular(path, what=what, referrer=referrer)
    with os.fdopen(fd, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if max_bytes is not None and size > max_bytes:
            raise InputError(f"is {size} bytes, over castex's limit of {max_bytes} bytes for a {what}", path=path,
                             hint="split or shrink the file")
        return f.read()


def loads_json(text: str | bytes, path: str | Path | None = None, *, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """``json.loads`` with a nesting limit: deeper documents raise :class:`~castex.errors.InputError`.

    The depth is counted with a C-speed scan (brackets outside strings) before parsing,
    so a 100 000-deep document is refused in milliseconds rather than as a RecursionError.
    """
    raw = text.encode("utf-8") if isinstance(text, str) else bytes(text)
    if _json_depth(raw) > max_depth:
        raise InputError(f"JSON nested deeper than {max_depth} levels", path=path,
                         hint="castex reads JSON documents nested at most that deep; the file is corrupt or hostile")
    try:
        return json.loads(raw)
    except RecursionError:  # pragma: no cover - the scan above catches it first
        raise InputError(f"JSON nested deeper than {max_depth} levels", path=path, hint="fix the file") from None


_JSON_STRING = None


def _json_depth(raw: bytes) -> int:
    """Deepest bracket nesting of a JSON text (strings skipped); numpy cumulative sum, no Python loop per byte."""
    import re

    global _JSON_STRING
    if b"[" not in raw and b"{" not in raw:
        return 0
    if _JSON_STRING is None:
        _JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.S)
    stripped = _JSON_STRING.sub(b'""', raw)
    arr = np.frombuffer(stripped, dtype=np.uint8)
    step = (np.isin(arr, (0x5B, 0x7B)).astype(np.int32) - np.isin(arr, (0x5D, 0x7D)).astype(np.int32))
    return int(np.cumsum(step).max(initial=0))


def save_npz_atomic(path: str | Path, **arrays: np.ndarray) -> Path:
    """``np.savez`` with fixed zip timestamps: the same arrays always give the same bytes (content hashes)."""
    import io
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)
    return write_bytes_atomic(path, buf.getvalue())


def save_torch_atomic(path: str | Path, obj: Any) -> Path:
    """``torch.save`` of plain containers of tensors, atomically and byte-deterministic.

    Serialised through a buffer: ``torch.save(path)`` names the archive after the
    (random) temporary file, which would make identical tensors hash differently.
    Read back with ``torch.load(..., weights_only=True)`` only.
    """
    import io

    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return write_bytes_atomic(path, buf.getvalue())


def cache_root() -> Path:
    """castex's cache folder: ``$CASTEX_CACHE`` if set, else ``$XDG_CACHE_HOME/castex`` (``~/.cache/castex``).

    Holds ``embeddings/`` (prompt embeddings), ``models/`` (the tiny test models), the renderer's DFG table
    and prefiltered lights, and what code versions are made from (``code-imports/``, ``distributions/``:
    castex.cache). Safe to delete.
    """
    env = os.environ.get("CASTEX_CACHE")
    if env:
        return Path(env).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "castex"


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def resolve_inside(root: str | Path, name: str | Path, *, referrer: str | Path, what: str = "file") -> Path:
    """``root / name`` resolved (symlinks followed), refused unless it stays inside ``root``.

    For every path castex reads because a *file* said so (an OBJ's ``mtllib``, an
    MTL's ``map_Kd``, a glTF URI, a manifest's ``mesh``): ``..`` escapes, absolute
    paths and symlinks pointing out of ``root`` raise :class:`~castex.errors.InputError`
    naming ``referrer`` (the file that named the path).
    """
    root = Path(root).resolve()
    text = str(name)
    if "\x00" in text:
        raise InputError(f"names a {what} with a NUL byte in its path", path=referrer, hint="fix the file")
    try:
        target = (root / name).resolve()
    except (OSError, RuntimeError) as exc:  # symlink loop
        raise InputError(f"{what} {text!r} cannot be resolved ({exc})", path=referrer,
                         hint="remove the symlink loop") from None
    if target != root and root not in target.parents:
        raise InputError(
            f"{what} {text!r} points outside {root} (castex reads only files inside the folder of the file that names them)",
            path=referrer, hint=f"copy the {what} into {root} and reference it by a relative path")
    return target
