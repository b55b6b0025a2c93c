"""Build the Blender extension zip: ``python -m castex.integrations.blender build [-o DIR]``.

The add-on's source is ``integrations/blender/castex_blender/`` in the castex
checkout (a Blender 4.2+ extension: ``blender_manifest.toml`` at the zip's root).
The zip holds exactly that folder's ``.py`` files and the manifest, in sorted order
with fixed timestamps, so the same source gives the same bytes. Install it in
Blender with *Edit > Preferences > Get Extensions > Install from Disk* (or
``blender --command extension install-file -r user_default FILE``).
No torch, no bpy: this only reads the manifest (tomllib) and writes the zip.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
import zipfile
from pathlib import Path

from ..errors import CastexError, ConfigError, one_line

SOURCE = Path(__file__).resolve().parents[2] / "integrations" / "blender" / "castex_blender"
FIXED_TIME = (2024, 1, 1, 0, 0, 0)  # zip entries' timestamp: reproducible bytes


def read_manifest(source: Path = SOURCE) -> dict:
    """The extension's ``blender_manifest.toml``, checked for the keys Blender requires."""
    path = source / "blender_manifest.toml"
    if not path.is_file():
        raise ConfigError("the Blender add-on's manifest is missing", path=path,
                          hint="build from a castex checkout (integrations/blender/castex_blender)")
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    needed = ("schema_version", "id", "version", "name", "tagline", "maintainer", "type", "blender_version_min",
              "license")
    missing = [k for k in needed if k not in doc]
    if missing:
        raise ConfigError(f"keys {', '.join(missing)} missing", path=path, hint="see Blender's extension manifest docs")
    return doc


def build(out_dir: Path, source: Path = SOURCE) -> Path:
    """Write ``<out_dir>/<id>-<version>.zip`` from ``source``; → its path (written atomically)."""
    doc = read_manifest(source)
    files = sorted(p for p in source.iterdir() if p.is_file() and (p.suffix == ".py" or p.name == "blender_manifest.toml"))
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{doc['id']}-{doc['version']}.zip"
    tmp = target.with_suffix(".zip.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in files:
            info = zipfile.ZipInfo(path.name, FIXED_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, path.read_bytes())
    tmp.replace(target)
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m castex.integrations.blender",
                                     description="Build castex's Blender extension zip.")
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="write dist/castex_blender-<version>.zip")
    b.add_argument("-o", "--out", type=Path, default=Path("dist"), help="output folder (default: dist)")
    args = parser.parse_args(argv)
    try:
        path = build(args.out)
    except CastexError as exc:
        print(one_line(exc), file=sys.stderr)
        return exc.exit_code
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
