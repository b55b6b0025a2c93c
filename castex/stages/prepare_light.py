"""prepare_light stage: environment map → ``light/light.pt`` (prefiltered split-sum light) + ``light/light.json``.

The HDR/EXR (``envmap`` argument, else ``cfg.envmap`` — a path or a built-in name,
:func:`castex.render.light.resolve_envmap` —, else castex's built-in studio light) is read with OpenImageIO, GGX-prefiltered into a specular mip chain
(roughness 0.08…0.5, 1.0 at the last level), convolved into a diffuse irradiance
map, and stored with the DFG table and ``cfg.envmap_scale``
(:class:`castex.render.light.EnvLight`). The report is written last.
"""

from __future__ import annotations

from pathlib import Path

from ..config import RenderConfig
from ..render.light import EnvLight, resolve_envmap
from . import finish_stage, start_stage


def run(envmap: Path | None, cfg: RenderConfig, out_dir: Path) -> dict[str, Path]:
    """→ {"light": out_dir/light/light.pt, "report": out_dir/light/light.json}."""
    folder = Path(out_dir) / "light"
    light_path, report_path = folder / "light.pt", folder / "light.json"
    started = start_stage(report_path)
    source = Path(envmap) if envmap is not None else resolve_envmap(cfg.envmap)
    if source is not None:
        light = EnvLight.from_file(source, scale=cfg.envmap_scale, clip_8bit=cfg.envmap_clip_8bit,
                                   base_height=2 * cfg.prefilter_base_res)
        inputs = {"envmap": source}
    else:
        light = EnvLight.default(scale=cfg.envmap_scale, base_height=2 * cfg.prefilter_base_res)
        inputs = {}
    light.save(light_path)
    body = {
        "source": str(source) if source is not None else "builtin:studio",
        "scale": light.scale,
        "clip_8bit": bool(cfg.envmap_clip_8bit and source is not None),
        "specular_levels": [list(s.shape) for s in light.specular],
        "specular_roughness": light.meta.get("spec_roughness"),
        "irradiance_shape": list(light.irradiance.shape),
        "dfg_shape": list(light.dfg.shape),
        "mean_irradiance": [round(float(x), 6) for x in light.irradiance.mean((0, 1)) * light.scale],
    }
    finish_stage(report_path, "prepare_light", inputs, {"light": light_path}, started, body,
                 config={"envmap_scale": cfg.envmap_scale, "envmap_clip_8bit": cfg.envmap_clip_8bit,
                         "prefilter_base_res": cfg.prefilter_base_res})
    return {"light": light_path, "report": report_path}


def node(inputs: dict[str, Path], cfg, out_dir: Path, params: dict) -> dict[str, Path]:
    """DAG entry point (castex.stages.dag): the light named by ``render.envmap``."""
    return run(None, cfg.render, out_dir)
