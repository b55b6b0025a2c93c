"""Files shipped with castex (licences beside them, provenance in tests/data/README.md), and the
names configs use for them. Import-light on purpose (no torch): the config model and the
stage declarations use it.
"""

from __future__ import annotations

from pathlib import Path

DATA_DIR = Path(__file__).resolve().parent
ENVMAP_DIR = DATA_DIR / "envmaps"

# The one light for *looking at* results: the built-in studio light at this scale lights `castex render`
# (its --scale default) and the export stage's previews (contact sheet, turntable, the index thumbnails).
# Training uses render.envmap_scale (2.0, the paper's); previews lit ×2 came out washed out (mean 233–236/255
# against 189 for the albedo itself).
VIEW_LIGHT_SCALE = 1.0

# render.envmap values that name a light shipped with castex; None = the procedural studio (code)
BUILTIN_ENVMAPS: dict[str, Path | None] = {
    "builtin:mud_road_puresky": ENVMAP_DIR / "mud_road_puresky_1k.hdr",  # CC0, Poly Haven (see its LICENSE file)
    "builtin:studio": None,
}
