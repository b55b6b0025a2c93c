"""Library-safe names: every exported name derives from the asset id through a template.

Importing three castex assets into one Unreal, Unity or Blender project must not
collide, so nothing is called ``asset``: the node is ``<id>``, the mesh ``SM_<id>``,
the material ``M_<id>`` (``M_<id>_<slot>`` with several material slots) and the
texture files ``T_<id>_<Map>.png`` (``T_<id>_<slot>_<Map>.png``), ``<Map>`` being the
export profile's name for the file (``BaseColor``, ``ORM``, ``Normal``, ...). The
templates are config (``export.names.*``, :class:`castex.config.ExportNames`); their
fields are ``{id}``, ``{slot}`` and ``{map}``.

The sanitizing rule (:func:`safe_identifier`), for the asset id and slot names alike:

1. Unicode is reduced to ASCII (NFKD, accents dropped: ``Café`` → ``Cafe``);
2. every run of characters other than ``A-Z a-z 0-9 _`` becomes one ``_``;
   leading and trailing ``_`` are dropped;
3. an id starting with a digit gets the prefix ``A`` (``3chair`` → ``A3chair``: C#,
   C++ and Python identifiers cannot start with a digit);
4. longer than ``max_len`` characters (32 for ids, 16 for slots): cut to
   ``max_len - 7`` and ``_`` + 6 hex digits of the SHA-1 of the step-2 text are
   appended, so two long ids that share a prefix stay distinct;
5. empty → ``asset`` (ids) / ``mat<index>`` (slots).

Why 32 and 16: Blender truncates datablock names to 63 bytes, which would turn two
long, distinct names into one and rename the second ``.001``; with these limits the
longest default glTF name (``T_<32>_<16>_BaseColor``) is 61 characters.
Every formatted name is checked against that limit (:func:`check_name`).
"""

from __future__ import annotations

import hashlib
import re
import string
import unicodedata
from dataclasses import dataclass

from .errors import ConfigError
from .io import gltf_json

BLENDER_NAME_BYTES = 63  # Blender's MAX_ID_NAME - 2: longer datablock names are cut
ID_MAX = 32
SLOT_MAX = 16
TEMPLATE_FIELDS = {"texture": {"id", "map"}, "texture_slot": {"id", "slot", "map"}, "material": {"id"},
                   "material_slot": {"id", "slot"}, "mesh": {"id"}, "node": {"id"}}
_UNSAFE = re.compile(r"[^A-Za-z0-9_]+")
_NAME_OK = re.compile(r"[A-Za-z0-9_.-]+")


def safe_identifier(text: str, *, max_len: int = ID_MAX, empty: str = "asset", digit_prefix: str = "A") -> str:
    """``text`` made a safe, short identifier by the rule in this module's docstring."""
    ascii_text = unicodedata.normalize("NFKD", str(text)).encode("ascii", "ignore").decode("ascii")
    cleaned = _UNSAFE.sub("_", ascii_text).strip("_")
    if not cleaned:
        return empty
    if cleaned[0].isdigit():
        cleaned = digit_prefix + cleaned
    if len(cleaned) > max_len:
        digest = hashlib.sha1(cleaned.encode("ascii")).hexdigest()[:6]
        cleaned = cleaned[:max_len - 7].rstrip("_") + "_" + digest
    return cleaned


def check_template(field: str, template: str) -> str:
    """``template`` if it names only its allowed fields and every required one (``ConfigError`` otherwise)."""
    allowed = TEMPLATE_FIELDS[field]
    try:
        used = {name for _, name, _, _ in string.Formatter().parse(template) if name is not None}
    except ValueError as exc:
        raise ConfigError(f"export.names.{field} = {template!r} is not a valid template: {exc}",
                          hint="use {id}, {slot} and {map} fields, e.g. 'T_{id}_{map}'") from None
    bad = used - allowed
    if bad:
        raise ConfigError(f"export.names.{field} = {template!r} uses unknown field(s) {sorted(bad)}",
                          hint=f"this template may use {', '.join('{' + f + '}' for f in sorted(allowed))}")
    need = {"id"} | ({"slot"} if "slot" in allowed else set()) | ({"map"} if "map" in allowed else set())
    if need - used:
        raise ConfigError(f"export.names.{field} = {template!r} lacks {sorted(need - used)}",
                          hint="without them two assets (or two slots, or two maps) would get the same name")
    return template


def check_name(name: str, template_field: str) -> str:
    """``name`` if Blender keeps it whole (≤ 63 bytes) and it is a safe file name; ``ConfigError`` otherwise."""
    if len(name.encode("utf-8")) > BLENDER_NAME_BYTES:
        raise ConfigError(f"exported name {name!r} ({len(name)} characters, from export.names.{template_field}) "
                          f"is longer than the {BLENDER_NAME_BYTES} bytes Blender keeps",
                          hint="shorten the template's fixed text (ids are cut to 32, slots to 16 characters)")
    if not _NAME_OK.fullmatch(name):
        raise ConfigError(f"exported name {name!r} (export.names.{template_field}) has characters other than "
                          "letters, digits, '_', '-' and '.'", hint="keep the templates' fixed text to those characters")
    return name


