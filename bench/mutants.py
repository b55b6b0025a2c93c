"""Mutation test: each named bug, injected into a copy of the repository, must make the
known-answer tests that cover its module fail (issues #14, #23; DESIGN §7). The SDS-core
mutants run against the fast SDS subset; the renderer, camera, unwrap, export, import and
eval mutants each against their own small selection (``Mutant.tests``), so a run stays short.

The working tree is copied once (``shutil.copytree``, without .git and node_modules) into an
unmutated copy; for every mutant, a tree of hard links to that copy gets one exact snippet of one
file replaced (in a new file, never written through a link) (the snippet must occur
exactly once, so a refactor that moves the code makes the mutant "not applicable" — reported
as a failure of this script, never silently skipped), run the fast subset with ``pytest -x``
against the copy and record whether it failed (killed), the first failing test and the time.
A kill means something only where the test passes unmutated: the recorded killers (KILLERS) run
on the unmutated copy first and must pass. Each mutant runs its recorded killer alone first and falls
back to its whole selection (after that selection's unmutated baseline) only if it survives, so the
verdict is the selection's. Mutants run two at a time (``--jobs``), each fallback selection ordered
with the tests that killed earlier mutants first.

Each pytest run is a child forked from one fork server (``ForkServer``) that imported torch, numpy,
scipy, trimesh, pydantic, pytest … once (never castex or the tests: the child imports those from its
own copy); ``--subprocess`` runs each as a fresh ``python -m pytest`` instead, as before. Measured
(2-core box, heavily loaded by other jobs, load average 5-13; CPU seconds, OMP_NUM_THREADS=1,
``pytest -p cpuprof tests/test_mutants.py``): 379 CPU-s before (fresh processes, the four paper-metric
mutants killed by the 160-render FID/KID test), 223 CPU-s after (fork server; their killer is the
8-render KID test), 207 CPU-s / 213 s wall with every killer recorded (box nearly quiet by then, load 5 → 1). A killer run
then still cost ≈ 2.4 CPU-s; ≈ 0.9 of it were pytest's closing full garbage collections over the preloaded heap, and
each copy compiled the castex modules it imports and rewrote its test module (compiling all of castex and tests/:
0.55 CPU-s): with ``GC_PLUGIN`` (gc.freeze) and the bytecode
written once (2026-12-24, ``/usr/bin/time python bench/mutants.py --no-write``, load 10-14 both times):
199 → 112.5 CPU-s (user + sys), the 46 mutants' own runs 169.7 → 86.5 CPU-s (0.7-1.0 for most killers). What is
left per run is castex's own import and collection, in every copy. Then (2026-12-24 16:10-16:22 UTC, the same
command): 200 CPU-s (load 0.8), of which a run's closing collections (pytest's unraisable-exception cleanup and the
interpreter's final collection after the fork server's atexit unfreeze) and the first `torch.testing.assert_close`
(it imports torch.distributed.tensor and sympy, ≈ 1.6 CPU-s) were most; with the fast exit after the summary
(GC_PLUGIN) 79 CPU-s (load 6-7), with those modules and diffusers/transformers/torchmetrics preloaded 60 CPU-s
(load 8; the mutants' own runs 39 CPU-s, 0.3-2.4 each).

    python bench/mutants.py                  # all mutants, appends the table to bench/RESULTS.md
    python bench/mutants.py --no-write --only cfg_sign_flipped,uvs_flipped
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# cheapest first: with -x the first failure ends a mutant's run
FAST_SUBSET = [
    "tests/test_sds.py",
    "tests/test_sds_core.py",
    "tests/test_render_sampling.py",
    "tests/test_guidance_reference.py",
    "tests/test_guidance_gmm.py::test_sds_recovers_the_prompted_component_and_not_the_others",
    "tests/test_guidance_gmm.py::test_cfg_scale_changes_the_outcome_away_from_the_other_components",
    "tests/test_guidance_deepfloyd.py::test_stage2_noise_level_and_condition_reach_the_unet",
]


@dataclass(frozen=True)
class Mutant:
    name: str
    path: str
    old: str
    new: str
    what: str
    tests: tuple[str, ...] = tuple(FAST_SUBSET)


T_SHADE, T_LIGHT, T_CAM = "tests/test_render_shading.py", "tests/test_light.py", "tests/test_camera.py"
T_MI = "tests/test_render_mitsuba.py::test_sphere_matches_converged_mitsuba"  # cached references: runs without Mitsuba
T_UNWRAP, T_MAPS, T_METRICS = "tests/test_unwrap.py", "tests/test_export_maps.py", "tests/test_eval_metrics.py"
T_IMPORT = "tests/test_import_known_answers.py"  # hand-written glTF (permuted textures) and OBJ/MTL known answers
T_PAPER = "tests/test_eval_paper_metrics.py::test_paper_fid_and_kid_equal_an_independent_computation"
# the same four protocol facts at unit cost (8 + 8 renders, no CLI): the paper-metric mutants' killer
T_PAPER_KID = "tests/test_eval_paper_metrics.py::test_paper_kid_of_a_few_16bit_renders_equals_an_independent_computation"

MUTANTS = [
    Mutant("noise_coefficients_swapped", "castex/guidance/sds.py",
           "return math.sqrt(alpha_bar) * x + math.sqrt(1.0 - alpha_bar) * noise",
           "return math.sqrt(1.0 - alpha_bar) * x + math.sqrt(alpha_bar) * noise",
           "x_t = √(1−ᾱ)·x + √ᾱ·ε"),
    Mutant("add_noise_pure_noise", "castex/guidance/sds.py",
           "return math.sqrt(alpha_bar) * x + math.sqrt(1.0 - alpha_bar) * noise",
           "return noise",
           "x_t = ε"),
    Mutant("alpha_bar_wrong_t", "castex/guidance/sds.py",
           "ab = float(self.alphas_cumprod[t])",
           "ab = float(self.alphas_cumprod[self.num_train_timesteps - 1 - t])",
           "ᾱ read at T−1−t in the SDS step"),
    Mutant("x0_not_clamped", "castex/guidance/sds.py",
           "return x0.clamp(-1.0, 1.0) if clamp else x0",
           "return x0",
           "x̂0 never clamped to [−1, 1]"),
    Mutant("cfg_sign_flipped", "castex/guidance/sds.py",
           "return eps_uncond + scale * (eps_cond - eps_uncond)",
           "return eps_uncond + scale * (eps_uncond - eps_cond)",
           "CFG uncond + s·(uncond − cond)"),
    Mutant("stage2_condition_from_current_maps", "castex/optimize.py",
           "condition = _render_for_guidance(renderer, condition_maps, condition_views(",
           "condition = _render_for_guidance(renderer, maps, condition_views(",
           "stage-II condition rendered from the maps being optimized"),
    Mutant("stage2_condition_not_noised", "castex/guidance/deepfloyd.py",
           "return noise_condition(c, self.model.image_noising_scheduler, self.noise_level, generator)",
           "return c",
           "stage-II condition passed clean (no noise at the noise level)"),
    Mutant("t_window_not_shrinking", "castex/guidance/sds.py",
           "p = math.sqrt(min(max(float(progress), 0.0), 1.0))",
           "p = 0.0",
           "t window stays at its progress-0 ends"),
    Mutant("srgb_decode_lost", "castex/textures.py",
           "lin = srgb_to_linear(torch.from_numpy(unit)).numpy()",
           "lin = unit",
           "base-colour file used as linear albedo"),
    Mutant("uvs_flipped", "castex/render/texture_sampling.py",
           "y = (1.0 - uv[:, 1]) * h - 0.5",
           "y = uv[:, 1] * h - 0.5",
           "texture v axis flipped"),
    Mutant("sds_weight_scaled", "castex/guidance/sds.py",
           "return math.sqrt((1.0 - alpha_bar) * alpha_bar)",
           "return 1e-3 * math.sqrt((1.0 - alpha_bar) * alpha_bar)",
           "w(t) × 1e-3 (Adam is scale-invariant)"),
    # --- renderer (issue #23): each killed by a closed form, an independent Monte Carlo or Mitsuba ---
    Mutant("fresnel_removed", "castex/render/shading.py",
           "* (f0 * dfg[:, 0:1] + dfg[:, 1:2])", "* (dfg[:, 0:1] + dfg[:, 1:2])",
           "split-sum specular without F0 (every surface a white mirror)",
           (f"{T_SHADE}::test_furnace_specular_is_f0_a_plus_b",)),
    Mutant("dielectric_f0_zero", "castex/render/shading.py",
           "f0 = 0.04 * (1.0 - metallic) + metallic * kd", "f0 = metallic * kd",
           "dielectric F0 = 0 instead of 0.04", (f"{T_SHADE}::test_furnace_specular_is_f0_a_plus_b",)),
    Mutant("tangent_handedness_ignored", "castex/render/shading.py",
           "bitangent = sign.unsqueeze(-1) * torch.linalg.cross(n_geo, tangent)",
           "bitangent = torch.linalg.cross(n_geo, tangent)",
           "normal mapping ignores the tangent's handedness w", (f"{T_SHADE}::test_mirrored_uvs_keep_the_bitangent_up",)),
    Mutant("metal_keeps_diffuse", "castex/render/shading.py",
           "diffuse = (1.0 - metallic) * kd * light.diffuse(to_light(n))", "diffuse = kd * light.diffuse(to_light(n))",
           "metals keep a diffuse lobe", (f"{T_SHADE}::test_white_furnace_rough_metal",)),
    Mutant("reflection_is_view_direction", "castex/render/shading.py",
           "r = 2.0 * n_dot_v * n - v", "r = v", "specular looked up along v, not reflect(−v, n)",
           (f"{T_MI}[mirror-mud_road]",)),
    Mutant("dominant_direction_dropped", "castex/render/shading.py",
           "d = F.normalize(n + lean * (r - n), dim=-1)", "d = F.normalize(r, dim=-1)",
           "rough lobes looked up at r (no lean toward n)", (f"{T_MI}[metal_0.6-venice]",)),
    Mutant("dfg_fresnel_power_4", "castex/render/splitsum.py",
           "fc = (1 - vh.clamp(0, 1)) ** 5", "fc = (1 - vh.clamp(0, 1)) ** 4",
           "Schlick's (1 − v·h)^5 as ^4 in the DFG table", (f"{T_LIGHT}::test_dfg_table_matches_independent_monte_carlo",)),
    Mutant("prefilter_unweighted", "castex/render/splitsum.py",
           "out[start:start + chunk] += (val * wl[None, :, None]).sum(1)", "out[start:start + chunk] += val.sum(1)",
           "GGX prefilter drops its n·l weights", (f"{T_LIGHT}::test_uniform_sky_prefilters_to_itself",
                                                  f"{T_LIGHT}::test_specular_prefilter_matches_dense_convolution")),
    Mutant("irradiance_solid_angle_dropped", "castex/render/splitsum.py",
           "cos = (ndirs[start:start + chunk] @ ldirs.T).clamp_min(0.0) * sa",
           "cos = (ndirs[start:start + chunk] @ ldirs.T).clamp_min(0.0)",
           "irradiance quadrature without texel solid angles", (f"{T_LIGHT}::test_irradiance_of_a_linear_sky_is_closed_form",)),
    Mutant("latlong_u_mirrored", "castex/render/splitsum.py",
           "u = torch.atan2(x, -z) * (0.5 / math.pi)", "u = torch.atan2(-x, -z) * (0.5 / math.pi)",
           "lat-long longitude runs the wrong way", (f"{T_LIGHT}::test_latlong_convention_round_trip",)),
    Mutant("srgb_gamma_2_2", "castex/textures.py",
           "1.055 * x.clamp_min(0.0031308) ** (1.0 / 2.4) - 0.055", "1.055 * x.clamp_min(0.0031308) ** (1.0 / 2.2) - 0.055",
           "sRGB encode with exponent 1/2.2", (f"{T_SHADE}::test_encoding",)),
    # --- camera sampler and views ---
    Mutant("sampler_elevation_sign", "castex/camera.py",
           "elevation = lerp(cfg.elevation_deg, u[1])", "elevation = -lerp(cfg.elevation_deg, u[1])",
           "training elevation sign flipped", (f"{T_CAM}::test_training_sampler_known_answer_on_asymmetric_ranges",)),
    Mutant("sampler_azimuth_from_elevation_rn", "castex/camera.py",
           "azimuth = lerp(cfg.azimuth_deg, u[2])", "azimuth = lerp(cfg.azimuth_deg, u[1])",
           "azimuth drawn from the elevation's random number",
           (f"{T_CAM}::test_training_sampler_known_answer_on_asymmetric_ranges",)),
    Mutant("orbit_elevation_sign", "castex/camera.py",
           "torch.sin(e), torch.cos(e) * torch.cos(a)], -1)", "-torch.sin(e), torch.cos(e) * torch.cos(a)], -1)",
           "orbit eye below for positive elevation", (f"{T_CAM}::test_elevation_positive_is_above_and_straight_down_is_defined",)),
    Mutant("blender_azimuth_offset_sign", "castex/camera.py",
           "BLENDER_TO_CASTEX_AZIMUTH = 90.0", "BLENDER_TO_CASTEX_AZIMUTH = -90.0",
           "eval views: Blender azimuth offset −90°", (f"{T_CAM}::test_eval_cameras_match_blender_positions_after_axis_change",)),
    Mutant("eval_fov_full_sensor", "castex/camera.py",
           "fov = math.degrees(2 * math.atan(16.0 / 35.0))", "fov = math.degrees(2 * math.atan(32.0 / 35.0))",
           "eval fov from the full sensor width as half", (f"{T_CAM}::test_eval_cameras_match_blender_positions_after_axis_change",)),
    # --- unwrap ---
    Mutant("tangent_sign_flipped", "castex/mesh/unwrap.py",
           "sign = np.where(np.einsum(\"ij,ij->i\", np.cross(n, tan), bit) < 0, -1.0, 1.0)",
           "sign = np.where(np.einsum(\"ij,ij->i\", np.cross(n, tan), bit) > 0, -1.0, 1.0)",
           "tangent handedness w inverted", (f"{T_UNWRAP}::test_tangents_on_a_plane_and_its_mirror",)),
    Mutant("uv_raster_rows_not_flipped", "castex/mesh/unwrap.py",
           "xy = np.stack([uv[:, 0] * size, (1.0 - uv[:, 1]) * size], axis=1)",
           "xy = np.stack([uv[:, 0] * size, uv[:, 1] * size], axis=1)",
           "UV rasterization with row 0 at v = 0", (f"{T_UNWRAP}::test_row_zero_is_top",)),
    # --- export maps / profiles / gutter ---
    Mutant("normal_encoding_offset_lost", "castex/export/profiles.py",
           "enc = ((n + 1.0) * 0.5).clamp(0.0, 1.0)", "enc = (n * 0.5).clamp(0.0, 1.0)",
           "normal map written as n/2, not (n+1)/2", (f"{T_MAPS}::test_normal_encoding_and_directx_flip",)),
    Mutant("directx_flips_red", "castex/export/profiles.py",
           "n = n * torch.tensor([1.0, -1.0, 1.0])", "n = n * torch.tensor([-1.0, 1.0, 1.0])",
           "DirectX normal flips x instead of y", (f"{T_MAPS}::test_normal_encoding_and_directx_flip",)),
    Mutant("albedo_written_linear", "castex/export/profiles.py",
           "base = kd if linear_base else linear_to_srgb(kd)", "base = kd",
           "base-colour PNG not sRGB-encoded", (f"{T_MAPS}::test_albedo_is_srgb_encoded",)),
    Mutant("gutter_unbounded", "castex/export/gutter.py",
           "fill = (~mask) & (dist <= float(radius))", "fill = ~mask",
           "gutter fills the whole background", ("tests/test_export_gutter.py::test_dilate_against_brute_force_nearest_texel",)),
    # --- eval ---
    Mutant("composite_on_black", "castex/eval/metrics.py",
           "np.clip(rgb * a + 255.0 * (1.0 - a) + 0.5, 0, 255)", "np.clip(rgb * a + 0.5, 0, 255)",
           "eval renders composited on black", (f"{T_METRICS}::test_composite_on_white_known_values",)),
    # eval (issue #23 item 6): the paper protocol's metric side, against an independent scipy/numpy computation
    Mutant("paper_resize_bicubic", "castex/eval/protocol.py",
           'resize="lanczos", inception_preprocess="pytorch-fid",', 'resize="bicubic", inception_preprocess="pytorch-fid",',
           "paper protocol resizes with bicubic, not the public code's Lanczos", (T_PAPER_KID, T_PAPER)),
    Mutant("paper_kid_degree_3_first", "castex/eval/protocol.py",
           "kid_degrees=(4, 3), kid_gamma=None", "kid_degrees=(3, 4), kid_gamma=None",
           "paper protocol's KID with torchmetrics' degree 3, not the public code's degree 4", (T_PAPER_KID, T_PAPER)),
    Mutant("kid_subset_off_by_one", "castex/eval/metrics.py",
           "subset = int(min(subset_size, real.shape[0], fake.shape[0]))",
           "subset = int(min(subset_size, real.shape[0], fake.shape[0])) - 1",
           "KID subsets one image smaller than asked (not the whole set)", (T_PAPER_KID, T_PAPER)),
    Mutant("gamma_on_16bit_renders", "castex/eval/metrics.py",
           "px = np.rint(np.clip(unit, 0.0, 1.0) * 255.0).astype(np.uint8)",
           "px = np.rint(np.clip(unit, 0.0, 1.0) ** (1.0 / 2.2) * 255.0).astype(np.uint8)",
           "16-bit renders gamma-encoded again on the way to 8 bits", (T_PAPER_KID, T_PAPER)),
    Mutant("composite_as_premultiplied", "castex/eval/metrics.py",
           "np.clip(rgb * a + 255.0 * (1.0 - a) + 0.5, 0, 255)", "np.clip(rgb + 255.0 * (1.0 - a) + 0.5, 0, 255)",
           "straight-alpha renders composited as if premultiplied (edges too bright)",
           (f"{T_METRICS}::test_composite_on_white_known_values", T_PAPER)),
    # --- import (issue #23 item 6): hand-written glTF with permuted textures, factors, cutoff, transform; MTL ---
    Mutant("gltf_texture_source_ignored", "castex/mesh/load.py",
           'src = int(doc["textures"][ref["index"]]["source"])', 'src = int(ref["index"])',
           "glTF texture index used as the image index (textures[i].source ignored)",
           (f"{T_IMPORT}::test_load_maps_each_permuted_texture_to_its_own_image",)),
    Mutant("base_color_factor_ignored", "castex/mesh/load.py",
           'p["base_color_factor"] = _numbers(pbr.get("baseColorFactor"), p["base_color_factor"])',
           'p["base_color_factor"] = list(p["base_color_factor"])',
           "glTF baseColorFactor not read (stays 1)", (f"{T_IMPORT}::test_load_reads_factors_cutoff_and_transform",
                                                      f"{T_IMPORT}::test_import_maps_are_the_right_images_times_their_factors")),
    Mutant("alpha_cutoff_ignored", "castex/mesh/load.py",
           'p["alpha_cutoff"] = _number(mat.get("alphaCutoff"), 0.5)', 'p["alpha_cutoff"] = 0.5',
           "glTF alphaCutoff not read (spec default 0.5 always)",
           (f"{T_IMPORT}::test_load_reads_factors_cutoff_and_transform",)),
    Mutant("mtl_tr_not_inverted", "castex/mesh/load.py",
           '(1.0 - mtl["tr"][0] if "tr" in mtl else 1.0)', '(mtl["tr"][0] if "tr" in mtl else 1.0)',
           "MTL Tr (transparency) read as opacity", (f"{T_IMPORT}::test_obj_mtl_tr_is_one_minus_dissolve",)),
    Mutant("texture_offset_sign", "castex/mesh/material_params.py",
           "translation = np.array([[1, 0, ox], [0, 1, oy], [0, 0, 1]], dtype=np.float64)",
           "translation = np.array([[1, 0, -ox], [0, 1, -oy], [0, 0, 1]], dtype=np.float64)",
           "KHR_texture_transform offset applied with the wrong sign (export inverts it, so round trips pass)",
           (f"{T_IMPORT}::test_texture_transform_offset_moves_the_uvs_as_the_spec_says",)),
    Mutant("orm_roughness_metallic_swapped", "castex/textures.py",
           'channels = {"roughness": mr[..., 1:2], "metallic": mr[..., 2:3]}',
           'channels = {"roughness": mr[..., 2:3], "metallic": mr[..., 1:2]}',
           "metallic-roughness image read B as roughness, G as metallic",
           (f"{T_IMPORT}::test_import_maps_are_the_right_images_times_their_factors",)),
    Mutant("normal_map_not_unpacked", "castex/textures.py",
           "n = _unit(px).astype(np.float32) * 2.0 - 1.0", "n = _unit(px).astype(np.float32)",
           "normal map pixels used as the vector (no 2n − 1)",
           (f"{T_IMPORT}::test_import_maps_are_the_right_images_times_their_factors",)),
]

# The test that killed each mutant in the last full runs (bench/RESULTS.md's tables and the 2026-12-24 run of
# this runner; refresh it from a run's output; the two mitsuba-selection mutants' from the fork-server run of
# 2026-12-24 05:30 UTC).
# run_mutant runs it alone first: most mutants then cost one short pytest instead of their whole selection.
# Only an order, never the verdict: a killer that is stale, not in the mutant's selection, or that no longer
# kills it sends the mutant to its whole selection, as before.
KILLERS = {
    "noise_coefficients_swapped": "tests/test_sds.py::test_x0_inverts_the_forward_process",
    "add_noise_pure_noise": "tests/test_sds.py::test_x0_inverts_the_forward_process",
    "alpha_bar_wrong_t": "tests/test_sds.py::test_guidance_gradient_wrt_images_equals_w_residual[castex]",
    "x0_not_clamped": "tests/test_sds.py::test_x0_inverts_the_forward_process",
    "cfg_sign_flipped": "tests/test_sds.py::test_cfg_combine_closed_form",
    "stage2_condition_from_current_maps": "tests/test_sds_core.py::test_stage_2_condition_is_the_frozen_maps_render_with_the_same_views",
    "stage2_condition_not_noised": "tests/test_guidance_deepfloyd.py::test_stage2_noise_level_and_condition_reach_the_unet",
    "t_window_not_shrinking": "tests/test_sds.py::test_window_hits_its_endpoints",
    "srgb_decode_lost": "tests/test_sds_core.py::test_reference_maps_decode_the_srgb_base_colour",
    "uvs_flipped": "tests/test_render_sampling.py::test_bilinear_at_texel_centres_returns_texels",
    "sds_weight_scaled": "tests/test_sds.py::test_weightings[castex-0.48]",
    "fresnel_removed": "tests/test_render_shading.py::test_furnace_specular_is_f0_a_plus_b[coloured_metal]",
    "dielectric_f0_zero": "tests/test_render_shading.py::test_furnace_specular_is_f0_a_plus_b[black_dielectric]",
    "tangent_handedness_ignored": "tests/test_render_shading.py::test_mirrored_uvs_keep_the_bitangent_up",
    "metal_keeps_diffuse": "tests/test_render_shading.py::test_white_furnace_rough_metal",
    "reflection_is_view_direction": "tests/test_render_mitsuba.py::test_sphere_matches_converged_mitsuba[mirror-mud_road]",
    "dominant_direction_dropped": "tests/test_render_mitsuba.py::test_sphere_matches_converged_mitsuba[metal_0.6-venice]",
    "dfg_fresnel_power_4": "tests/test_light.py::test_dfg_table_matches_independent_monte_carlo",
    "prefilter_unweighted": "tests/test_light.py::test_uniform_sky_prefilters_to_itself",
    "irradiance_solid_angle_dropped": "tests/test_light.py::test_irradiance_of_a_linear_sky_is_closed_form",
    "latlong_u_mirrored": "tests/test_light.py::test_latlong_convention_round_trip",
    "srgb_gamma_2_2": "tests/test_render_shading.py::test_encoding",
    "sampler_elevation_sign": "tests/test_camera.py::test_training_sampler_known_answer_on_asymmetric_ranges",
    "sampler_azimuth_from_elevation_rn": "tests/test_camera.py::test_training_sampler_known_answer_on_asymmetric_ranges",
    "orbit_elevation_sign": "tests/test_camera.py::test_elevation_positive_is_above_and_straight_down_is_defined",
    "blender_azimuth_offset_sign": "tests/test_camera.py::test_eval_cameras_match_blender_positions_after_axis_change",
    "eval_fov_full_sensor": "tests/test_camera.py::test_eval_cameras_match_blender_positions_after_axis_change",
    "tangent_sign_flipped": "tests/test_unwrap.py::test_tangents_on_a_plane_and_its_mirror",
    "uv_raster_rows_not_flipped": "tests/test_unwrap.py::test_row_zero_is_top",
    "normal_encoding_offset_lost": "tests/test_export_maps.py::test_normal_encoding_and_directx_flip",
    "directx_flips_red": "tests/test_export_maps.py::test_normal_encoding_and_directx_flip",
    "albedo_written_linear": "tests/test_export_maps.py::test_albedo_is_srgb_encoded",
    "gutter_unbounded": "tests/test_export_gutter.py::test_dilate_against_brute_force_nearest_texel",
    "composite_on_black": "tests/test_eval_metrics.py::test_composite_on_white_known_values",
    "paper_resize_bicubic": "tests/test_eval_paper_metrics.py::test_paper_kid_of_a_few_16bit_renders_equals_an_independent_computation",
    "paper_kid_degree_3_first": "tests/test_eval_paper_metrics.py::test_paper_kid_of_a_few_16bit_renders_equals_an_independent_computation",
    "kid_subset_off_by_one": "tests/test_eval_paper_metrics.py::test_paper_kid_of_a_few_16bit_renders_equals_an_independent_computation",
    "gamma_on_16bit_renders": "tests/test_eval_paper_metrics.py::test_paper_kid_of_a_few_16bit_renders_equals_an_independent_computation",
    "composite_as_premultiplied": "tests/test_eval_metrics.py::test_composite_on_white_known_values",
    "gltf_texture_source_ignored": "tests/test_import_known_answers.py::test_load_maps_each_permuted_texture_to_its_own_image",
    "base_color_factor_ignored": "tests/test_import_known_answers.py::test_load_reads_factors_cutoff_and_transform",
    "alpha_cutoff_ignored": "tests/test_import_known_answers.py::test_load_reads_factors_cutoff_and_transform",
    "mtl_tr_not_inverted": "tests/test_import_known_answers.py::test_obj_mtl_tr_is_one_minus_dissolve",
    "texture_offset_sign": "tests/test_import_known_answers.py::test_texture_transform_offset_moves_the_uvs_as_the_spec_says",
    "orm_roughness_metallic_swapped": "tests/test_import_known_answers.py::test_import_maps_are_the_right_images_times_their_factors",
    "normal_map_not_unpacked": "tests/test_import_known_answers.py::test_import_maps_are_the_right_images_times_their_factors",
}

_IGNORE_NAMES = shutil.ignore_patterns(".git", "node_modules", "__pycache__", ".pytest_cache", "*.pyc", "castex-eval",
                                      ".mypy_cache", ".ruff_cache", "*.egg-info", "runs", "build", "dist")


def ignore(folder: str, names: list[str]) -> set[str]:
    """What the unmutated copy leaves out: caches, outputs (.gitignore's runs/, build/, dist/) and any virtualenv
    (a folder holding pyvenv.cfg: the README's `.venv` sits inside the checkout). Measured in a fresh user's clone
    whose 2.4 GB .venv the copy used to take: the runner's own process then spent 80.6 CPU-s (the copy, 46 linked
    copies of it and the closing Snapshot walk) of the test's 131 (process accounting, whole suite at load ~11)."""
    return set(_IGNORE_NAMES(folder, names)) | {n for n in names if os.path.isfile(os.path.join(folder, n, "pyvenv.cfg"))}


def copy_tree(dest: Path) -> Path:
    """The unmutated copy: a real copy of the working tree (every mutant's copy links to it, never to REPO)."""
    shutil.copytree(REPO, dest, ignore=ignore, symlinks=True)
    return dest


def link_tree(base: Path, dest: Path) -> Path:
    """A mutant's copy of ``base``: the same folders, each file a hard link to base's (measured, load ~13: copying a
    13 MB, 493-file copy of the tree with its bytecode took 0.080 CPU-s, linking it 0.012). Safe because nothing writes
    into a copy's files: ``apply`` replaces the mutated file by a new one (a fresh inode), the pytest runs write no
    bytecode (PYTHONDONTWRITEBYTECODE) and no cache (-p no:cacheprovider), and ``Snapshot`` checks at the end that
    no file of base changed (a write through a link would show there)."""
    shutil.copytree(base, dest, symlinks=True, copy_function=os.link)
    return dest


class Snapshot:
    """(inode, size, mtime) of every file of a tree, to prove at the end that no run wrote into it."""

    def __init__(self, root: Path):
        self.root, self.files = root, self._take(root)

    @staticmethod
    def _take(root: Path) -> dict[str, tuple[int, int, int]]:
        out = {}
        for dirpath, _, names in os.walk(root):
            for name in names:
                st = os.lstat(os.path.join(dirpath, name))
                out[os.path.relpath(os.path.join(dirpath, name), root)] = (st.st_ino, st.st_size, st.st_mtime_ns)
        return out

    def changed(self) -> list[str]:
        now = self._take(self.root)
        return sorted(k for k in self.files.keys() | now.keys() if self.files.get(k) != now.get(k))


def apply(mutant: Mutant, root: Path) -> None:
    path = root / mutant.path
    text = path.read_text()
    count = text.count(mutant.old)
    if count != 1:
        raise RuntimeError(f"mutant {mutant.name}: snippet occurs {count}× in {mutant.path} (expected once)")
    # the copy's file is a hard link to the unmutated copy's: unlink it and write a new file, never through it;
    # and drop its bytecode so Python compiles the mutated source (it would anyway: the mtime differs)
    path.unlink()
    path.write_text(text.replace(mutant.old, mutant.new))
    for pyc in (path.parent / "__pycache__").glob(f"{path.stem}.*.pyc"):
        pyc.unlink()


# pytest plugins of the shared environment that no test here uses: loading them (hypothesis above all)
# costs ~1.8 CPU-s per pytest start (measured: `pytest --co tests/test_sds.py` 5.2 → 3.4 CPU-s), paid by
# every one of the ~35 runs below.
UNUSED_PLUGINS = ("hypothesispytest", "anyio", "benchmark", "huggingface_hub")

# Put the tests that killed earlier mutants first (the usual mutation-testing trick): with `-x` a run ends at
# its first failure, and most mutants of one module fall to the same few unit identities. Only the order
# changes; the selection, and so whether a mutant survives, is the same.
ORDER_PLUGIN = '''
import os


def pytest_collection_modifyitems(session, config, items):
    first = [n for n in os.environ.get("CASTEX_MUTANT_FIRST", "").split("\\n") if n]
    rank = {n: i for i, n in enumerate(first)}
    items[:] = sorted(items, key=lambda item: rank.get(item.nodeid, len(rank)))
'''

# Loaded first (-p) by every run: what exists by then (torch, numpy, scipy, pytest … most of it preloaded by the
# fork server) goes to the garbage collector's permanent generation, so the collections of a run only walk what the
# run made; frozen objects are never freed, which a process about to exit does not mind; what a test makes is
# collected as before.
# A run's verdict is final once pytest has written its summary (the exit status and the FAILED lines are what
# run_subset reads), so the run then ends at once: os._exit(exit status) after flushing stdout/stderr. What that
# skips is pytest's unconfigure (its unraisable-exception cleanup runs 5 full collections, ≈ 1.2 CPU-s over the
# castex and test modules a run imported, measured with cProfile; without -W error, which this repository does not
# set, what it finds can only become a warning after the summary, never another exit status), the atexit handlers
# (the fork server's gc.unfreeze among them) and the interpreter's final collection and module teardown.
# It also lets the unmutated copy's first run write bytecode (the fork server's children inherit its
# PYTHONDONTWRITEBYTECODE as sys.dont_write_bytecode): the compiled castex modules and pytest's rewritten test
# modules then come with every mutant's linked copy instead of being compiled and rewritten in each run
# (the mutated file's own bytecode is removed by ``apply``; Python would see its new mtime anyway).
GC_PLUGIN = '''
import gc
import os
import sys

import pytest

gc.freeze()
if os.environ.get("CASTEX_MUTANT_WRITE_BYTECODE") == "1":
    sys.dont_write_bytecode = False


@pytest.hookimpl(wrapper=True, tryfirst=True)  # the outermost wrapper: after the terminal summary
def pytest_sessionfinish(session, exitstatus):
    yield
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(int(session.exitstatus))
'''
PLUGINS: list[Path] = []  # set by main: the folder holding castex_mutant_gc.py and castex_mutant_order.py


# --- fork server -------------------------------------------------------------------------------------
# Each pytest run used to be a fresh `python -m pytest` process, and most of its ~4 CPU-s went to importing
# torch, numpy, scipy, pytest (measured: `import torch` alone 2.3-2.8 CPU-s). The fork server (bench/forkserver.py,
# the one the tests' CLI runs use) is one process that imports those third-party libraries once and then forks
# one child per run; the child becomes `python -m pytest ARGS` in the copy (cwd, environment, sys.path with the
# copy first from its PYTHONPATH, argv, stdout/stderr into the run's log) and ends after pytest's summary (GC_PLUGIN).
# castex, castex_flows and the tests are never imported by the server (it refuses to fork once they are): every
# child imports them from its own copy. torch and fork: the server runs no torch op, so no OpenMP/intra-op thread
# pool exists at the fork (it refuses to fork with a second thread), and its OMP_NUM_THREADS is the children's.
# torch.distributed.tensor: torch.testing.assert_close imports it (and sympy) on its first call. diffusers,
# transformers, torchmetrics: the guidance and paper-metric tests'. A bigger preload costs a run nothing more now
# that no run ends with a collection over it (GC_PLUGIN); it did before (219 vs 135 CPU-s, CLOSING34 3.g).
PRELOAD = ("numpy", "scipy.linalg", "scipy.ndimage", "scipy.spatial", "torch", "PIL.Image", "trimesh", "embreex",
           "pydantic", "yaml", "typer", "rich", "pytest", "torch.distributed.tensor", "torch._dynamo", "diffusers",
           "transformers", "torchmetrics")
_FORKSERVER = importlib.util.spec_from_file_location("forkserver", Path(__file__).resolve().with_name("forkserver.py"))
forkserver = sys.modules.setdefault("forkserver", importlib.util.module_from_spec(_FORKSERVER))
if not hasattr(forkserver, "ForkServer"):
    _FORKSERVER.loader.exec_module(forkserver)


class ForkServer:
    """The client side: ``run`` (any thread) runs one pytest and waits for its exit status."""

    def __init__(self, env: dict[str, str]):
        self.server = forkserver.ForkServer(preload=PRELOAD, env=env)

    def run(self, cwd: Path, path: list[str], env: dict[str, str], args: list[str], log: Path,
            timeout: float) -> dict:
        """``python -m pytest ARGS`` in ``cwd`` with ``env`` (whose PYTHONPATH is ``path``), its output into
        ``log``: ``{rc, timeout, cpu}`` (past ``timeout`` s the run and its descendants are killed)."""
        assert env.get("PYTHONPATH", "") == os.pathsep.join(path)
        with open(os.devnull, "rb") as null, open(log, "wb") as out:
            rc, cpu, timed_out = self.server.run("pytest", args, env=env, cwd=str(cwd), timeout=timeout,
                                                 fds=(null.fileno(), out.fileno(), out.fileno()))
        return {"rc": rc, "timeout": timed_out, "cpu": cpu}

    def close(self) -> int:
        return self.server.close()  # waited for: its children's CPU time counts in ours (RUSAGE_CHILDREN)


SERVER: list[ForkServer] = []  # set by main (empty: --subprocess, each run a fresh `python -m pytest`)


def child_env(path: list[str], first: list[str] = (), write_bytecode: bool = False) -> dict[str, str]:
    """The environment of a pytest run (with ``path`` as PYTHONPATH); the fork server gets the same one."""
    # without the caller's PYTEST_ADDOPTS / PYTEST_PLUGINS: options or plugins of the outer pytest (e.g. a profiling
    # plugin on its PYTHONPATH) are not the mutant runs' and could change what `pytest -x` reports
    env = {**{k: v for k, v in os.environ.items() if k not in ("PYTEST_ADDOPTS", "PYTEST_PLUGINS")},
           "PYTHONPATH": os.pathsep.join(path), "PYTHONDONTWRITEBYTECODE": "1", "CASTEX_MUTANT_FIRST": "\n".join(first)}
    if write_bytecode:  # PYTHONDONTWRITEBYTECODE stays: the fork server runs only an environment like its own
        env["CASTEX_MUTANT_WRITE_BYTECODE"] = "1"  # (forkserver.STARTUP_PREFIXES); GC_PLUGIN lifts the flag
    env.setdefault("OMP_NUM_THREADS", "1")  # --jobs pytest runs share the cores (tests/conftest.py says why)
    return env


def run_subset(root: Path, subset: list[str], timeout: float, first: list[str] = (),
               plugin_dir: Path | None = None, write_bytecode: bool = False) -> tuple[bool, str, float, float, str]:
    """(passed, first failing test or '', seconds, CPU seconds, output tail) for ``pytest -x`` in ``root``;
    ``first``: node ids to run before the others (``plugin_dir`` holds ORDER_PLUGIN)."""
    plugins = plugin_dir or (PLUGINS[0] if PLUGINS else None)
    path = [str(root)] + ([str(plugins)] if plugins else [])
    env = child_env(path, first, write_bytecode)
    args = ["-x", "-q", "-p", "no:cacheprovider", "-rf"]
    if plugins:
        args += ["-p", "castex_mutant_gc"]
    for name in UNUSED_PLUGINS:
        args += ["-p", f"no:{name}"]
    if plugin_dir:
        args += ["-p", "castex_mutant_order"]
    args += subset
    t0 = time.perf_counter()
    if SERVER:
        fd, log = tempfile.mkstemp(prefix="pytest-", suffix=".log", dir=root.parent)
        os.close(fd)
        try:
            reply = SERVER[0].run(root, path, env, args, Path(log), timeout)
            out = Path(log).read_text(errors="replace")
        finally:
            os.unlink(log)
        if reply["timeout"]:
            return False, "(timeout)", time.perf_counter() - t0, reply["cpu"], ""
        returncode, cpu = reply["rc"], reply["cpu"]
    else:
        try:
            proc = subprocess.run([sys.executable, "-m", "pytest", *args], cwd=root, env=env, capture_output=True,
                                  text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return False, "(timeout)", time.perf_counter() - t0, float("nan"), ""
        returncode, out, cpu = proc.returncode, proc.stdout + proc.stderr, float("nan")  # (not per run here)
    seconds = time.perf_counter() - t0
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", out, flags=re.M)
    return returncode == 0, (failed[0] if failed else ""), seconds, cpu, out[-2000:]


def in_selection(nodeid: str, selection: tuple[str, ...]) -> bool:
    """Whether pytest collects ``nodeid`` from ``selection`` (file paths and node ids, as pytest takes them)."""
    return any(nodeid == s or nodeid.startswith(s + ("::" if "::" not in s else "[")) for s in selection)


def recorded_killer(m: Mutant) -> str:
    """``m``'s recorded killer when it is one of ``m``'s own selection (else '': the whole selection runs)."""
    killer = KILLERS.get(m.name, "")
    return killer if killer and in_selection(killer, m.tests) else ""


class Baselines:
    """The unmutated copy's verdict on each selection entry (file or node id), each run once however many
    selections share it (a kill means something only where the same test passes unmutated)."""

    def __init__(self, base: Path, timeout: float):
        self.base, self.timeout, self.lock, self.done = base, timeout, threading.Lock(), {}

    def check(self, tests: tuple[str, ...]) -> tuple[bool, str, str]:
        """(passed, first failing test, output tail) of ``tests`` on the unmutated copy."""
        with self.lock:  # one baseline run at a time
            missing = [t for t in dict.fromkeys(tests) if t not in self.done]
            if missing:
                passed, first, secs, cpu, tail = run_subset(self.base, missing, self.timeout)
                print(f"baseline of {len(missing)} more selection entries: {'pass' if passed else 'FAIL ' + first} "
                      f"({secs:.0f} s, {cpu:.1f} CPU-s)", flush=True)
                for t in missing:  # a failing run fails every entry it ran: the mutant then stops the script
                    self.done[t] = (passed, first, tail)
            bad = [self.done[t] for t in tests if not self.done[t][0]]
            return bad[0] if bad else (True, "", "")


def run_mutant(m: Mutant, base: Path, tmp: Path, timeout: float, killers: list[str], lock: threading.Lock,
               plugin_dir: Path, baselines: Baselines) -> tuple[Mutant, str, str, float, float]:
    """One mutant in its own copy of ``base`` → (mutant, status, first failing test or error, seconds, CPU-s).

    Its recorded killer (KILLERS) runs alone first; only if the mutant survives that does its whole selection
    run (after that selection's unmutated baseline). The verdict is the one the whole selection gives: a failing
    killer is a failure of the selection (``pytest -x`` would stop at some failure either way), and a mutant
    that survives its killer is judged by the selection itself."""
    root = link_tree(base, tmp / m.name)
    try:
        apply(m, root)
    except RuntimeError as exc:
        return m, "NOT APPLICABLE", str(exc), 0.0, 0.0
    killer = recorded_killer(m)
    secs = cpu = 0.0
    if killer:
        passed, failing, secs, cpu, _ = run_subset(root, [killer], timeout)
        if not passed and failing == killer:
            shutil.rmtree(root, ignore_errors=True)
            return m, "killed", failing, secs, cpu
    ok, first_base, tail = baselines.check(m.tests)
    if not ok:
        shutil.rmtree(root, ignore_errors=True)
        return m, "BASELINE FAILED", f"{first_base} fails on the unmutated copy\n{tail}", secs, cpu
    with lock:
        first = list(killers)
    passed, failing, more, more_cpu, _ = run_subset(root, list(m.tests), timeout, first, plugin_dir)
    secs, cpu = secs + more, cpu + more_cpu
    if failing and failing != "(timeout)":
        with lock:
            if failing not in killers:
                killers.insert(0, failing)
    shutil.rmtree(root, ignore_errors=True)
    return m, "survived" if passed else "killed", failing, secs, cpu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="", help="comma-separated mutant names (default: all)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per pytest run")
    ap.add_argument("--no-write", action="store_true", help="do not append to bench/RESULTS.md")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                    help="mutants run at once (default: 2, or 1 on a 1-core machine)")
    ap.add_argument("--subprocess", action="store_true",
                    help="run each pytest as a fresh `python -m pytest` process instead of a fork-server child")
    argv = sys.argv[1:] if argv is None else argv
    args = ap.parse_args(argv)
    chosen = [m for m in MUTANTS if not args.only or m.name in args.only.split(",")]
    t_start = time.perf_counter()
    load_before = Path("/proc/loadavg").read_text().split()[:3]
    rows, ok = [], True
    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    if not args.subprocess:
        env = child_env([])
        del env["PYTHONPATH"], env["CASTEX_MUTANT_FIRST"]
        SERVER.append(ForkServer(env))
    try:
        with tempfile.TemporaryDirectory(prefix="castex-mutants-") as tmp:
            base = copy_tree(Path(tmp) / "base")
            plugin_dir = Path(tmp) / "plugin"
            plugin_dir.mkdir()
            (plugin_dir / "castex_mutant_order.py").write_text(ORDER_PLUGIN)
            (plugin_dir / "castex_mutant_gc.py").write_text(GC_PLUGIN)
            PLUGINS[:] = [plugin_dir]
            # the unmutated copy first: every recorded killer must pass there (else its kill means nothing); a
            # mutant whose killer does not kill it gets its whole selection's baseline before its own run
            # (Baselines). This one run writes the bytecode the mutants' linked copies share.
            union = list(dict.fromkeys(k for m in chosen if (k := recorded_killer(m))))
            passed, first, base_secs, base_cpu, tail = (run_subset(base, union, args.timeout, write_bytecode=True)
                                                        if union else (True, "", 0.0, 0.0, ""))
            snapshot = Snapshot(base)
            print(f"baseline of the {len(union)} recorded killers: {'pass' if passed else 'FAIL ' + first} "
                  f"({base_secs:.0f} s, {base_cpu:.1f} CPU-s)", flush=True)
            if not passed:
                print(tail)
                return 2
            baselines = Baselines(base, args.timeout)
            killers: list[str] = []
            lock = threading.Lock()
            # the mutants are independent copies: run --jobs of them at once (their pytest runs wait on
            # imports and single-threaded Python much of the time, so 2 share 2 cores well)
            with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
                futures = [pool.submit(run_mutant, m, base, Path(tmp), args.timeout, killers, lock, plugin_dir,
                                       baselines) for m in chosen]
                for future in as_completed(futures):
                    m, status, first, secs, cpu = future.result()
                    ok &= status == "killed"
                    if status == "BASELINE FAILED":
                        print(f"{m.name}: {first}", flush=True)
                        pool.shutdown(wait=False, cancel_futures=True)
                        return 2
                    if status == "NOT APPLICABLE":
                        print(first, flush=True)
                    else:
                        print(f"{m.name:<36} {status:<8} {secs:6.1f} s {cpu:5.1f} CPU-s  {first}", flush=True)
                rows = [f.result() for f in futures]  # table in MUTANTS order
            changed = snapshot.changed()
            if changed:  # a run wrote into the unmutated copy (through a mutant's hard link, or a baseline run)
                print(f"the unmutated copy changed during the runs: {', '.join(changed[:10])}", flush=True)
                return 2
    finally:
        if SERVER:
            SERVER.pop().close()
    cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_all = (cpu_after.ru_utime - cpu_before.ru_utime) + (cpu_after.ru_stime - cpu_before.ru_stime)
    load_after = Path("/proc/loadavg").read_text().split()[:3]
    lines = ["", "## Mutants (bench/mutants.py)", "",
             f"- date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; command: `python bench/mutants.py"
             + (f" --only {args.only}" if args.only else "") + "`",
             f"- machine: {os.cpu_count()} CPU cores, shared; load average before/after {' '.join(load_before)} / "
             f"{' '.join(load_after)} (times are under that load)",
             f"- runs: {'each a fresh `python -m pytest` process' if args.subprocess else 'fork-server children (bench/mutants.py PRELOAD)'}; "
             f"CPU time of all of them {cpu_all:.0f} s (user + sys)",
             f"- SDS-core mutants run the fast subset ({', '.join(f'`{s}`' for s in FAST_SUBSET)}), the others their own "
             "tests (column 'tests'), each with `pytest -x` against a mutated copy",
             f"- the unmutated copy passed the {len(union)} recorded killers first, in {base_secs:.0f} s, and each "
             f"fallback selection before its mutant ran it ({len(baselines.done)} such)", "",
             "| mutant | bug | result | first failing test | run time (s) | CPU (s) |", "|---|---|---|---|---|---|"]
    for m, status, first, secs, cpu in rows:
        lines.append(f"| `{m.name}` | {m.what} (`{m.path}`) | {status} | `{first}` | {secs:.1f} | {cpu:.1f} |")
    lines.append(f"- every mutant killed: {'yes' if ok else 'NO'}; total wall time {time.perf_counter() - t_start:.0f} s")
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        with open(REPO / "bench" / "RESULTS.md", "a", encoding="utf-8") as fh:
            fh.write(text)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
