"""Files shipped with castex (licences beside them, provenance in tests/data/README.md), and the
names configs use for them. Import-light on purpose (no torch): the config model and the
stage declarations use it.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError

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


# The built-in tiny models (castex.guidance.tiny / tiny_sd build them on first use; no download): their
# model ids here, torch-free, so the device refusal and `castex doctor` can tell a CPU-sized run from a
# GPU-sized one without importing the guidance package. Values: the cascade stage each one stands in for.
TINY_MODEL_IDS = {"castex/tiny-if-I": 1, "castex/tiny-if-II": 2}
TINY_SD_MODEL_IDS = {"castex/tiny-sd": 1, "castex/tiny-sd-x4": 2}


def is_tiny_model_id(model_id: str) -> bool:
    """Whether ``model_id`` names a built-in tiny model (IF-shaped or SD-shaped)."""
    return model_id in TINY_MODEL_IDS or model_id in TINY_SD_MODEL_IDS


def resolve_envmap(value: str | Path | None) -> Path | None:
    """The HDR/EXR file a ``RenderConfig.envmap`` value names; None for the procedural studio.

    ``builtin:<name>`` names a light shipped with castex (:data:`BUILTIN_ENVMAPS`);
    anything else is a path.
    """
    if value is None:
        return None
    text = str(value)
    if text.startswith("builtin:"):
        if text not in BUILTIN_ENVMAPS:
            raise ConfigError(f"render.envmap: unknown built-in light {text!r}",
                              hint=f"use one of {', '.join(BUILTIN_ENVMAPS)} or a path to an .hdr/.exr file")
        return BUILTIN_ENVMAPS[text]
    return Path(text)


def envmap_flag(envmap: Path | None) -> str | None:
    """``--envmap``: a file (must exist; made absolute) or a ``builtin:<name>`` light (the CLI's flag, checked here
    because the CLI's commands read it before anything heavy loads)."""
    if envmap is None:
        return None
    if str(envmap).startswith("builtin:"):
        return str(envmap)
    if not envmap.is_file():
        raise ConfigError("--envmap: environment map not found", path=envmap, hint="pass an existing .hdr/.exr file")
    return str(envmap.resolve())
