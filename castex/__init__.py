"""castex: text-to-PBR texturing of 3D meshes (CasTex, WACV 2026) as a resumable pipeline.

Python API (see :mod:`castex.api`)::

    import castex
    result = castex.texture("chair.glb", "a wooden chair", "runs/chair", preset="paper")
    result.glb, result.maps["albedo"], result.report

The API is imported on first use, so ``import castex`` stays cheap (no torch, no Prefect).
"""

__version__ = "0.1.0"

_API = ("texture", "refine", "batch", "RunResult", "BatchResult")
__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        # loaded by name, not an import statement: the front end is no dependency of the library
        # modules, so it stays out of their code versions (castex.cache.module_closure reads imports)
        import importlib

        return getattr(importlib.import_module("castex.api"), name)  # lazy: `import castex` stays cheap
    raise AttributeError(f"module 'castex' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_API))
