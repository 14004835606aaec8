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
  # The paper preset's 1e-4. At 1e-3 stage 1 learns the ranking a little better but inflates the
  # fused features (about 6x their initial norm); under ALIGN-concat the decoder sees them raw,
  # and one of two demo runs differing only in float rounding saturated its disparity at 1 in stage 2.
  lr: 1.0e-4
  epochs: 3
  lr_step_epochs: 3
trainer:
  log_every_n_steps: 5
  progress_bar: true
