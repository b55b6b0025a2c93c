"""castex: text-to-PBR texturing of 3D meshes (CasTex, WACV 2026) as a resumable pipeline."""

__version__ = "0.1.0"
