"""Configuration: one pydantic model per component, YAML presets, CLI overrides.

A run's configuration is a :class:`CastexConfig`. It is built from a preset
(``castex/presets/<name>.yaml``), then dotted overrides (``stage_1.steps=20``)
from the command line, and written as ``config.yaml`` next to every output so a
run can be reproduced exactly. Each stage hashes only *its own* section (plus
what it depends on) into its cache key, so changing a stage-II setting reruns
stage II and what follows, not stage I.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import ConfigError
from .data import BUILTIN_ENVMAPS, TINY_MODEL_IDS
from .device import cuda_available, no_gpu_device_node
from .names import check_template
from .io import _json_depth, check_regular, read_regular

PRESET_DIR = Path(__file__).parent / "presets"


class _Section(BaseModel):
    # allow_inf_nan=False: every float setting is finite (a NaN cfg_scale or 1e309 would poison the optimization)
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


# --- bounds against hostile or mistyped values (issue #27): each stays far above any real run, below what
# would exhaust memory or take for ever; docs/configuration.md lists them
MAX_VIEWS_PER_STEP = 256  # renders per optimization step (the paper: 8; 256 at 256² is ~1 GB of activations per map)
MAX_RENDER_SIZE = 4096  # pixels on a side of any render (stage resolutions, previews, stage-I downsample render)
MAX_STEPS = 1_000_000
MAX_CFG_SCALE = 1000.0  # classifier-free guidance weight (the paper: 15 / 10; DreamFusion: 100)
MAX_EXPORT_SIZE = 16384  # texels on a side of a resampled export (the image pixel budget is 16384²)


class MeshConfig(_Section):
    """Mesh loading and clean-up (preprocess stage)."""

    impl: str = Field("castex", description="preprocess stage implementation: castex or a `stage.preprocess.<name>` plugin (docs/plugins.md)")
    max_faces: int = Field(2_000_000, gt=0, description="refuse meshes with more faces than this (use decimate_to)")
    decimate_to: int | None = Field(None, gt=0, description="decimate to at most this many faces (quadric edge collapse)")
    merge_close_vertices: bool = Field(True, description="merge vertices closer than merge_threshold (never across kept UV seams)")
    merge_threshold: float = Field(1e-6, ge=0, description="merge distance as a fraction of the bounding-box diagonal")
    repair_non_manifold: bool = Field(False, description="repair non-manifold edges and vertices (changes topology)")
    target_extent: float = Field(2.0, gt=0, description="largest bounding-box extent after normalization (DESIGN §5)")
    smooth_angle_deg: float = Field(30.0, ge=0, le=180, description="a file without normals: edges sharper than this "
                                    "are hard (split normals), as Blender's Smooth by Angle (30°); OBJ smoothing "
                                    "groups (`s`) decide instead when the file has them; the file's own normals are kept")


class UnwrapConfig(_Section):
    """UV unwrapping: keep the artist's UVs when usable, else xatlas."""

    impl: str = Field("castex", description="unwrap stage (a plugin ignores mode) implementation: castex or a `stage.unwrap.<name>` plugin (docs/plugins.md)")
    mode: Literal["keep", "auto", "xatlas"] = "auto"
    max_overlap: float = Field(0.01, ge=0, le=1, description="auto: largest UV overlap fraction still considered usable")
    padding_texels: int | None = Field(None, ge=0, description="xatlas chart padding; default scales with texture size")
    merge_materials: bool = Field(
        False, description="one UV atlas and one texture set for all materials (castex before 0.x's only behaviour); "
                           "false = one texture set per material, each keeping its own UVs when usable")


class TextureConfig(_Section):
    """Explicit PBR texture maps being optimized (DESIGN §4 init values)."""

    size: int = Field(1024, ge=16, le=8192)
    resize_inputs: bool = Field(False, description="refine: resample the imported maps (--diffuse, the asset's own "
                                                   "maps) to texture.size; false keeps the input's own size")
    init_kd: float = 0.5
    init_roughness: float = 0.5
    init_metallic: float = 0.5


