"""castex's one cache mechanism: keys that cannot go stale, and the machine cache.

Every cached thing — a DAG stage's outputs in a run folder (flows/tasks.py), the
DFG table, prefiltered lights, prompt embeddings, the tiny test models under
:func:`castex.io.cache_root` — is found by a key made here, from:

- what it is (a stage name / cache kind) and its parameters (canonical JSON);
- a **code version**: the source of every castex / flows module the producer
  imports, found by reading the ``import`` statements of its modules
  transitively (:func:`module_closure`) — editing any of them changes the key;
- the versions of the third-party distributions those modules import;
- content hashes of the files it reads (the caller passes them in).

Entries are read with safe loaders only (JSON, safetensors, ``torch.load``
with ``weights_only=True``); an entry that does not load is rebuilt, never
trusted, and never unpickled.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import json
import logging
import os
import sys
import threading
import time
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterable, TypeVar

from .io import cache_root, read_json, sha256_file, write_json_atomic
from .errors import ConfigError

log = logging.getLogger(__name__)
T = TypeVar("T")
# CPython 3.11's ast.parse is not thread-safe: two threads parsing at once (a threaded library
# run computing stage keys) raised "SystemError: AST constructor recursion depth mismatch" here.
_AST_LOCK = threading.Lock()

OWN_PACKAGES = ("castex", "castex_flows")


def digest(obj: Any) -> str:
    """sha256 of the canonical JSON of ``obj`` (sorted keys; tuples as lists)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str, separators=(",", ":")).encode()).hexdigest()


# --- code versions -----------------------------------------------------------------
@lru_cache(maxsize=None)
def _package_root(top: str) -> Path | None:
    spec = importlib.util.find_spec(top)
    if spec is None or not spec.submodule_search_locations:
        return None
    if top == "castex_flows":  # a checkout's castex_flows/ only points at flows/ (its __path__); importing it is cheap
        return Path(list(importlib.import_module(top).__path__)[0])
    return Path(list(spec.submodule_search_locations)[0])


def module_file(name: str) -> Path | None:
    """The source file of an own (castex / flows) module or package, without importing it."""
    top, *rest = name.split(".")
    root = _package_root(top) if top in OWN_PACKAGES else None
    if root is None:
        return None
    base = root.joinpath(*rest)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imports(name: str, path: Path) -> tuple[frozenset[str], frozenset[str]]:
    """(own modules, third-party top-level names) imported anywhere in ``path`` (function bodies too)."""
    return _parsed_imports(name, str(path), path.read_text(encoding="utf-8"))


# Keyed by the source text itself, so an edited module is parsed again: each stage's code version walks
# an overlapping closure, and parsing every module once per stage cost ≈ 5.5 CPU-s of a cached rerun's 28
# (py-spy, 2-core box); parsed once per process it is ≈ 0.4 s, and read back from the machine cache
# (:func:`_import_statements`) ≈ 0.02 s.
@lru_cache(maxsize=None)
def _parsed_imports(name: str, path: str, source: str) -> tuple[frozenset[str], frozenset[str]]:
    own: set[str] = set()
    other: set[str] = set()

    def add(mod: str) -> None:
        top = mod.split(".")[0]
        if top in OWN_PACKAGES:
            if module_file(mod) is not None:
                own.add(mod)
        elif top and top not in sys.stdlib_module_names:
            other.add(top)

    for mod, names in _import_statements(name, path, source):
        add(mod)
        for alias in names or ():  # `from . import x`: x may be a module
            if module_file(f"{mod}.{alias}") is not None:
                own.add(f"{mod}.{alias}")
    return frozenset(own), frozenset(other)


IMPORTS_KIND = "code-imports"


