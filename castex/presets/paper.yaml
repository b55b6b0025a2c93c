# CasTex XL+L, the paper's best setting (Table 1: FID 19.5 / KID 3.0e-3 / 710 s on an A100).
stage_1:
  steps: 500
  views_per_step: 8
  resolution: 64
  lr: 0.01
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-I-XL-v1.0, cfg_scale: 15.0}
stage_2:
  steps: 1000
  views_per_step: 8
  resolution: 256
  lr: 0.01
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-II-L-v1.0, cfg_scale: 10.0}
