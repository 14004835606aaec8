# The demo's stage 1: the tiny Hybrid-depth net (with demo_hybrid's options, so that the fine
# stage can load it) ranks lane patches of the procedural world's TuSimple labels, at the fine
# stage's 320x96. Paths are set by `hybrid-depth demo`.
base: coarse_tiny
name: demo_coarse
data:
  height: 96
  width: 320
  batch_size: 4
  num_workers: 2
model:
  depth_args: {align: concat}
optim:
  epochs: 3
  lr_step_epochs: 3
trainer:
  log_every_n_steps: 5
  progress_bar: true
