# Ablation: DINOv2 features only (no CLIP visual tower; the CLIP text tower still gives the
# prompts); started from the stage 1 of the same architecture (hybrid-depth coarse --config
# coarse_dino_only).
base: monodepth2_hybrid
name: hybrid_dino_only
model:
  depth_args: {use_clip: false}
  init_from: runs/coarse_dino_only/stage1.safetensors
