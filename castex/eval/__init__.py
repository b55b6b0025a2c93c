"""Evaluation with the paper's protocol (DESIGN §4; docs/evaluation.md).

- :mod:`castex.eval.protocol` — the 20 views, the HDRI (or the built-in studio), and the two
  named protocols ``paper`` (the public CasTex evaluation code's settings) and ``castex``;
- :mod:`castex.eval.prepare` — ``castex eval-prepare``: method inputs like Text2Tex's;
- :mod:`castex.eval.blender` / :mod:`castex.eval.blender_render` — Blender Cycles renders
  through the ``bpy`` wheel, in a separate Python process;
- :mod:`castex.eval.metrics` — FID/KID between image folders (torchmetrics + torch-fidelity);
- :mod:`castex.eval.table` — the results table (the paper's Table 1 columns and rows);
- :mod:`castex.eval.library` — ``castex eval`` over run and library folders;
- :mod:`castex.eval.objaverse` — manifests for the 410-object Objaverse subset.

The per-asset stage is :mod:`castex.stages.evaluate`. Nothing here imports torch or
Blender at package import time.
"""

from ..errors import ModelError

# The Python packages FID/KID need (import name, what to install). torch-fidelity goes in with --no-deps: its
# torchvision requirement would pull PyPI's CUDA torchvision, which cannot load against a CPU torch.
EVAL_INSTALL = 'pip install "torchmetrics>=1.4" && pip install --no-deps "torch-fidelity==0.4.0"'


def missing_eval_packages(feature_extractor: str = "inception") -> list[str]:
    """The import names of the evaluation packages that are not installed, without importing any of them.

    torchmetrics computes FID/KID for every extractor; ``inception`` also needs torch-fidelity's InceptionV3.
    """
    import importlib.util

    needed = ["torchmetrics"] + (["torch_fidelity"] if feature_extractor == "inception" else [])
    return [name for name in needed if importlib.util.find_spec(name) is None]


def require_eval_packages(feature_extractor: str = "inception") -> None:
    """Raise a one-line :class:`~castex.errors.ModelError` naming the install command if a package is missing."""
    missing = missing_eval_packages(feature_extractor)
    if missing:
        raise ModelError(f"FID/KID need {' and '.join(m.replace('_', '-') for m in missing)}, not installed here",
                         hint=f"install them with: {EVAL_INSTALL} (scripts/setup.sh does it)")
