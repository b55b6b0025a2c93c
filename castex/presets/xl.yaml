# CasTex XL: stage I only with IF-I-XL (Table 1: FID 22.4 / KID 4.2e-3 / 174 s).
# The public code's light and details as in `paper` (8-bit light clip, envlight's prefilter resolution, light-coupled view labels,
# normalise-then-clamp normals; issue #23).
render: {envmap_clip_8bit: true, prefilter_base_res: 512}
stage_1:
  normal_projection: normalize-clamp
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-I-XL-v1.0, cfg_scale: 15.0, view_prompt_turn: light}
stage_2:
  enabled: false
