# The frame interpolator Mono-ViFI trains depth with: IFRNet-L on KITTI triplets (frames -1, +1
# -> frame 0 at t = 0.5), Mono-ViFI's configs/vfi/IFRNet_L_KITTI.txt: 640x192 frames, 160x576
# random crops, channel / vertical / horizontal flips and time reversal, batch 16, 150 epochs,
# AdamW 1e-4 (weight decay 0.01) annealed by a cosine per step to 1e-5, gradient norm clipped to 5.
# Mono-ViFI starts from IFRNet's Vimeo90K weights (model.init_from: an imported vfi_net.safetensors,
# see hybrid-depth import-weights --format mono-vifi-vfi); without them it trains from scratch.
stage: vfi
name: vfi_ifrnet_l
data:
  data_path: kitti_data
  train_split: eigen_zhou/train
  val_split: eigen_zhou/val
  height: 192
  width: 640
  crop: [160, 576]
  batch_size: 16
model:
  vfi_net: ifrnet_l