class RenderConfig(_Section):
    """Differentiable renderer, camera sampler and environment light."""

    rasterizer: str = Field("auto", description="visibility backend plugin: auto, embree, nvdiffrast, torch")
    device: str = Field("auto", description="auto, cpu, cuda, cuda:N")
    fov_deg: float = 30.0
    radius: float = 4.4
    radius_scale: tuple[float, float] = (0.5, 1.5)
    elevation_deg: tuple[float, float] = (-60.0, 60.0)
    azimuth_deg: tuple[float, float] = (0.0, 360.0)
    envmap: str | None = Field(
        "builtin:mud_road_puresky",
        description="training light: an HDR/EXR path, builtin:mud_road_puresky (CC0 outdoor puresky shipped in "
                    "castex/data/envmaps, the paper's light family) or builtin:studio (castex's procedural studio); "
                    "None = builtin:studio. The paper's exact light: kloofendal_28d_misty_puresky_2k.hdr (docs/render.md)",
        json_schema_extra={"cli_only": True})
    envmap_scale: float = 2.0
    envmap_clip_8bit: bool = Field(
        False, description="read the envmap file as the public CasTex loader does: clip to [0, 1] and quantise to "
                           "8 bit before the scale and the prefilter (bug-compatible: its imageio read returns uint8)")
    prefilter_base_res: int = Field(
        64, ge=8, le=1024, description="specular prefilter resolution as cube-face pixels (envlight: 512): the "
                                        "lat-long chain's sharpest level is 2·res × 4·res (same angle per texel "
                                        "at the equator), halving per level; 64 = 128×256")
    rotate_light: bool = True
    supersample: int = Field(2, ge=1, le=8, description="render at supersample x the guidance resolution, then box-filter")
    random_background: bool = True
    # --- paper fidelity (docs/render.md "What the diffusion model sees") ---
    model_input: Literal["linear", "srgb"] = Field(
        "linear", description="renders go to the model as linear radiance (public code) or sRGB-encoded")
    clamp_model_input: bool = Field(
        False, description="clamp renders to [0, 1] before the model (public code: no; clamped pixels get no gradient)")
    stage_1_mode: Literal["downsample", "direct"] = Field(
        "downsample", description="stage I: render stage_1_render_size² and resize bilinear+antialias to 64² (public "
                                  "code), or render 64²·supersample directly with an LOD bias matching its mip level")
    stage_1_render_size: int = Field(512, ge=8, le=MAX_RENDER_SIZE, description="downsample mode: the stage-I render size (public code: 512)")
    lod_bias: float | None = Field(
        None, description="texture LOD bias of direct stage-I renders; None = −log2(stage_1_render_size / "
                          "(resolution·supersample)), the same mip level as the downsample path")
    diffuse_only: bool = Field(False, description="shade kd·irradiance only: no specular lobe, no metallic weighting "
                                                   "(the public code's --diffuse_only)")
    stage_2_resize: Literal["box", "bilinear-antialias"] = Field(
        "box", description="stage II: render resolution·supersample and box-filter to the model resolution (castex), "
                           "or render that size at supersample 1 and resize bilinear + antialias (public code: 512→256)")

    @field_validator("envmap")
    @classmethod
    def _known_builtin_light(cls, value: str | None) -> str | None:
        if value is not None and value.startswith("builtin:") and value not in BUILTIN_ENVMAPS:
            raise ValueError(f"unknown built-in light {value!r}; use one of {', '.join(BUILTIN_ENVMAPS)} or a file path")
        return value


