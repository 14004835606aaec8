# IFRNet-S, the interpolator Mono-ViFI runs at test time (configs/vfi/IFRNet_S_KITTI.txt): the
# same training as IFRNet-L's.
base: vfi_ifrnet_l
name: vfi_ifrnet_s
model:
  vfi_net: ifrnet_s
