# CasTex M+L: IF-I-M then IF-II-L (Table 1: FID 22.9 / KID 4.6e-3 / 628 s).
stage_1:
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-I-M-v1.0, text_encoder_id: DeepFloyd/IF-I-M-v1.0, cfg_scale: 15.0}
stage_2:
  guidance: {name: deepfloyd-if, model_id: DeepFloyd/IF-II-L-v1.0, text_encoder_id: DeepFloyd/IF-I-M-v1.0, cfg_scale: 10.0}
