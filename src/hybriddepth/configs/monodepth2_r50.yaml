# Monodepth2 with a ResNet-50 depth encoder; everything else as monodepth2_r18.
base: monodepth2_r18
name: monodepth2_r50
model:
  depth_net: monodepth2_r50
  depth_args: {pretrained: true}