def _import_statements(name: str, path: str, source: str) -> list[tuple[str, list[str] | None]]:
    """Every import statement of ``source`` as ``(module, None)`` (``import a.b``) or ``(module, [names])``
    (``from module import names``, relative imports resolved against ``name``), in source order.

    What the source says, nothing about the file system: so it is kept in the machine cache under the
    hash of the module's name and source text (a parse of ~130 modules is ≈ 0.4 CPU-s of every castex
    process) and read back only as this exact shape; anything else is parsed again."""
    is_package = path.endswith("__init__.py")
    entry = cache_root() / IMPORTS_KIND / (digest({"name": name, "package": is_package, "source": hashlib.sha256(
        source.encode("utf-8")).hexdigest(), "python": list(sys.version_info[:2])})[:32] + ".json")
    try:
        stored = read_json(entry)
        if isinstance(stored, list) and all(
                isinstance(row, list) and len(row) == 2 and isinstance(row[0], str)
                and (row[1] is None or (isinstance(row[1], list) and all(isinstance(n, str) for n in row[1])))
                for row in stored):
            return [(mod, names) for mod, names in stored]
    except (OSError, ValueError):
        pass  # not there yet (or not one castex wrote): parse
    for attempt in range(5):
        try:
            with _AST_LOCK:
                tree = ast.parse(source, filename=path)
            break
        except SystemError:
            # the same race with a compile() the lock cannot cover: another thread importing a module from
            # source (measured: prepare_light failed so while encode_prompt imported). Parsing is deterministic.
            if attempt == 4:
                raise
            time.sleep(0.05 * (attempt + 1))
    package = name if is_package else name.rpartition(".")[0]
    rows: list[tuple[str, list[str] | None]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            rows += [(alias.name, None) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            rows.append((mod, [alias.name for alias in node.names]))
    try:
        write_json_atomic(entry, [[mod, names] for mod, names in rows])
    except OSError as exc:  # a read-only cache only means parsing again next time
        log.debug("cannot write cache entry %s: %s", entry, exc)
    return rows


def _with_parents(name: str) -> list[str]:
    """Importing ``a.b.c`` runs ``a/__init__`` and ``a/b/__init__`` too."""
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


@lru_cache(maxsize=None)
def module_closure(roots: tuple[str, ...]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(own modules, third-party top-level imports) reachable from ``roots`` through imports.

    A root that is a package (``castex.guidance``) brings every module inside it.
    """
    todo: list[str] = []
    for r in roots:
        f = module_file(r)
        if f is None:
            raise ValueError(f"no castex/flows module named {r!r}")
        todo.append(r)
        if f.name == "__init__.py":
            todo += [f"{r}.{p.stem}" for p in sorted(f.parent.glob("*.py")) if p.stem != "__init__"]
    seen: set[str] = set()
    third: set[str] = set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        own, other = _imports(name, module_file(name))
        third |= other
        todo += [m for o in own for m in _with_parents(o) if m not in seen]
        todo += [m for m in _with_parents(name) if m not in seen]
    return tuple(sorted(seen)), tuple(sorted(third))


DISTRIBUTIONS_KIND = "distributions"


@lru_cache(maxsize=1)
def _distributions() -> dict[str, list[str]]:
    """:func:`importlib.metadata.packages_distributions` (≈ 0.25 CPU-s: it reads every installed
    distribution's metadata and file list), kept in the machine cache under what it is made from: the
    ``.dist-info`` / ``.egg-info`` entries of each ``sys.path`` folder, in order, with their modification
    times (installing, upgrading or removing a distribution creates or removes one; its name holds the
    version). Folders without any (a checkout, the working directory) do not change the key."""
    places = []
    for entry in sys.path:
        try:
            with os.scandir(entry or ".") as found:
                infos = sorted([e.name, e.stat().st_mtime_ns] for e in found
                               if e.name.endswith((".dist-info", ".egg-info")))
        except OSError:
            continue  # not a folder (a zip, a missing path): importlib.metadata finds nothing there either
        if infos:
            places.append([entry, infos])
    path = cache_root() / DISTRIBUTIONS_KIND / (digest({"path": places, "executable": sys.executable,
                                                         "python": list(sys.version_info)})[:32] + ".json")
    try:
        stored = read_json(path)
        if isinstance(stored, dict) and all(isinstance(k, str) and isinstance(v, list) and
                                            all(isinstance(d, str) for d in v) for k, v in stored.items()):
            return stored
    except (OSError, ValueError):
        pass  # not there yet (or not one castex wrote): read the distributions
    found = metadata.packages_distributions()
    try:
        write_json_atomic(path, found)
    except OSError as exc:
        log.debug("cannot write cache entry %s: %s", path, exc)
    return found


def package_versions(import_names: Iterable[str]) -> dict[str, str]:
    """``{distribution: version}`` of the distributions providing these top-level imports."""
    out: dict[str, str] = {}
    for name in import_names:
        for dist in _distributions().get(name, []):
            version = _version(dist)
            if version is not None:
                out[dist] = version
    return dict(sorted(out.items()))


@lru_cache(maxsize=None)
def _version(dist: str) -> str | None:
    """``metadata.version(dist)`` (None: not installed), once per process: it parses the distribution's
    METADATA, and every stage key and plugin identity asks again for the same few distributions."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


@lru_cache(maxsize=None)
def code_version(roots: tuple[str, ...]) -> str:
    """Hash of the source of every own module reachable from ``roots`` + third-party versions."""
    own, third = module_closure(tuple(sorted(roots)))
    h = hashlib.sha256()
    for name in own:
        h.update(name.encode() + b"\0" + module_file(name).read_bytes() + b"\0")
    h.update(json.dumps(package_versions(third), sort_keys=True).encode())
    return h.hexdigest()[:20]


def object_version(obj: Any) -> dict[str, str]:
    """Identity of a plugin implementation: its module's code version, or its distribution's version."""
    module = getattr(obj, "__castex_module__", None) or getattr(obj, "__module__", None) or ""
    if module.split(".")[0] in OWN_PACKAGES and module_file(module) is not None:
        return {"module": module, "code": code_version((module,))}
    top = module.split(".")[0]
    code_file = getattr(getattr(obj, "__code__", None), "co_filename", None)
    if top == "__main__" or (code_file is not None and not Path(code_file).is_file()):  # a script, notebook, exec
        return {"module": module, "source": _defined_in_script(obj)}
    out = {"module": module, **package_versions([top])}
    spec = importlib.util.find_spec(top) if top else None
    if spec is not None and spec.origin and Path(spec.origin).is_file():  # a plugin edited in place
        out["source"] = sha256_file(spec.origin)
    return out


def _defined_in_script(obj: Any) -> str:
    """Hash of the source of a plugin defined in a script or notebook (``__main__``, no module file to hash)."""
    import inspect

    try:
        return hashlib.sha256(inspect.getsource(obj).encode()).hexdigest()[:20]
    except (OSError, TypeError):
        raise ConfigError(f"plugin {getattr(obj, '__qualname__', obj)!r} was defined where Python keeps no source "
                          "(an interactive prompt or exec), so castex cannot tell when it changes",
                          hint="define it in a .py file or a notebook cell, or in a module you import") from None


# --- model weights -------------------------------------------------------------------
def folder_identity(folder: str | Path) -> str:
    """Hash of the relative names and sizes of every file under ``folder`` (weights are large)."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        return f"missing:{folder}"
    rows = sorted((p.relative_to(folder).as_posix(), p.stat().st_size) for p in folder.rglob("*") if p.is_file())
    return "files:" + digest(rows)[:20]


def hf_revision(model_id: str) -> str:
    """The commit of ``model_id`` in the local Hugging Face cache (refs/main), or ``unresolved``."""
    import os

    hub = Path(os.environ.get("HF_HUB_CACHE") or Path(os.environ.get("HF_HOME") or Path.home() / ".cache" /
                                                       "huggingface") / "hub")
    ref = hub / f"models--{model_id.replace('/', '--')}" / "refs" / "main"
    try:
        return "hf:" + ref.read_text().strip()
    except OSError:
        return "unresolved"


def weights_identity(model_id: str, model_path: str | None) -> dict[str, str]:
    """What identifies the weights a guidance model loads: a local folder's files, else the HF revision."""
    if model_path:
        return {"model_path": str(model_path), "weights": folder_identity(model_path)}
    return {"model_id": model_id, "weights": hf_revision(model_id)}


# --- the machine cache ------------------------------------------------------------------
def entry_path(kind: str, params: dict[str, Any], code: tuple[str, ...], *, suffix: str,
               root: Path | None = None) -> Path:
    """Where the machine-cache entry for ``params`` lives: ``(root or cache_root()/kind)/<key><suffix>``.

    The key covers ``params`` and the code version of the modules in ``code``.
    """
    key = digest({"kind": kind, "params": params, "code": code_version(tuple(sorted(code)))})[:24]
    return (Path(root) if root is not None else cache_root() / kind) / f"{key}{suffix}"


def load_or_build(path: Path, compute: Callable[[], T], save: Callable[[T, Path], Any],
                  load: Callable[[Path], T]) -> tuple[T, bool]:
    """(value, hit): ``load(path)`` if that works, else ``compute()`` saved to ``path``.

    ``load`` must be a safe loader that raises on anything it did not write (the
    entry is then deleted and rebuilt). A read-only cache folder only means
    nothing is kept. Threads of one process asking for the same entry at once
    compute it once: the others wait and load what the first saved (a batch's
    first two assets both missed the prefiltered light and built it twice).
    """
    key = str(path)
    with _ENTRY_LOCKS_GUARD:
        entry = _ENTRY_LOCKS.setdefault(key, [threading.Lock(), 0])
        entry[1] += 1
    try:
        with entry[0]:
            return _load_or_build(path, compute, save, load)
    finally:
        with _ENTRY_LOCKS_GUARD:
            entry[1] -= 1
            if not entry[1]:  # nobody waits on it: a long-lived worker keeps no lock per prompt it ever saw
                del _ENTRY_LOCKS[key]


_ENTRY_LOCKS: dict[str, list] = {}  # cache entry path -> [its lock, threads holding or waiting for it]
_ENTRY_LOCKS_GUARD = threading.Lock()


def _load_or_build(path: Path, compute: Callable[[], T], save: Callable[[T, Path], Any],
                   load: Callable[[Path], T]) -> tuple[T, bool]:
    if path.is_file():
        try:
            return load(path), True
        except Exception as exc:  # noqa: BLE001 - any unreadable entry is rebuilt
            log.warning("ignoring unreadable cache entry %s (%s: %s); rebuilding", path, type(exc).__name__, exc)
            path.unlink(missing_ok=True)
    value = compute()
    try:
        save(value, path)
    except OSError as exc:
        log.info("cannot write cache entry %s: %s", path, exc)
    return value, False


def cached(kind: str, params: dict[str, Any], code: tuple[str, ...], *, suffix: str,
           compute: Callable[[], T], save: Callable[[T, Path], Any], load: Callable[[Path], T]) -> T:
    """A value kept under ``cache_root()/kind/`` (:func:`entry_path`, :func:`load_or_build`)."""
    return load_or_build(entry_path(kind, params, code, suffix=suffix), compute, save, load)[0]


def cached_dir_key(kind: str, params: dict[str, Any], code: tuple[str, ...]) -> Path:
    """The folder for a cached directory (e.g. a tiny model) keyed like :func:`cached`."""
    key = digest({"kind": kind, "params": params, "code": code_version(tuple(sorted(code)))})[:16]
    return cache_root() / kind / key


TREE_MANIFEST = ".castex-files.json"


def write_tree_manifest(folder: Path) -> None:
    """Record the sha256 of every file of a cached folder (checked by :func:`tree_intact`)."""
    files = {p.relative_to(folder).as_posix(): sha256_file(p) for p in sorted(folder.rglob("*"))
             if p.is_file() and p.name != TREE_MANIFEST}
    write_json_atomic(folder / TREE_MANIFEST, files)


def tree_intact(folder: Path) -> bool:
    """True when ``folder`` holds exactly the files its manifest lists, with their recorded hashes."""
    try:
        files = read_json(folder / TREE_MANIFEST)
        present = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()} - {TREE_MANIFEST}
        return isinstance(files, dict) and set(files) == present and all(
            sha256_file(folder / rel) == digest_ for rel, digest_ in files.items())
    except (OSError, ValueError):
        return False


# --- stage records: the cache of a run folder (flows/tasks.py, castex.eval.library) -------------
RECORD_DIR = Path(".castex") / "stages"


def record_path(out_dir: Path, stage: str) -> Path:
    """Where the record of ``stage``'s last finished run in ``out_dir`` lives."""
    return Path(out_dir) / RECORD_DIR / f"{stage}.json"


def output_identity(path: Path) -> str | None:
    """Content hash of an output file, or of every file under an output folder; None if missing."""
    path = Path(path)
    if path.is_file():
        return sha256_file(path)
    if path.is_dir():
        return "dir:" + digest(sorted((p.relative_to(path).as_posix(), sha256_file(p))
                                      for p in path.rglob("*") if p.is_file()))
    return None


def _stored(out_dir: Path, path: Path) -> str:
    path = Path(path).resolve()
    return path.relative_to(out_dir.resolve()).as_posix() if path.is_relative_to(out_dir.resolve()) else str(path)


def write_record(out_dir: Path, stage: str, key: str, outputs: dict[str, str], seconds: float | None = None) -> None:
    """Record a finished run of ``stage``; ``seconds``: what producing these outputs cost (kept for the
    cached reruns that reuse them: a cache hit's own seconds are only the lookup, issue #26)."""
    write_json_atomic(record_path(out_dir, stage), {
        "stage": stage, "key": key, "seconds": seconds,
        "outputs": {n: {"path": _stored(out_dir, Path(p)), "id": output_identity(Path(p))} for n, p in outputs.items()},
    })


def record_seconds(out_dir: Path, stage: str) -> float | None:
    """The seconds the run that wrote ``stage``'s record spent producing its outputs; None if unknown."""
    try:
        secs = json.loads(record_path(Path(out_dir), stage).read_text(encoding="utf-8")).get("seconds")
    except (OSError, ValueError, AttributeError):
        return None
    return float(secs) if isinstance(secs, (int, float)) and not isinstance(secs, bool) else None


def read_record(out_dir: Path, stage: str, key: str) -> dict[str, str] | None:
    """The outputs of a finished run of ``stage`` under ``key`` whose files are unchanged, else None."""
    out_dir = Path(out_dir)
    try:
        rec = read_json(record_path(out_dir, stage))
        if not isinstance(rec, dict) or rec.get("key") != key or rec.get("stage") != stage:
            return None
        outputs = {}
        for name, info in rec["outputs"].items():
            path = out_dir / info["path"]  # absolute stored paths stay absolute
            if info["id"] is None or output_identity(path) != info["id"]:
                return None
            outputs[name] = str(path)
        return outputs
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
