# `hybrid-depth demo --full`: the interpolator of the Mono-ViFI rows, IFRNet-S (the one Mono-ViFI
# runs at test time) trained from scratch on the world's triplets at the demo's 320x96, crops
# scaled from Mono-ViFI's 160x576 of 640x192. No Vimeo90K weights here: from scratch, 3e-4 to
# 1e-5 (at 1e-3 it diverged: 15.1 dB held out, against 20.0 for the mean of frames -1 and +1).
# One interpolator trains and evaluates. Paths are set by `hybrid-depth demo`.
base: vfi_ifrnet_s
name: demo_vfi
data:
  data_path: world/kitti
  train_split: world/splits/synthetic/train_files.txt
  val_split: world/splits/synthetic/val_files.txt
  height: 96
  width: 320
  crop: [80, 288]
  batch_size: 4
  num_workers: 2
optim:
  lr: 3.0e-4
  cosine_min_lr: 1.0e-5
  epochs: 6
trainer:
  accelerator: cpu
  devices: 1
  log_every_n_steps: 5
