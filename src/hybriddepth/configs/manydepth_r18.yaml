# ManyDepth (Watson et al., CVPR 2021), the reference's hyperparameters: the multi-frame
# ResNet-18 net with a 96-bin cost volume (linear bins, adaptive range) on the previous frame,
# a single-frame Monodepth2-R18 teacher and the R18 pose net, all ImageNet-initialised; Adam
# 1e-4, batch 12, 20 epochs, StepLR step 15; teacher and pose frozen at epoch 15, when the
# reference starts a new optimiser and schedule (so its rate never decays); static-camera and
# zero-pose augmentation (25% each), motion masking; monocular, KITTI eigen_zhou, 640x192.
base: monodepth2_r18
name: manydepth_r18
model:
  depth_net: manydepth_r18
  depth_args: {pretrained: true, num_depth_bins: 96, binning: linear}
  teacher_net: monodepth2_r18
  teacher_args: {pretrained: true}
multi:
  num_matching_frames: 1
  freeze_epoch: 15
  restart_optimizer_at_freeze: true
  motion_masking: true
  matching_augmentation: true
