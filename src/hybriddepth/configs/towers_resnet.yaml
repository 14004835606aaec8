# World-pretrained ResNet-18 (Monodepth2's trunk): multi-label classes present in random crops
# of the world's stills, as ImageNet labels images; no depth. `hybrid-depth pretrain-towers
# resnet` runs it; the package ships its result as `pretrained: world`.
stage: towers
name: towers_resnet
tower: resnet
batch_size: 32
optim:
  lr: 2.0e-3
  epochs: 12
trainer:
  accelerator: cpu
  devices: 1