class GuidanceConfig(_Section):
    """A guidance plugin and its knobs (SDS, DESIGN §4)."""

    @field_validator("view_prompts", mode="before")
    @classmethod
    def _view_prompts_bool(cls, value: Any) -> Any:
        """Configs written before the modes existed said true/false."""
        return {True: "object", False: "none"}.get(value, value) if isinstance(value, bool) else value

    name: str = Field("deepfloyd-if", description="guidance plugin: deepfloyd-if, stable-diffusion, sd-x4-upscaler, tiny, reference, gmm")
    model_id: str = Field("DeepFloyd/IF-I-XL-v1.0", json_schema_extra={"cli_only": True})  # names code-bearing files
    model_path: str | None = Field(None, description="local folder laid out like the Hugging Face repository",
                                     json_schema_extra={"cli_only": True})
    text_encoder_id: str = Field("DeepFloyd/IF-I-XL-v1.0", json_schema_extra={"cli_only": True})
    dtype: Literal["auto", "fp32", "fp16", "bf16"] = "auto"
    cpu_offload: bool = False
    vae_slicing: bool = Field(False, description="latent models: VAE-encode one view at a time (lower peak memory)")
    vae_tiling: bool = Field(False, description="latent models: VAE-encode large renders in overlapping tiles")
    cfg_scale: float = Field(15.0, ge=0, le=MAX_CFG_SCALE)
    weighting: Literal["castex", "sds", "uniform"] = "castex"
    t_max: tuple[float, float] = Field((0.98, 0.50), description="upper end of the t window at progress 0 and 1 (fraction of T)")
    t_min: tuple[float, float] = Field((0.30, 0.20), description="lower end of the t window at progress 0 and 1 (fraction of T)")
    view_prompts: Literal["object", "camera", "none"] = Field(
        "camera", description="view-dependent prompt suffixes: object = from the camera's azimuth in the mesh frame "
                              "(front = +Z side); camera = the public code's labels from the world camera azimuth "
                              "while the mesh turns randomly (only top/bottom informative); none = no suffix")
    view_prompt_wording: Literal["castex", "public"] = Field(
        "public", description="suffix wording: castex (front/side/back/overhead/bottom view) or the public code's "
                              "(front/side/backside/top/bottom view)")
    negative_prompt: str = ""
    view_front_deg: float = Field(45.0, gt=0, lt=90, description="front/back prompt sectors: azimuth within ± this of 0°/180°")
    view_overhead_deg: float = Field(45.0, gt=0, le=90, description="overhead/bottom prompt when |elevation| ≥ this")
    view_prompt_turn: Literal["random", "light"] = Field(
        "random", description="view_prompts=camera: the mesh turn behind the label azimuth: random = an independent "
                              "uniform draw; light = the view's light rotation (public code: one turn moves the mesh "
                              "against the light and the labels; label azimuth = camera azimuth − light rotation)")
    vae_dtype: Literal["auto", "fp32"] = Field(
        "auto", description="latent models: VAE dtype; auto = guidance.dtype; fp32 = the VAE encodes in fp32 while "
                            "the UNet keeps guidance.dtype (the SD x4 upscaler's config warns against a half VAE)")
    # `reference` guidance only: the closed-form model of known target renders x*
    # (DESIGN §7). Targets are renders of this mesh with its own material, with
    # roughness/metallic set to these constants, from the same camera and light.
    reference_mesh: str | None = Field(None, json_schema_extra={"cli_only": True})
    reference_roughness: float = Field(0.5, ge=0, le=1)
    reference_metallic: float = Field(0.0, ge=0, le=1)
    # `gmm` guidance only: per-component standard deviation (model space [-1, 1]) of the
    # Gaussian-mixture model of known targets (castex.guidance.gmm, DESIGN §7)
    gmm_sigma: float = Field(0.05, gt=0, description="gmm guidance: std of each mixture component in [-1, 1] units")


class OptimizerConfig(_Section):
    """The texture optimizer (castex.optimize.make_texture_optimizer; issue #23). Adam with PyTorch's
    defaults (β 0.9/0.999, ε 1e-8) in every variant, as the public code's torch.optim.Adam."""

    name: Literal["texture-adam", "adam"] = Field(
        "texture-adam", description="texture-adam: castex.texture_adam (bf16 m, fused into backward); "
        "adam: torch.optim.Adam (the public code's; fp32 moments, one gradient per map held until the step)")
    second_moment: Literal["texel", "block2"] = Field(
        "texel", description="texture-adam: per-texel second moment (Adam's), or one per 2×2 block (pre-#23: -6.3 dB)")
    second_moment_dtype: Literal["float32", "bfloat16"] = Field(
        "bfloat16", description="texture-adam, per texel: storage of the second moment (bf16 stochastically rounded)")


