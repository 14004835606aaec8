# Ablation row "w/o fi-gc": the fine stage without language alignment; the decoder sees the fused
# CLIP + DINOv2 features directly (align: none). Stage 1 is the full one.
base: monodepth2_hybrid
name: monodepth2_hybrid_wo_fi_gc
model:
  depth_args: {align: none}
