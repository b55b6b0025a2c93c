"""Where tensors go: the one place ``"auto"`` is turned into a device."""

from __future__ import annotations

import torch


def resolve_device(name: torch.device | str | None = "auto") -> torch.device:
    """``"auto"``/None → CUDA when available, else CPU; anything else as given (``"cuda:1"``)."""
    if name is None or str(name) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
