# Ablation: DINOv2 features only (no CLIP visual tower; the CLIP text tower still gives the prompts).
base: monodepth2_hybrid
name: hybrid_dino_only
model:
  depth_args: {clip_weights: openai, dino_weights: true, use_clip: false, num_tokens: 256}
  # Stage 1 must train this architecture: run hybrid-depth coarse --config coarse
  # name=coarse_dino_only model.depth_args="{..., use_clip: false}", then point init_from at it.
  init_from: null