class OptimConfig(_Section):
    """Fields shared by both optimization stages."""

    impl: str = Field("castex", description="optimization stage implementation: castex or a `stage.stage_1|stage_2.<name>` plugin (docs/plugins.md)")
    enabled: bool = True
    steps: int = Field(500, ge=1, le=MAX_STEPS)
    views_per_step: int = Field(8, ge=1, le=MAX_VIEWS_PER_STEP)
    resolution: int = Field(64, ge=8, le=MAX_RENDER_SIZE)
    lr: float = Field(0.01, gt=0)
    lr_step: int = Field(100, ge=1)
    lr_gamma: float = Field(0.9, gt=0, le=1)
    checkpoint_every: int = Field(50, ge=1)
    preview_every: int = Field(100, ge=1)
    max_bad_steps: int = Field(10, ge=1, description="stop after this many consecutive NaN/inf steps")
    train_maps: list[Literal["kd", "roughness", "metallic", "normal"]] = Field(
        default_factory=lambda: ["kd", "roughness", "metallic", "normal"],
        description="maps the optimizer updates; the others stay at their initial values",
    )
    preview_views: int = Field(4, ge=1, le=MAX_VIEWS_PER_STEP, description="fixed views rendered into previews/")
    normal_projection: Literal["clamp-normalize", "normalize-clamp"] = Field(
        "clamp-normalize", description="normal-map constraint after each step: clamp xy to ±0.5, z to [0.5, 1] then "
                                       "renormalise (castex: unit); normalize-clamp = the public code's order "
                                       "(normalise, then clamp: not unit; the renderer normalises when shading)")
    optimizer: OptimizerConfig = Field(default_factory=OptimizerConfig)
    guidance: GuidanceConfig = Field(default_factory=GuidanceConfig)


class Stage1Config(OptimConfig):
    """Stage I: IF stage I at 64x64."""


class Stage2Config(OptimConfig):
    """Stage II: IF super-resolution at 256x256, conditioned on renders of frozen stage-I maps."""

    steps: int = Field(1000, ge=1, le=MAX_STEPS)
    resolution: int = Field(256, ge=8, le=MAX_RENDER_SIZE)
    condition_resolution: int = Field(64, ge=8, le=MAX_RENDER_SIZE)
    noise_level: float = Field(0.5, ge=0, le=1, description="condition noise level as a fraction of T")
    condition_background: Literal["shared", "own"] = Field(
        "shared", description="background of the frozen-maps condition render: the current render's random colour "
                              "(castex) or its own random colour (public code)")
    condition_downsample: Literal["nearest", "area"] = Field(
        "nearest", description="condition render → condition_resolution: nearest (public IF code) or area "
                               "(box average, antialiased)")
    guidance: GuidanceConfig = Field(
        default_factory=lambda: GuidanceConfig(
            model_id="DeepFloyd/IF-II-L-v1.0", cfg_scale=10.0,
        )
    )


class ExportNames(_Section):
    """Name templates of exported datablocks and files (castex/names.py; fields {id}, {slot}, {map})."""

    texture: str = Field("T_{id}_{map}", description="texture file / glTF image name (.png added); {map} is the profile's map name")
    texture_slot: str = Field("T_{id}_{slot}_{map}", description="the same with several material slots")
    material: str = Field("M_{id}", description="material name (glTF material, OBJ usemtl / newmtl)")
    material_slot: str = Field("M_{id}_{slot}", description="material name with several material slots")
    mesh: str = Field("SM_{id}", description="glTF mesh name")
    node: str = Field("{id}", description="glTF node name and OBJ object (o) name")

    @model_validator(mode="after")
    def _templates(self) -> "ExportNames":
        for name in type(self).model_fields:
            try:
                check_template(name, getattr(self, name))
            except Exception as exc:  # ConfigError → pydantic's ValueError, so the config loader names the key
                raise ValueError(str(exc)) from None
        return self


class ExportConfig(_Section):
    """What the export stage writes."""

    impl: str = Field("castex", description="export stage implementation: castex or a `stage.export.<name>` plugin (docs/plugins.md)")
    formats: list[Literal["glb", "obj", "maps"]] = Field(default_factory=lambda: ["glb", "obj", "maps"])
    profile: str = Field("gltf", description="map files' packing, names and normal convention: gltf, unreal, unity-urp, "
                                             "unity-hdrp, blender or an `export_profile` plugin (docs/export.md)")
    names: ExportNames = Field(default_factory=ExportNames)
    bit_depth: Literal[8, 16] = Field(8, description="data map files (roughness, metallic, normal, packed); base colour is always 8-bit sRGB")
    exr: bool = False
    gutter_texels: int | None = Field(None, ge=0, description="UV gutter dilation; default scales with texture size")
    contact_sheet: bool = True
    turntable: bool = True
    turntable_frames: int = Field(36, ge=1, le=3600)
    preview_resolution: int = Field(256, ge=32, le=MAX_RENDER_SIZE)
    size: Annotated[int, Field(ge=16, le=MAX_EXPORT_SIZE)] | Literal["1k", "2k", "4k"] | None = Field(
        None, description="resample the maps to this size before export (1k, 2k, 4k or texels); None keeps theirs")
    turntable_elevation_deg: float = Field(20.0, ge=-89, le=89, description="camera elevation of the turntable")
    turntable_fps: int = Field(12, ge=1, le=60)
    preview_device: str = Field("auto", description="device for preview renders: auto, cpu, cuda")
    preview_supersample: int = Field(1, ge=1, le=4, description="supersampling of the preview renders (2 = smoother, 4x the render cost)")

    @model_validator(mode="before")
    @classmethod
    def _folded_fields(cls, data: Any) -> Any:
        if isinstance(data, dict) and "normal_convention" in data:
            raise ValueError("export.normal_convention is now part of the export profile: use export.profile=unreal "
                             "for DirectX normals (gltf, unity-urp, unity-hdrp and blender are OpenGL; docs/export.md)")
        return data


