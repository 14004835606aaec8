# Tests and smoke runs: the tiny ManyDepth w/ Hybrid-depth net (hybrid_tiny's towers, ALIGN
# concat as the demo's hybrid row) with the tiny teacher and pose net on the tiny world.
base: manydepth_tiny
name: manydepth_hybrid_tiny
model:
  depth_net: manydepth_hybrid_tiny
  depth_args: {align: concat}
optim:
  optimizer: adamw
