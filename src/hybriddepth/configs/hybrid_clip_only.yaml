# Ablation: CLIP features only (no DINOv2), still aligned with the learnable depth prompts.
base: monodepth2_hybrid
name: hybrid_clip_only
model:
  depth_args: {clip_weights: openai, use_dino: false, num_tokens: 256}
  # Stage 1 must train this architecture: run hybrid-depth coarse --config coarse
  # name=coarse_clip_only model.depth_args="{..., use_dino: false}", then point init_from at it.
  init_from: null