class EvalConfig(_Section):
    """Evaluation protocol (DESIGN §4)."""

    impl: str = Field("castex", description="evaluate stage implementation: castex or a `stage.evaluate.<name>` plugin (docs/plugins.md)")
    enabled: bool = False
    hdri: str | None = Field(None, json_schema_extra={"cli_only": True})
    strength: float = 0.7
    samples: int = 32
    resolution: int = 512
    inception_weights: str | None = Field(None, json_schema_extra={"cli_only": True})
    # --- added for the evaluate stage / `castex eval` (castex/eval) ---
    hdri_rotation_deg: float = Field(0.0, description="rotate the HDRI about Blender's Z axis (0 = Blender's own mapping, as the paper)")
    denoise: bool = Field(True, description="OpenImageDenoise after the Cycles samples (the protocol denoises)")
    distance: float | None = Field(None, gt=0, description="camera distance for a unit-extent object; None = the viewpoint file's (1.4)")
    views_file: str | None = Field(None, description="viewpoint JSON; None = castex/data/castex_eval_20_viewpoints.json",
                                     json_schema_extra={"cli_only": True})
    device: Literal["auto", "cpu", "gpu"] = Field("auto", description="Cycles device: auto uses a GPU when Blender finds one")
    view_transform: str | None = Field(None, description="Blender colour view transform; None = the protocol's (paper: Filmic, castex: Standard)")
    blender_python: str | None = Field(None, description="a Python that imports bpy; None = $CASTEX_BLENDER_PYTHON, the venv scripts/setup.sh makes, or this Python",
                                       json_schema_extra={"cli_only": True})
    # --- issue #17: the public code's protocol beside castex's (castex/eval/protocol.py, docs/evaluation.md) ---
    protocol: Literal["castex", "paper"] = Field(
        "castex", description="paper = the public CasTex evaluation code's settings (Filmic, bounces 1/1/3/3, filter 0.01, "
                              "KID degree 4, Lanczos, pytorch-fid preprocessing; needs eval.hdri); castex = castex's own")
    inception_preprocess: Literal["torch-fidelity", "pytorch-fid"] | None = Field(
        None, description="Inception input preprocessing; None = the protocol's (paper: pytorch-fid, castex: torch-fidelity)")
    blender_executable: str | None = Field(
        None, description="a Blender executable, run as `blender -b -P SCRIPT -- --job FILE` (e.g. Blender 3.3.21, as the paper); "
                          "wins over eval.blender_python", json_schema_extra={"cli_only": True})

    @model_validator(mode="after")
    def _paper_needs_its_light(self) -> "EvalConfig":
        # the pipeline's evaluate stage must refuse before Prefect starts, as `castex eval` does
        if self.enabled and self.protocol == "paper" and self.hdri is None:
            raise ValueError("eval.protocol=paper needs eval.hdri (the public code's studio_small_06_2k.hdr, "
                             "Poly Haven, CC0: https://polyhaven.com/a/studio_small_06)")
        return self
    render_timeout_s: float = Field(3600.0, gt=0, description="give up on one asset's Blender renders after this long")
    feature_extractor: Literal["inception", "random"] = Field(
        "inception", description="inception = InceptionV3 pool features (the protocol); random = a fixed random CNN, for tests only")
    image_size: int = Field(256, ge=16, description="images are composited on white and resized to this before feature extraction")
    kid_subsets: int = Field(100, ge=1)
    kid_subset_size: int = Field(1000, ge=2, description="capped at the number of images in the smaller set")
    metric_device: str = Field("auto", description="device for feature extraction: auto, cpu, cuda")


