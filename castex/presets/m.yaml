# CasTex M: stage I only with IF-I-M, 400M parameters (Table 1: FID 24.6 / KID 5.4e-3 / 38 s).
stage_1:
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-I-M-v1.0, text_encoder_id: DeepFloyd/IF-I-M-v1.0, cfg_scale: 15.0}
stage_2:
  enabled: false
