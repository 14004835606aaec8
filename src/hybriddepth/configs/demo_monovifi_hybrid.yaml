# `hybrid-depth demo --full`: Mono-ViFI w/ Hybrid-depth, the tiny net (hybrid_tiny's towers and
# ALIGN-concat as the shared encoder) started from the demo's coarse-to-fine hybrid run, with
# demo_monovifi's interpolator and schedule.
base: demo_monovifi
name: demo_monovifi_hybrid
model:
  depth_net: monovifi_hybrid_tiny
  depth_args: {align: concat}
vifi:
  start_from: runs/demo_hybrid
