# CasTex M+L: IF-I-M then IF-II-L (Table 1: FID 22.9 / KID 4.6e-3 / 628 s).
# The public code's light and details as in `paper` (8-bit light clip, envlight's prefilter resolution, light-coupled view labels,
# normalise-then-clamp normals, stage II's bilinear+antialias resize and own condition background; issue #23).
render: {envmap_clip_8bit: true, prefilter_base_res: 512, stage_2_resize: bilinear-antialias}
stage_1:
  normal_projection: normalize-clamp
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-I-M-v1.0, text_encoder_id: DeepFloyd/IF-I-M-v1.0, cfg_scale: 15.0, view_prompt_turn: light}
stage_2:
  normal_projection: normalize-clamp
  condition_background: own
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-II-L-v1.0, text_encoder_id: DeepFloyd/IF-I-M-v1.0, cfg_scale: 10.0, view_prompt_turn: light}
