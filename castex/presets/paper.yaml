# CasTex XL+L, the paper's best setting (Table 1: FID 19.5 / KID 3.0e-3 / 710 s on an A100),
# trained the way the public CasTex code trains (docs/render.md, docs/guidance.md):
# - light: an outdoor CC0 puresky HDRI at scale 2, turned randomly about +Y. castex ships the
#   mud-road puresky (same family); the paper's exact light is Poly Haven's
#   kloofendal_28d_misty_puresky_2k.hdr (--envmap kloofendal_28d_misty_puresky_2k.hdr). The public
#   loader reads the HDRI as 8-bit (clipped to [0, 1] before the ×2: a sun of 50 becomes 1), and so
#   does this preset (render.envmap_clip_8bit, bug-compatible by choice), prefiltered at envlight's
#   resolution (render.prefilter_base_res: 512, its cube faces);
# - the model sees linear radiance, unclamped (x = 2·rgb − 1);
# - stage I renders 512² and resizes bilinear + antialias to 64² (render.stage_1_mode: direct is
#   castex's faster path at the same texture mip level);
# - view prompts from the world camera azimuth of a randomly turned mesh (only top/bottom
#   informative), in the public code's words (view_prompts: object is castex's mesh-frame labels),
#   the turn being the view's light rotation (view_prompt_turn: light, as the public code couples them);
# - public-code details (issue #23): stage II renders 512² and resizes bilinear + antialias to 256²,
#   its condition render draws its own background, normal maps are normalised then clamped;
# - the optimizer: castex's TextureAdam with Adam's per-texel second moment (stage_N.optimizer).
render:
  envmap: builtin:mud_road_puresky
  envmap_scale: 2.0
  model_input: linear
  clamp_model_input: false
  stage_1_mode: downsample
  stage_1_render_size: 512
  diffuse_only: false
  envmap_clip_8bit: true
  prefilter_base_res: 512
  stage_2_resize: bilinear-antialias
stage_1:
  steps: 500
  views_per_step: 8
  resolution: 64
  lr: 0.01
  normal_projection: normalize-clamp
  optimizer: {name: texture-adam, second_moment: texel}
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-I-XL-v1.0, cfg_scale: 15.0, view_prompts: camera, view_prompt_wording: public, view_prompt_turn: light}
stage_2:
  steps: 1000
  views_per_step: 8
  resolution: 256
  lr: 0.01
  normal_projection: normalize-clamp
  condition_background: own
  optimizer: {name: texture-adam, second_moment: texel}
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-II-L-v1.0, cfg_scale: 10.0, view_prompts: camera, view_prompt_wording: public, view_prompt_turn: light}
