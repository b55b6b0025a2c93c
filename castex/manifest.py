"""Library manifests (``castex batch``): reading, validating, and asset ids → folder names.

A manifest is CSV, JSON or YAML; each asset has ``mesh``, ``prompt``, optional
``id`` (the output sub-folder; default: the mesh file's stem) and optional
``overrides`` (``{"stage_1.steps": 200}``, a list of ``"key=value"``, or in CSV
a column of ``key=value`` pairs separated by ``;``).

Manifests come from other tools and other people, so (docs/errors.md):

- the file must be UTF-8 (a BOM is accepted), its CSV header must name ``mesh``
  and ``prompt`` once each;
- a *relative* ``mesh`` path is taken from the manifest's folder and must stay
  inside it (``..`` and symlinks out are refused) unless ``allow_outside``;
  absolute paths are the manifest author's explicit choice and taken as given;
- ids become folder names through :func:`asset_folder_names` only (no ``.``,
  ``..``, separators, reserved Windows names; unique even on case-insensitive
  file systems);
- overrides may not set a config field marked ``cli_only`` (an executable or a
  path: ``eval.blender_python``, ``*.guidance.model_path``, ...): those can be
  given on the command line only.
"""

from __future__ import annotations

import csv
import io
import json
import re
import unicodedata
from functools import lru_cache
from pathlib import Path
from typing import Any

from .errors import InputError, ConfigError
from .config import CastexConfig, load_yaml, parse_override
from .io import loads_json, read_regular, resolve_inside

ALLOWED_PROMPT_CONTROL = "\t\n\r"
# the T5 (DeepFloyd IF, castex.guidance.prompts.IF_MAX_LENGTH) and CLIP (Stable Diffusion) encoders read 77 tokens
# and drop the rest; 16 384 characters is far beyond that and keeps a run's parameters small (Prefect's API)
ENCODER_MAX_TOKENS = 77
MAX_PROMPT_CHARS = 16384


def validate_prompt(prompt: Any, setting: str = "prompt") -> str:
    """A usable prompt → the prompt with surrounding whitespace removed.

    Up to :data:`MAX_PROMPT_CHARS` characters of any printable Unicode (emoji, RTL
    scripts, combining marks); refused: non-text, text that is not valid UTF-8 (an
    undecodable command line argument arrives as lone surrogates), control
    characters other than tab/newline, empty, whitespace-only or
    invisible-only (zero-width, ``Cf``) prompts, and longer prompts (the encoders
    read only their first :data:`ENCODER_MAX_TOKENS` tokens).
    """
    if not isinstance(prompt, str):
        raise InputError(f"must be text, not {type(prompt).__name__}", setting=setting, hint='e.g. "a wooden chair"')
    try:
        prompt.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise InputError(f"is not valid UTF-8 text (character {exc.start + 1})", setting=setting,
                         hint="pass the prompt as UTF-8 (check the terminal's or the file's encoding)") from None
    if len(prompt.strip()) > MAX_PROMPT_CHARS:
        raise InputError(f"is {len(prompt.strip())} characters long, over castex's limit of {MAX_PROMPT_CHARS}", setting=setting,
                         hint=f"shorten it: the text encoders read only the first {ENCODER_MAX_TOKENS} tokens "
                              "(T5 for DeepFloyd IF, CLIP for Stable Diffusion) and ignore the rest")
    for i, char in enumerate(prompt):
        if unicodedata.category(char) == "Cc" and char not in ALLOWED_PROMPT_CONTROL:
            raise InputError(f"contains the control character U+{ord(char):04X} (character {i + 1})", setting=setting,
                             hint="remove control characters from the prompt")
    text = prompt.strip()
    if not text:
        raise InputError("is empty", setting=setting, hint='give a description, e.g. "a wooden chair"')
    if not any(not c.isspace() and unicodedata.category(c) != "Cf" for c in text):
        raise InputError("holds only invisible characters (zero-width spaces, joiners, marks of direction)",
                         setting=setting, hint='give a description, e.g. "a wooden chair"')
    return text


COLUMNS = ("id", "mesh", "prompt", "overrides")
_WINDOWS_RESERVED = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(10)), *(f"lpt{i}" for i in range(10))}
_UNSAFE_CHARS = re.compile(r'[\x00-\x1f\x7f/\\:*?"<>|]+')
MAX_ID_BYTES = 100


