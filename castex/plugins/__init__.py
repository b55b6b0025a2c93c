"""Plugin registry: named implementations per kind.

Kinds: ``stage`` (a whole DAG node, named ``<stage>.<impl>``: see
:mod:`castex.stages.dag`), ``guidance``, ``rasterizer``, ``unwrapper``,
``exporter``, ``export_profile`` (:mod:`castex.export.profiles`), ``metric``.
Built-ins register themselves when their module is imported (see
:mod:`castex.plugins.builtin`). Third-party packages add plugins without touching
castex by declaring entry points in the ``castex.plugins`` group, named
``<kind>.<name>`` and pointing at the implementation::

    [project.entry-points."castex.plugins"]
    "guidance.my-model" = "my_pkg.guidance:MyGuidance"
    "stage.unwrap.planar" = "my_pkg.unwrap:node"     # selected by unwrap.impl=planar

Entry points are loaded lazily, the first time a kind is queried; one that fails
to import is reported (``castex plugins`` shows the error) instead of breaking
the others.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Callable, TypeVar

from ..errors import ConfigError

KINDS = ("stage", "guidance", "rasterizer", "unwrapper", "exporter", "export_profile", "metric")
ENTRY_POINT_GROUP = "castex.plugins"

T = TypeVar("T")


@dataclass
class PluginInfo:
    kind: str
    name: str
    obj: Any
    source: str  # "builtin" or the distribution that provided the entry point
    description: str = ""
    license: str | None = None  # weights licence of a guidance model: "<name as on the model card> (<card URL>)"


_registry: dict[str, dict[str, PluginInfo]] = {k: {} for k in KINDS}
_load_errors: list[tuple[str, str]] = []  # (entry point, error message)
_entry_points_loaded = False
_builtins_loaded = False


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ConfigError(f"unknown plugin kind {kind!r}", hint=f"kinds: {', '.join(KINDS)}")


def register(kind: str, name: str, obj: Any = None, *, source: str = "builtin", description: str = "",
             license: str | None = None) -> Any:
    """Register ``obj`` as plugin ``name`` of ``kind``; usable as a decorator.

    ``license`` (guidance models): the weights licence, named exactly as on the model card, with
    the card's URL; a third-party plugin may instead give its object a ``license`` attribute.
    """
    _check_kind(kind)

    def _do(target: T) -> T:
        doc = description or (getattr(target, "__doc__", None) or "").strip().split("\n")[0]
        lic = license if license is not None else getattr(target, "license", None)
        _registry[kind][name] = PluginInfo(kind, name, target, source, doc, lic if isinstance(lic, str) else None)
        return target

    if obj is None:
        return _do
    return _do(obj)


def _load_builtins() -> None:
    global _builtins_loaded
    if not _builtins_loaded:
        _builtins_loaded = True
        importlib.import_module("castex.plugins.builtin")  # lazy: the built-in list is read on the first lookup


def load_entry_points(force: bool = False) -> None:
    """Import every ``castex.plugins`` entry point (once)."""
    global _entry_points_loaded
    if _entry_points_loaded and not force:
        return
    _entry_points_loaded = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        kind, _, name = ep.name.partition(".")
        dist = getattr(ep, "dist", None)
        source = f"{dist.name} {dist.version}" if dist is not None else ep.value
        if kind not in KINDS or not name:
            _load_errors.append((ep.name, f"entry point name must be '<kind>.<name>' with kind in {KINDS}"))
            continue
        try:
            obj = ep.load()
        except Exception as exc:  # a broken third-party plugin must not break castex
            _load_errors.append((ep.name, f"{type(exc).__name__}: {exc}"))
            continue
        register(kind, name, obj, source=source)


def _ensure_loaded() -> None:
    _load_builtins()
    load_entry_points()


def get(kind: str, name: str) -> Any:
    """The implementation registered as ``name`` of ``kind``."""
    _check_kind(kind)
    _ensure_loaded()
    try:
        return _registry[kind][name].obj
    except KeyError:
        known = ", ".join(sorted(_registry[kind])) or "none"
        raise ConfigError(
            f"no {kind} plugin named {name!r}",
            hint=f"installed {kind} plugins: {known} (see `castex plugins`)",
        ) from None


def names(kind: str) -> list[str]:
    _check_kind(kind)
    _ensure_loaded()
    return sorted(_registry[kind])


def all_plugins() -> list[PluginInfo]:
    _ensure_loaded()
    return [info for kind in KINDS for info in sorted(_registry[kind].values(), key=lambda i: i.name)]


def load_errors() -> list[tuple[str, str]]:
    _ensure_loaded()
    return list(_load_errors)


def lazy(module: str, attr: str) -> Callable[..., Any]:
    """A factory that imports ``module.attr`` only when called (keeps `castex plugins` fast)."""

    def factory(*args: Any, **kwargs: Any) -> Any:
        return getattr(importlib.import_module(module), attr)(*args, **kwargs)

    factory.__doc__ = f"{module}.{attr}"
    factory.__castex_module__ = module  # what castex.cache.object_version hashes
    factory.__qualname__ = f"lazy({module}.{attr})"
    return factory
