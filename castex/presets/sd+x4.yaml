# The commercially usable cascade: SD 2.1-base latent SDS (stage I, as preset `sd`), then the SD x4
# upscaler (stage II; "CreativeML Open RAIL++-M License", https://huggingface.co/stabilityai/stable-diffusion-x4-upscaler)
# conditioned on renders of the frozen stage-I maps, area-downsampled (antialiased) to 128² and noised
# with the upscaler's own low_res_scheduler — CasTex's stage-II recipe with the upscaler instead of IF-II.
# Stage II values: CasTex's IF-II ones (1000 steps, CFG 10, lr 0.01, t window 0.98→0.50 / 0.30→0.20).
# Noise level: CasTex noises IF-II's condition at level 500, a noise std of 0.71 (√(1−ᾱ), squaredcos);
# the upscaler's low_res_scheduler (scaled-linear 0.0001…0.02) reaches 0.60 at 350, its trained maximum
# (max_noise_level), the closest it can match (175 gave 0.29). The VAE encodes in fp32 (vae_dtype: the
# upscaler's config warns against a half-precision VAE). The upscaler shares SD 2's OpenCLIP-ViT/H text
# encoder, so one encoding serves both stages. Not tuned by us: no SD weights were reachable when this
# preset was written.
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
  steps: 1000
  views_per_step: 8
  resolution: 512
  condition_resolution: 128
  noise_level: 0.35
  condition_downsample: area
  lr: 0.01
  guidance:
    name: sd-x4-upscaler
    model_id: stabilityai/stable-diffusion-x4-upscaler
    text_encoder_id: stabilityai/stable-diffusion-2-1-base
    cfg_scale: 10.0
    vae_dtype: fp32
    view_prompts: object
    view_prompt_wording: castex
    view_overhead_deg: 60.0
