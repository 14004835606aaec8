# Tests and smoke runs: the tiny nets on the tiny procedural world (paths set by the caller).
base: monodepth2_r18
name: tiny
data:
  data_path: world/kitti
  train_split: world/splits/synthetic/train_files.txt
  val_split: world/splits/synthetic/val_files.txt
  height: 64
  width: 192
  batch_size: 2
  num_workers: 0
  depth_shape: [64, 208]
model:
  depth_net: monodepth2_tiny
  depth_args: {}
  pose_net: posenet_tiny
  pose_args: {}
optim:
  lr: 1.0e-3
  epochs: 1
  lr_step_epochs: 1
trainer:
  accelerator: cpu
  devices: 1
  log_every_n_steps: 1
  image_log_every_n_steps: 10
  progress_bar: false