Band = tuple[float, float]


class QAConfig(_Section):
    """Reference-free quality flags after export (qa stage, castex/qa, docs/qa.md). Each ``(warn, fail)`` pair:
    the value at which a flag turns ``warn`` and ``fail``; below the first it is ``ok``."""

    enabled: bool = Field(True, description="run the qa stage after export (qa.json and diagnostic images)")
    views: int = Field(64, ge=64, le=4096, description="views drawn from the training camera distribution (render.*) for coverage")
    resolution: int = Field(128, ge=16, le=2048, description="render size of the coverage views")
    seen_weight: float = Field(0.01, gt=0, lt=1, description="a texel is seen when the views sample it with at least this "
                                                             "share of the median sampled texel's weight (docs/qa.md)")
    seed: int = Field(0, ge=0, description="seed of the coverage views and ambient-occlusion rays")
    seam_points: int = Field(8, ge=1, le=64, description="matched samples per UV-cut edge")
    ao_rays: int = Field(16, ge=1, le=256, description="ambient-occlusion rays per texel (embreex)")
    max_texels: int = Field(20000, ge=100, description="texels sampled for the baked-lighting correlation")
    unseen_fraction: Band = Field((0.02, 0.10), description="share of UV-covered texels no coverage view samples")
    seam_delta_e: Band = Field((5.0, 10.0), description="90th percentile over UV-cut edges of the CIEDE2000 albedo "
                                                        "difference across the cut (1-2 ≈ just noticeable)")
    baked_lighting: Band = Field((0.3, 0.5), description="correlation of albedo luminance with irradiance × ambient occlusion")
    albedo_srgb_range: tuple[int, int] = Field((30, 240), description="plausible non-metal albedo, sRGB 0-255 luminance "
                                                                      "(Substance PBR Guide: 30-50 darkest, 240 brightest)")
    metal_min_srgb: int = Field(180, ge=0, le=255, description="darkest plausible metal albedo, sRGB (Substance PBR Guide: 70-100 % reflectance = 180-255)")
    albedo_out_of_range: Band = Field((0.05, 0.20), description="share of non-metal texels outside albedo_srgb_range")
    metal_too_dark: Band = Field((0.05, 0.20), description="share of metal texels (metallic ≥ 0.5) darker than metal_min_srgb")
    metallic_margin: float = Field(0.1, gt=0, lt=0.5, description="metallic values farther than this from 0 and 1 count as in between")
    metallic_in_between: Band = Field((0.10, 0.30), description="share of texels with metallic in (margin, 1 − margin)")
    normal_tolerance: float = Field(0.1, gt=0, lt=1, description="a normal-map texel is bad when | |n| − 1 | exceeds this or it points inward (z < 0)")
    normal_bad: Band = Field((0.01, 0.05), description="share of bad normal-map texels")
    detail_threshold: float = Field(0.15, gt=0, lt=1, description="effective resolution: halve while less than this share "
                                                                  "of the albedo's variance lies above half-Nyquist")
    resolution_ratio: Band = Field((0.25, 0.125), description="effective / stored size at or below which the flag warns / fails "
                                                              "(lower is worse)")


class OrchestrationConfig(_Section):
    """How the Prefect flows (castex_flows) run the stages; read by no stage, so it changes no cache key."""
    stage_timeout_s: dict[str, float] = Field(
        default_factory=dict, description="timeout per stage name, seconds (e.g. {stage_1: 7200}): the "
                                          "stage stops at the first optimization step past it, with a checkpoint; "
                                          "Prefect's task timeout (limit + 60 s) is the backstop; a stage not named has none")
    gpu_tag: str = Field("castex-gpu", description="Prefect tag on the stages that hold GPU models (encode_prompt, "
                                                  "stage_1, stage_2): `prefect concurrency-limit create castex-gpu 1`")


