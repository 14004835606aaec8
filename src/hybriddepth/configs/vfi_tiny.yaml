# Tests and smoke runs of the interpolator: ifrnet_tiny on the tiny procedural world (paths set by
# the caller), 48x160 crops of its 192x64 frames.
base: vfi_ifrnet_l
name: vfi_tiny
data:
  data_path: world/kitti
  train_split: world/splits/synthetic/train_files.txt
  val_split: world/splits/synthetic/val_files.txt
  height: 64
  width: 192
  crop: [48, 160]
  batch_size: 4
  num_workers: 0
model:
  vfi_net: ifrnet_tiny
optim:
  lr: 1.0e-3
  cosine_min_lr: 1.0e-4
  epochs: 1
trainer:
  accelerator: cpu
  devices: 1
  log_every_n_steps: 1
  progress_bar: false
