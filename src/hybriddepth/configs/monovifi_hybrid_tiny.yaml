# Tests and smoke runs: the tiny Hybrid-depth net (ALIGN concat, as the demo's hybrid rows) as
# Mono-ViFI's encoder on the tiny world.
base: monovifi_tiny
name: monovifi_hybrid_tiny
model:
  depth_net: monovifi_hybrid_tiny
  depth_args: {align: concat}