# --------------------------------------------------------------------------- ids → folders
def safe_folder_name(raw: str) -> str:
    """One asset id → a name that is a single, ordinary folder on Linux, macOS and Windows.

    Separators, control and Windows-forbidden characters become ``_``; leading
    and trailing dots/spaces are dropped (so ``.``/``..`` cannot name the library
    or its parent, and nothing is hidden); reserved device names (``CON``,
    ``nul.txt``, ``COM1``...) get a ``_`` prefix; the name is capped at 100 UTF-8 bytes.
    """
    name = unicodedata.normalize("NFC", str(raw))
    name = "".join(c if unicodedata.category(c)[0] != "C" else "_" for c in name)  # control/format/surrogates
    name = _UNSAFE_CHARS.sub("_", name).strip(" .") or "asset"
    if name.split(".")[0].lower() in _WINDOWS_RESERVED:
        name = "_" + name
    while len(name.encode("utf-8")) > MAX_ID_BYTES:
        name = name[:-1]
    return name.rstrip(" .") or "asset"


def asset_folder_names(ids: list[str]) -> list[str]:
    """Asset ids → unique folder names, in order (``a, a_3, a`` → ``a, a_3, a_2``).

    Uniqueness is case-insensitive, because the run folder may live on (or be
    copied to) a case-insensitive file system.
    """
    taken: set[str] = set()
    out = []
    for raw in ids:
        base = safe_folder_name(raw)
        name, n = base, 2
        while name.lower() in taken:
            name, n = f"{base}_{n}", n + 1
        taken.add(name.lower())
        out.append(name)
    return out


# --------------------------------------------------------------------------- overrides
@lru_cache(maxsize=1)
def cli_only_settings() -> frozenset[str]:
    """Dotted names of config fields marked ``json_schema_extra={"cli_only": True}``."""
    from pydantic import BaseModel

    found: set[str] = set()

    def walk(model: type[BaseModel], prefix: str) -> None:
        for name, field in model.model_fields.items():
            extra = field.json_schema_extra if isinstance(field.json_schema_extra, dict) else {}
            if extra.get("cli_only"):
                found.add(prefix + name)
            ann = field.annotation
            if isinstance(ann, type) and issubclass(ann, BaseModel):
                walk(ann, f"{prefix}{name}.")

    walk(CastexConfig, "")
    return frozenset(found)


def _leaf_keys(keys: list[str], value: Any) -> list[str]:
    if isinstance(value, dict):
        return [k for sub, v in value.items() for k in _leaf_keys(keys + [str(sub)], v)] or [".".join(keys)]
    return [".".join(keys)]


def parse_overrides(value: Any, where: str, manifest: Path) -> list[str]:
    """A row's overrides → ``"key=value"`` strings; refuses ``cli_only`` settings."""
    if value in (None, ""):
        items: list[str] = []
    elif isinstance(value, dict):
        items = [f"{k}={json.dumps(v)}" for k, v in value.items()]
    elif isinstance(value, list):
        items = [str(v) for v in value]
    elif isinstance(value, str):
        items = [part.strip() for part in value.split(";") if part.strip()]
    else:
        raise InputError(f"{where}: overrides must be a mapping, a list or 'k=v; k=v'", path=manifest)
    forbidden = cli_only_settings()
    for item in items:
        try:
            keys, parsed = parse_override(item)
        except ConfigError as exc:
            raise InputError(f"{where}: override {item[:80]!r}: {exc.what}", path=manifest, hint=exc.hint) from None
        for key in _leaf_keys(keys, parsed):
            if key in forbidden or any(key.startswith(f + ".") for f in forbidden):
                raise InputError(
                    f"{where}: override {key!r} names a program or a file and can be set only on the command line",
                    path=manifest, hint=f"remove it from the manifest and pass --set {key}=... to castex batch if you trust it")
    return items


# --------------------------------------------------------------------------- reading
MAX_MANIFEST_BYTES = 64 << 20  # 64 MiB: ~500 000 rows of a typical CSV


def _decode(path: Path) -> str:
    data = read_regular(path, what="manifest", max_bytes=MAX_MANIFEST_BYTES)  # a FIFO is refused, not read for ever
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"is not UTF-8 text (byte {exc.start})", path=path,
                         hint="save the manifest as UTF-8 (e.g. iconv -f latin1 -t utf-8)") from None