@dataclass(frozen=True)
class AssetNames:
    """The names of one exported asset: ``asset_id`` and ``slots`` already safe identifiers."""

    asset_id: str
    slots: tuple[str, ...]
    templates: dict[str, str]
    kept: tuple[str | None, ...] = ()  # the input's own material names, verbatim (None: the template names it)
    warnings: tuple[str, ...] = ()

    @classmethod
    def build(cls, asset_id: str, slot_names: list[str | None], templates: dict[str, str],
              kept: list[str | None] | None = None) -> "AssetNames":
        """Sanitize ``asset_id`` and the slot names (unique, ``mat<i>`` when missing) and check the templates.

        ``kept``: per slot, the material name the input file gave (None where it gave none):
        the export keeps it verbatim as the material's name (:func:`keep_name`); the texture
        files still follow the templates (file names must be library-safe).
        """
        for field, template in templates.items():
            check_template(field, template)
        slots: list[str] = []
        for i, raw in enumerate(slot_names):
            name = safe_identifier(raw or "", max_len=SLOT_MAX, empty=f"mat{i}", digit_prefix="S")
            if name in slots:  # two slots sanitized alike ("a b", "a-b"): keep both apart by index
                name = safe_identifier(f"{name}_{i}", max_len=SLOT_MAX, digit_prefix="S")
            slots.append(name)
        verbatim: list[str | None] = []
        notes: list[str] = []
        for raw in list(kept or [])[:len(slots)]:
            name = None if raw is None else keep_name(raw)
            if raw is not None and name != raw:
                notes.append(f"material name {raw!r} exported as {name!r} (Blender cuts names over "
                             f"{BLENDER_NAME_BYTES} bytes; control characters are refused)")
            while name is not None and name in verbatim:  # two inputs made equal by the cut: keep them apart
                name = keep_name(f"{name}_{len(verbatim)}")
            verbatim.append(name)
        names = cls(safe_identifier(asset_id), tuple(slots) or ("mat0",), dict(templates), tuple(verbatim),
                    tuple(notes))
        for i in range(len(names.slots)):  # fail before any work on a name Blender would cut
            names.material(i)
            names.texture(i, "BaseColor")
        names.mesh, names.node  # noqa: B018 - property access runs the checks
        return names

    @property
    def multi(self) -> bool:
        return len(self.slots) > 1

    def _format(self, field: str, **values: str) -> str:
        return check_name(self.templates[field].format(id=self.asset_id, **values), field)

    @property
    def node(self) -> str:
        return self._format("node")

    @property
    def mesh(self) -> str:
        return self._format("mesh")

    def material(self, slot: int) -> str:
        """The material name of slot ``slot``: the input's own name when it gave one (:attr:`kept`), else
        ``M_<id>``, or ``M_<id>_<slot>`` when there are several."""
        if slot < len(self.kept) and self.kept[slot] is not None:
            return self.kept[slot]
        if self.multi:
            return self._format("material_slot", slot=self.slots[slot])
        return self._format("material")

    def texture(self, slot: int, map_name: str) -> str:
        """A texture's name without extension (``T_<id>_<Map>`` / ``T_<id>_<slot>_<Map>``)."""
        if self.multi:
            return self._format("texture_slot", slot=self.slots[slot], map=map_name)
        return self._format("texture", map=map_name)

    def key(self, base: str, slot: int) -> str:
        """The export stage's output key of a file: ``base`` with one material, ``base_<slot index>`` with several."""
        return f"{base}_{slot}" if self.multi else base


def keep_name(text: str) -> str:
    """An input's datablock name kept verbatim where glTF, Blender and Unreal accept it.

    glTF takes any string; Blender cuts names at 63 UTF-8 bytes (and would then rename a
    second, cut-alike name ``.001``); control characters break OBJ/MTL lines and
    Unreal's importer. So: control characters become ``_``, an empty name becomes
    ``material``, a name over 63 bytes is cut (on a character boundary) to 56 bytes +
    ``_`` + 6 hex digits of its SHA-1. Everything else (spaces, dots, Unicode) is kept.
    """
    name = "".join("_" if unicodedata.category(c).startswith("C") else c for c in str(text)).strip()
    if not name:
        return "material"
    raw = name.encode("utf-8")
    if len(raw) > BLENDER_NAME_BYTES:
        digest = hashlib.sha1(raw).hexdigest()[:6]
        name = raw[:BLENDER_NAME_BYTES - 7].decode("utf-8", "ignore") + "_" + digest
    return name


def source_asset_id(mesh_path) -> str | None:
    """The asset id a castex-made glTF/GLB carries (``asset.extras.asset_id``, written by the export), else None.

    Refining castex's own ``asset.glb`` keeps the asset's names (``T_<id>_*``), not ``T_asset_*``.
    """
    from pathlib import Path

    path = Path(mesh_path)
    if path.suffix.lower() not in (".glb", ".gltf") or not path.is_file():
        return None
    extras = (gltf_json(path).get("asset") or {}).get("extras")
    value = extras.get("asset_id") if isinstance(extras, dict) else None
    return value if isinstance(value, str) and value.strip() else None


__all__ = ["source_asset_id", "keep_name", "safe_identifier", "AssetNames", "check_template", "check_name", "TEMPLATE_FIELDS"]
