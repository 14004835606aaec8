# Ablation row "w/o co": Monodepth2 w/ Hybrid-depth trained directly, without the coarse stage
# (the towers start from their CLIP and DINOv2 weights).
base: monodepth2_hybrid
name: monodepth2_hybrid_wo_co
model:
  init_from: null
