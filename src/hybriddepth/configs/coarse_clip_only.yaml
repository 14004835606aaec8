# Stage 1 of the "CLIP only" ablation (hybrid_clip_only): the coarse stage of the paper on the
# CLIP RN50 tower alone, so that the fine stage compares towers with stage 1 in both rows.
base: coarse
name: coarse_clip_only
model:
  depth_args: {use_dino: false, dino_weights: null}
