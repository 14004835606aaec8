# Tests and the demo: the tiny BEVDet with the tiny Hybrid-depth net (hybrid_tiny) as its image
# encoder, bevdet_r50_tiny's data and schedule.
base: bevdet_r50_tiny
name: bevdet_hybrid_tiny
model:
  bev_net: bevdet_hybrid_tiny
  bev_args: {}
