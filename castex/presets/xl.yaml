# CasTex XL: stage I only with IF-I-XL (Table 1: FID 22.4 / KID 4.2e-3 / 174 s).
stage_1:
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-I-XL-v1.0, cfg_scale: 15.0}
stage_2:
  enabled: false
