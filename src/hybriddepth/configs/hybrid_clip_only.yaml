# Ablation: CLIP features only (no DINOv2), still aligned with the learnable depth prompts;
# started from the stage 1 of the same architecture (hybrid-depth coarse --config coarse_clip_only).
base: monodepth2_hybrid
name: hybrid_clip_only
model:
  depth_args: {use_dino: false, dino_weights: null}
  init_from: runs/coarse_clip_only/stage1.safetensors
