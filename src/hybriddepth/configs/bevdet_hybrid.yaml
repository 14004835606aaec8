# BEVDet with the Hybrid-depth image encoder (the paper's "w/ Hybrid-depth" row, our design):
# bevdet_r50's data, schedule and heads with hybrid_rn50_vitb14's encoder and ALIGN, started from
# a stage-1 run (runs/coarse) or a stage-2 one (a fine run's directory) in model.bev_args.init_from.
base: bevdet_r50
name: bevdet_hybrid
model:
  bev_net: bevdet_hybrid
  bev_args: {init_from: runs/coarse/stage1.safetensors}
