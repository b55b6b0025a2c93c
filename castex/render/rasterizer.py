"""Visibility backends behind one interface, and how one is chosen.

A rasterizer answers, per pixel, which triangle is seen (``tri_id``, −1 for
background), where on it (perspective-correct barycentrics) and how far
(camera-space depth). Geometry is fixed during texturing, so this carries no
gradient and is computed once per camera. Backends are plugins of kind
``rasterizer`` (``embree``, ``nvdiffrast``, ``torch``); a backend is a class
``Backend(positions [V, 3], faces [F, 3], device)`` with ``rasterize(cameras,
height, width) -> GBuffer`` and a classmethod ``available() -> bool``.

``auto`` picks nvdiffrast on CUDA when it imports, else Embree (CPU; its G-buffer
is moved to the device), else the brute-force torch reference.
"""

from __future__ import annotations

import importlib.util
from typing import Callable, Protocol

import torch

from ..errors import ConfigError
from .. import plugins

AUTO_ORDER_CUDA = ("nvdiffrast", "embree", "torch")
AUTO_ORDER_CPU = ("embree", "torch")


class RasterizerBackend(Protocol):  # pragma: no cover - typing only
    def rasterize(self, cameras, height: int, width: int): ...


def module_available(name: str) -> bool:
    """True when ``name`` can be imported (without importing it)."""
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def select_backend(name: str, device: torch.device | str, available: Callable[[str], bool]) -> str:
    """Which backend ``name`` means on ``device``; ``available(backend)`` says what is installed.

    Explicit names are honoured or refused with a clear error (nvdiffrast needs
    CUDA and the ``nvdiffrast`` package); ``auto`` walks :data:`AUTO_ORDER_CUDA`
    or :data:`AUTO_ORDER_CPU`.
    """
    dev = torch.device(device)
    if name == "auto":
        order = AUTO_ORDER_CUDA if dev.type == "cuda" else AUTO_ORDER_CPU
        for cand in order:
            if available(cand):
                return cand
        raise ConfigError("no rasterizer backend is available",
                          hint="install embreex (CPU) or nvdiffrast (CUDA); the torch reference needs nothing")
    if name == "nvdiffrast" and dev.type != "cuda":
        raise ConfigError(f"rasterizer 'nvdiffrast' needs a CUDA device, not {dev}",
                          hint="use render.rasterizer=auto or embree on CPU")
    if not available(name):
        hint = {"nvdiffrast": 'pip install -e ".[cuda]" (needs CUDA and a compiler), or use render.rasterizer=auto',
                "embree": "pip install embreex, or use render.rasterizer=torch (slow reference)"}.get(
            name, "see `castex plugins` for installed rasterizers")
        raise ConfigError(f"rasterizer {name!r} is not available here", hint=hint)
    return name


def _plugin_available(name: str) -> bool:
    if name not in plugins.names("rasterizer"):
        return False
    factory = plugins.get("rasterizer", name)
    check = getattr(factory, "available", None)
    if check is None:  # lazy built-ins: ask the module table below
        return {"embree": lambda: module_available("embreex"),
                "nvdiffrast": lambda: module_available("nvdiffrast") and torch.cuda.is_available(),
                "torch": lambda: True}.get(name, lambda: True)()
    return bool(check())


def make_rasterizer(name: str, positions: torch.Tensor, faces: torch.Tensor, device: torch.device | str):
    """Instantiate the backend ``name`` (or ``auto``) for a mesh; returns ``(backend_name, backend)``."""
    chosen = select_backend(name, device, _plugin_available)
    return chosen, plugins.get("rasterizer", chosen)(positions, faces, device)
