# Ablation: DINOv2 features only (no CLIP visual tower; the CLIP text tower still gives the prompts).
base: monodepth2_hybrid
name: hybrid_dino_only
model:
  depth_args: {clip_weights: openai, dino_weights: true, use_clip: false, num_tokens: 256}
