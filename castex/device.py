"""Where tensors go: the one place ``"auto"`` is turned into a device, and the one CUDA question.

Import-light on purpose (torch is imported on use): the CLI's device refusal asks :func:`cuda_available`
before anything heavy, and a machine with no GPU device node at all gets its answer without paying
torch's ~2 s import (issue #27: every refusal within 2 s).
"""

from __future__ import annotations

import glob
import os
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

# Device nodes a CUDA-capable torch needs on Linux: the NVIDIA driver's (/dev/nvidia0…, nvidiactl), AMD ROCm's
# (/dev/kfd: ROCm builds of torch answer torch.cuda too) and WSL 2's GPU paravirtualisation (/dev/dxg).
GPU_DEVICE_NODES = ("/dev/nvidiactl", "/dev/kfd", "/dev/dxg", "/proc/driver/nvidia")
GPU_DEVICE_GLOBS = ("/dev/nvidia[0-9]*",)


def no_gpu_device_node() -> bool:
    """True when this is Linux and no GPU device node exists, so no torch build could see a CUDA device.

    False means "ask torch" (a node exists, or another OS whose devices are not files)."""
    if not sys.platform.startswith("linux"):
        return False
    return not (any(os.path.exists(p) for p in GPU_DEVICE_NODES) or any(glob.glob(g) for g in GPU_DEVICE_GLOBS))


def cuda_available() -> bool:
    """``torch.cuda.is_available()``, answered without importing torch where it is certainly False."""
    if no_gpu_device_node():
        return False
    import torch

    return torch.cuda.is_available()


def resolve_device(name: "torch.device | str | None" = "auto") -> "torch.device":
    """``"auto"``/None → CUDA when available, else CPU; anything else as given (``"cuda:1"``)."""
    import torch

    if name is None or str(name) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