def _csv_rows(text: str, path: Path) -> list[dict[str, Any]]:
    reader = csv.reader(io.StringIO(text), strict=True)  # strict: an unterminated quote is an error, not one huge field
    try:
        header = next(reader, None)
        if header is None:
            return []
        header = [h.strip() for h in header]
        dupes = sorted({h for h in header if header.count(h) > 1 and h})
        if dupes:
            raise InputError(f"the header names column {', '.join(map(repr, dupes))} twice", path=path,
                             hint="keep one column per name: id, mesh, prompt, overrides")
        missing = [c for c in ("mesh", "prompt") if c not in header]
        if missing:
            raise InputError(f"the header lacks column {', '.join(map(repr, missing))} (it has {', '.join(header)})",
                             path=path, hint="the first line must name the columns, e.g. id,mesh,prompt,overrides")
        rows = []
        for values in reader:
            if not any(v.strip() for v in values):
                continue  # blank line
            if len(values) > len(header):
                raise InputError(f"line {reader.line_num} has {len(values)} fields but the header {len(header)}",
                                 path=path, hint="quote fields that contain commas")
            rows.append(dict(zip(header, values)))
        return rows
    except csv.Error as exc:
        raise InputError(f"line {reader.line_num}: not valid CSV ({exc})", path=path,
                         hint="close every quoted field with a second \" (a quote inside a field is written \"\")") from None


def read_manifest(path: str | Path, *, allow_outside: bool = False) -> list[dict[str, Any]]:
    """Assets of a manifest as ``{"id", "mesh", "prompt", "overrides", "row"}`` dicts, validated.

    ``id`` is the asset's folder name (unique, safe); ``mesh`` an absolute path to
    an existing file; ``prompt`` checked by :func:`validate_prompt`.
    Raises :class:`InputError` naming the manifest and the row.
    """
    import yaml

    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder, not a manifest", path=path, hint="pass a .csv, .json or .yaml file")
    if not path.exists():
        raise InputError("manifest not found", path=path, hint="check the path")
    path = path.resolve()
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".json", ".yaml", ".yml"):
        raise InputError(f"unknown manifest format {path.suffix!r}", path=path, hint="use .csv, .json or .yaml")
    try:
        text = _decode(path)
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror})", path=path, hint="check its permissions") from None
    try:
        if suffix == ".csv":
            rows = _csv_rows(text, path)
        elif suffix == ".json":
            rows = loads_json(text, path) if text.strip() else []
        else:
            rows = load_yaml(text, max_bytes=MAX_MANIFEST_BYTES) or []
    except json.JSONDecodeError as exc:
        raise InputError(f"line {exc.lineno}: not valid JSON ({exc.msg})", path=path) from None
    except yaml.YAMLError as exc:
        raise InputError(f"not valid YAML ({getattr(exc, 'problem', None) or exc})", path=path) from None
    if isinstance(rows, dict) and "assets" in rows:
        rows = rows["assets"]
    if not isinstance(rows, list) or not rows:
        raise InputError("manifest holds no assets", path=path, hint="a list of {mesh, prompt} entries")
    parsed = []
    for i, row in enumerate(rows):
        where = f"asset {i + 1}"
        if not isinstance(row, dict):
            raise InputError(f"{where} is not a mapping with 'mesh' and 'prompt'", path=path)
        unknown = sorted(set(map(str, row)) - set(COLUMNS)) if suffix != ".csv" else []
        if unknown:
            raise InputError(f"{where} has unknown field {', '.join(map(repr, unknown))}", path=path,
                             hint=f"the fields are {', '.join(COLUMNS)}")
        mesh_text = row.get("mesh")
        if not isinstance(mesh_text, str) or not mesh_text.strip():
            raise InputError(f"{where} needs 'mesh' (a path to the mesh file)", path=path)
        try:
            prompt = validate_prompt(row.get("prompt"), setting=f"{path}: {where}: prompt")
        except InputError as exc:
            raise InputError(f"{where}: prompt {exc.what}", path=path, hint=exc.hint) from None
        mesh = Path(mesh_text.strip())
        if mesh.is_absolute() or allow_outside:
            mesh = (path.parent / mesh).resolve()
        else:
            mesh = resolve_inside(path.parent, mesh, referrer=path, what=f"{where} mesh")
        if not mesh.is_file():
            raise InputError(f"{where}: mesh {mesh_text.strip()!r} not found ({mesh})", path=path,
                             hint="relative paths are taken from the manifest's folder")
        raw_id = row.get("id")
        parsed.append({"raw_id": str(raw_id) if raw_id not in (None, "") else mesh.stem, "mesh": str(mesh),
                       "prompt": prompt, "overrides": parse_overrides(row.get("overrides"), where, path), "row": i + 1})
    for asset, name in zip(parsed, asset_folder_names([a["raw_id"] for a in parsed])):
        asset["id"] = name
    return parsed
