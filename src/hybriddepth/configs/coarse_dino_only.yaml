# Stage 1 of the "DINOv2 only" ablation (hybrid_dino_only): the coarse stage of the paper on the
# DINOv2 ViT-B/14 tower alone (CLIP's text tower still gives the prompts).
base: coarse
name: coarse_dino_only
model:
  depth_args: {use_clip: false}
