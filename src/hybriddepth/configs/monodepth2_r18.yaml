# Monodepth2 (ResNet-18, ImageNet-initialised), monocular, KITTI eigen_zhou, 640x192:
# the paper's hyperparameters (Adam 1e-4, batch 12, 20 epochs, x0.1 after 15).
name: monodepth2_r18
data:
  data_path: kitti_data
  train_split: eigen_zhou/train
  val_split: eigen_zhou/val
  height: 192
  width: 640
  frame_ids: [0, -1, 1]
  batch_size: 12
model:
  depth_net: monodepth2_r18
  depth_args: {pretrained: true}
  pose_net: posenet_r18
  pose_args: {pretrained: true}
optim:
  optimizer: adam
  lr: 1.0e-4
  epochs: 20
  lr_step_epochs: 15
  lr_gamma: 0.1
