"""Built-in plugins. Each line registers one implementation under its name.

Implementations are imported lazily (``lazy``) so listing plugins does not import
torch, diffusers or embreex.
"""

from __future__ import annotations

from . import lazy, register

# --- DAG stages (castex.stages.dag): the built-in implementation of every node ---
# The node names of castex.stages.dag.STAGES, in its order, written out: the registry sits below the
# stages and must not import them (tests/test_import_structure.py checks the two lists agree).
STAGE_NODES = ("load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "stage_1", "import_diffuse",
               "import_asset", "stage_2", "export", "evaluate", "qa")

for _stage in STAGE_NODES:
    register("stage", f"{_stage}.castex", lazy(f"castex.stages.{_stage}", "node"),
             description=f"castex's {_stage} stage (castex/stages/{_stage}.py)")
register("stage", "stage_1.material", lazy("castex.stages.import_asset", "material_node"),
         description="the mesh's own material maps as the stage-I maps (the import_asset stage's import)")

# --- unwrappers ------------------------------------------------------------
register("unwrapper", "xatlas", lazy("castex.mesh.unwrap", "xatlas_unwrap"),
         description="xatlas chart packing (pip xatlas)")

# --- guidance ----------------------------------------------------------------
# Licence names are quoted from the model cards (not paraphrased); read the card for the terms.
NO_WEIGHTS = "none (random weights / no weights)"
register("guidance", "deepfloyd-if", lazy("castex.guidance.deepfloyd", "make_deepfloyd_guidance"),
         description="DeepFloyd IF stage I/II via diffusers (gated weights: accept the licence on Hugging Face)",
         license="DeepFloyd LICENSE AGREEMENT (https://huggingface.co/DeepFloyd/IF-I-XL-v1.0)")
register("guidance", "stable-diffusion", lazy("castex.guidance.stable_diffusion", "make_stable_diffusion_guidance"),
         description="Stable Diffusion 1.x/2.x latent SDS, stage I (default stabilityai/stable-diffusion-2-1-base)",
         license="CreativeML Open RAIL++-M License (https://huggingface.co/stabilityai/stable-diffusion-2-1-base)")
register("guidance", "sd-x4-upscaler", lazy("castex.guidance.stable_diffusion", "make_sd_x4_guidance"),
         description="SD x4 upscaler as stage II, conditioned on renders of the frozen stage-I maps",
         license="CreativeML Open RAIL++-M License (https://huggingface.co/stabilityai/stable-diffusion-x4-upscaler)")
register("guidance", "tiny", lazy("castex.guidance.deepfloyd", "make_tiny_guidance"),
         description="tiny random IF-shaped models through the IF code path (tests, smoke preset)", license=NO_WEIGHTS)
register("guidance", "reference", lazy("castex.guidance.reference", "make_reference_guidance"),
         description="closed-form model of known target renders x* (known-answer fits, texture transfer)",
         license=NO_WEIGHTS)
register("guidance", "gmm", lazy("castex.guidance.gmm", "make_gmm_guidance"),
         description="closed-form Gaussian-mixture model of K known targets, exact at every t (known-answer SDS/CFG tests)",
         license=NO_WEIGHTS)

# --- rasterizers (visibility backends; see castex.render.rasterizer) -----------
register("rasterizer", "embree", lazy("castex.render.backend_embree", "EmbreeRasterizer"),
         description="Intel Embree ray casting on the CPU (pip embreex)")
register("rasterizer", "nvdiffrast", lazy("castex.render.backend_nvdiffrast", "NvdiffrastRasterizer"),
         description='nvdiffrast on CUDA (optional: pip install -e ".[cuda]")')
register("rasterizer", "torch", lazy("castex.render.backend_torch", "TorchRasterizer"),
         description="brute-force torch reference (any device, slow: tests and tiny meshes)")

# --- metrics (castex.eval.metrics; fn(real_dir, fake_dir, **kw) -> dict) -------
register("metric", "fid", lazy("castex.eval.metrics", "fid_metric"),
         description="FID on InceptionV3 pool features, images on white at 256² (torchmetrics + torch-fidelity)")
register("metric", "kid", lazy("castex.eval.metrics", "kid_metric"),
         description="KID (polynomial-kernel MMD) on the same features (torchmetrics)")

# --- exporters (castex.export; fn(ctx: ExportContext) -> {name: path}) --------
register("exporter", "glb", lazy("castex.export.glb", "export_glb"),
         description="glTF 2.0 binary: metallic-roughness material, tangents, embedded 8-bit PNGs")
register("exporter", "obj", lazy("castex.export.obj", "export_obj"),
         description="Wavefront OBJ + MTL with PBR keys (map_Kd, map_Pr, map_Pm, norm)")
register("exporter", "maps", lazy("castex.export.maps", "export_maps"),
         description="texture files of the export profile (export.profile) as PNG (+ EXR)")

# --- export profiles (castex.export.profiles; fn() -> ExportProfile; docs/export.md has the table) --------
for _profile, _fn, _what in (
        ("gltf", "gltf_profile", "glTF metallic-roughness: BaseColor, ORM, Roughness, Metallic, Normal (OpenGL)"),
        ("unreal", "unreal_profile", "Unreal: BaseColor, ORM, Normal (DirectX, green flipped)"),
        ("unity-urp", "unity_urp_profile", "Unity URP Lit: BaseMap, MetallicSmoothness (R metal, A smooth), Normal (OpenGL)"),
        ("unity-hdrp", "unity_hdrp_profile", "Unity HDRP Lit: BaseMap, MaskMap (R metal, G AO, B detail, A smooth), Normal"),
        ("blender", "blender_profile", "Blender: BaseColor, Roughness, Metallic, Normal (OpenGL), data maps Non-Color")):
    register("export_profile", _profile, lazy("castex.export.profiles", _fn), description=_what)