class CastexConfig(_Section):
    """Everything a run needs besides its inputs."""

    preset: str = "paper"
    seed: int = Field(0, ge=0, lt=2**64 // 1000, description="stage seeds are seed*1000 + stage and must fit 64 bits (torch.Generator.manual_seed)")
    mesh: MeshConfig = Field(default_factory=MeshConfig)
    unwrap: UnwrapConfig = Field(default_factory=UnwrapConfig)
    texture: TextureConfig = Field(default_factory=TextureConfig)
    render: RenderConfig = Field(default_factory=RenderConfig)
    stage_1: Stage1Config = Field(default_factory=Stage1Config)
    stage_2: Stage2Config = Field(default_factory=Stage2Config)
    export: ExportConfig = Field(default_factory=ExportConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)
    qa: QAConfig = Field(default_factory=QAConfig)
    orchestration: OrchestrationConfig = Field(default_factory=OrchestrationConfig)

    @model_validator(mode="after")
    def _check(self) -> "CastexConfig":
        for name in ("stage_1", "stage_2"):
            if not getattr(self, name).train_maps:
                raise ValueError(f"{name}.train_maps is empty: nothing to optimize")
        return self

    def section_dict(self, *names: str) -> dict[str, Any]:
        """The JSON-able sub-config a stage hashes into its cache key."""
        dumped = self.model_dump(mode="json")
        return {n: dumped[n] for n in names}

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


def available_presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _deep_update(base: dict, update: dict) -> dict:
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _deep_update(base[key], value)
        else:
            base[key] = value
    return base


MAX_YAML_BYTES = 1 << 20  # a preset, a config.yaml, one --set value or one manifest row's overrides
MAX_YAML_DEPTH = 64


class _NoAliasLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses aliases (``*name``) and nesting deeper than :data:`MAX_YAML_DEPTH`.

    An alias re-uses a node without copying it, so a 500-byte document of nested
    aliases (a "billion laughs" bomb) expands to gigabytes once walked; castex's
    configs never need them. Hand-written because PyYAML has no such option.
    """

    _depth = 0

    def compose_node(self, parent, index):
        if self.check_event(yaml.events.AliasEvent):
            raise yaml.composer.ComposerError(None, None, "YAML aliases (*name) are not accepted by castex; "
                                              "write the value out", self.peek_event().start_mark)
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested deeper than {MAX_YAML_DEPTH} levels",
                                                  self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def load_yaml(text: str, *, max_bytes: int = MAX_YAML_BYTES) -> Any:
    """``yaml.safe_load`` for text from outside castex: no aliases, bounded depth and size.

    Raises ``yaml.YAMLError`` (as ``yaml.safe_load`` does) so callers keep one error path.
    """
    if len(text) > max_bytes:
        raise yaml.YAMLError(f"the YAML text is {len(text)} characters, over castex's limit of {max_bytes}")
    if ("[" in text or "{" in text) and _json_depth(text.encode("utf-8", "surrogatepass")) > MAX_YAML_DEPTH:
        raise yaml.YAMLError(f"nested deeper than {MAX_YAML_DEPTH} levels")  # before PyYAML's slow scanner sees it
    return yaml.load(text, Loader=_NoAliasLoader)  # noqa: S506 - a SafeLoader subclass


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"stage_1.steps=20"`` -> (["stage_1", "steps"], 20). Values are parsed as YAML."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not KEY=VALUE", hint="e.g. --set stage_1.steps=20")
    key, raw = text.split("=", 1)
    keys = [k for k in key.strip().split(".") if k]
    if not keys:
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        return keys, load_yaml(raw)
    except yaml.YAMLError as exc:
        shown = raw if len(raw) <= 80 else raw[:77] + "..."
        raise ConfigError(f"value {shown!r} is not valid YAML ({getattr(exc, 'problem', None) or exc})", setting=".".join(keys),
                          hint="quote strings, write lists as [a, b], e.g. --set stage_1.train_maps=[kd]") from None


def _flat(exc: Exception) -> str:
    return " ".join(str(exc).split())


def _nest(keys: list[str], value: Any) -> dict:
    out: Any = value
    for k in reversed(keys):
        out = {k: out}
    return out


def load_config(
    preset: str | Path = "paper",
    overrides: list[str] | dict[str, Any] | None = None,
) -> CastexConfig:
    """Build a config from a preset name (or a YAML file) plus overrides.

    ``overrides`` is a list of ``"dotted.key=value"`` strings or a nested dict.
    Unknown keys and bad values raise :class:`ConfigError` naming the key.
    """
    preset_path = Path(preset)
    if preset_path.suffix not in (".yaml", ".yml"):
        preset_path = PRESET_DIR / f"{preset}.yaml"
    if not preset_path.is_file():
        if preset_path.exists() and not preset_path.is_dir():  # a FIFO or device: say so (never read it)
            check_regular(preset_path, what="preset")
        raise ConfigError(
            f"unknown preset {str(preset)!r}",
            hint=f"available presets: {', '.join(available_presets())}, or a path to a YAML file",
        )
    try:
        data = load_yaml(read_regular(preset_path, what="preset", max_bytes=MAX_YAML_BYTES).decode("utf-8")) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ConfigError(f"preset is not valid YAML: {_flat(exc)}", path=preset_path) from None
    if not isinstance(data, dict):
        raise ConfigError("preset is not a mapping of settings", path=preset_path, hint="e.g. stage_1: {steps: 100}")
    data.setdefault("preset", preset_path.stem)
    if isinstance(overrides, dict):
        _deep_update(data, overrides)
    else:
        for text in overrides or []:
            keys, value = parse_override(text)
            _deep_update(data, _nest(keys, value))
    try:
        return CastexConfig.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"])
            lines.append(f"{loc}: {err['msg']}")
        if len(lines) == 1:  # the usual case: name the setting, not the preset file
            err = exc.errors()[0]
            if err["type"] == "extra_forbidden":
                raise ConfigError("unknown setting", setting=".".join(str(p) for p in err["loc"]),
                                  hint="see the presets in castex/presets/ for the setting names") from None
            raise ConfigError(f"{err['msg']} (got {str(err.get('input'))[:80]!r})",
                              setting=".".join(str(p) for p in err["loc"]) or None,
                              hint="fix the --set value or the preset") from None
        raise ConfigError("invalid configuration:\n    " + "\n    ".join(lines), path=preset_path) from None


def config_from_yaml(path: str | Path) -> CastexConfig:
    """Reload a resolved ``config.yaml`` written next to an output."""
    path = Path(path)
    try:
        return CastexConfig.model_validate(load_yaml(read_regular(path, what="config").decode("utf-8")))
    except (ValidationError, yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ConfigError(f"not a valid castex config: {exc}", path=path) from exc


# --------------------------------------------------------------------------- the device check (castex.api)
# guidance plugins that run in minutes on a CPU; any other (DeepFloyd IF, third-party) is GPU-sized
CPU_GUIDANCE = ("tiny", "reference")


def heavy_guidance(cfg: CastexConfig) -> list[str]:
    """The model ids of the enabled stages whose guidance is GPU-sized (not tiny / reference)."""
    heavy = []
    for name in ("stage_1", "stage_2"):
        stage = getattr(cfg, name)
        g = stage.guidance
        if stage.enabled and g.name not in CPU_GUIDANCE and g.model_id not in TINY_MODEL_IDS:
            heavy.append(g.model_id)
    return heavy


def check_device_without_torch(cfg: CastexConfig) -> None:
    """:func:`check_device` where it needs no torch (Linux, no GPU device node: certainly no CUDA), else nothing.

    The jobs call it with their settings checks, before any input file is read: loading the mesh costs ≈ 1.6 CPU-s
    of trimesh's import on the slow 2-core box, and a run the device refuses need not pay it. Where a device node
    exists they call :func:`check_device` last instead, after every input check, since it then imports torch."""
    if no_gpu_device_node():
        check_device(cfg)


def check_device(cfg: CastexConfig) -> None:
    """Refuse, before any work, a run that would silently crawl on the CPU or ask for a missing GPU.

    ``render.device=auto`` with GPU-sized guidance and no CUDA device: refuse unless
    the user chose ``--device cpu`` (``render.device=cpu``) explicitly. One line,
    so the message carries its own "what to do" (no separate hint).
    """
    device = str(cfg.render.device)
    if cuda_available():  # torch is imported only where a GPU device node exists (castex.device)
        return
    if device.startswith("cuda"):
        raise ConfigError(f"render.device: {device} was asked for but there is no CUDA device on this machine; "
                          "install a CUDA build of torch (see the README) or pass --device cpu")
    heavy = heavy_guidance(cfg)
    if device == "auto" and heavy:
        raise ConfigError(f"render.device: no CUDA device, and preset {cfg.preset!r} runs {' + '.join(heavy)}, "
                          "which takes days per asset on a CPU; run on a CUDA GPU, or pass --device cpu to run on "
                          "the CPU anyway (or --preset smoke to check the set-up)")
