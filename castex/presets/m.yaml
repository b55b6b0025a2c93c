# CasTex M: stage I only with IF-I-M, 400M parameters (Table 1: FID 24.6 / KID 5.4e-3 / 38 s).
# The public code's light and details as in `paper` (8-bit light clip, envlight's prefilter resolution, light-coupled view labels,
# normalise-then-clamp normals; issue #23).
render: {envmap_clip_8bit: true, prefilter_base_res: 512}
stage_1:
  normal_projection: normalize-clamp
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-I-M-v1.0, text_encoder_id: DeepFloyd/IF-I-M-v1.0, cfg_scale: 15.0, view_prompt_turn: light}
stage_2:
  enabled: false
