# `hybrid-depth demo --full`: ManyDepth w/ Hybrid-depth, the tiny net (hybrid_tiny's towers, the
# cost volume on its CLIP stride-4 map) coarse to fine from the demo's stage 1, with
# demo_manydepth's teacher, pose net and schedule, and demo_hybrid's optimiser.
base: demo_manydepth
name: demo_manydepth_hybrid
model:
  depth_net: manydepth_hybrid_tiny
  depth_args: {align: concat}
  init_from: runs/demo_coarse/stage1.safetensors
optim:
  optimizer: adamw
  lr: 1.0e-3
