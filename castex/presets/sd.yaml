# Stable Diffusion 2.1-base latent SDS, stage I only (weights: "CreativeML Open RAIL++-M License",
# https://huggingface.co/stabilityai/stable-diffusion-2-1-base). 512² renders → 64² latents.
# Guidance values from threestudio's configs/fantasia3d-texture.yaml (SD 2.1-base SDS on PBR textures):
# CFG 100, t ∈ [0.02, 0.50]·T (fixed window), lr 0.01. Its ε-form "sds" weighting (1 − ᾱ) is exactly
# castex's x0-form "castex" weighting without the clamp (castex/guidance/stable_diffusion.py).
# Steps × views kept at CasTex stage I's 500 × 8 (4000 views; Fantasia3D: 5000 × 1). Not tuned by us:
# no SD weights were reachable when this preset was written.
# threestudio's SD guidance conventions (issue #23): renders clamped to [0, 1] before the VAE; view
# prompts in the object frame (front ±45°, overhead above 60°, threestudio's words).
render: {clamp_model_input: true}
stage_1:
  steps: 500
  views_per_step: 8
  resolution: 512
  lr: 0.01
  guidance:
    name: stable-diffusion
    model_id: stabilityai/stable-diffusion-2-1-base
    text_encoder_id: stabilityai/stable-diffusion-2-1-base
    cfg_scale: 100.0
    t_max: [0.50, 0.50]
    t_min: [0.02, 0.02]
    view_prompts: object
    view_prompt_wording: castex
    view_overhead_deg: 60.0
stage_2:
  enabled: false
