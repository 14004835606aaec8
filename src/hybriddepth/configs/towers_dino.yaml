# World-pretrained tiny DINOv2-style ViT (hybrid_tiny's): self-distillation with an EMA teacher,
# centring, sharpening and multi-crop on the world's stills; no labels. `hybrid-depth
# pretrain-towers dino` runs it; the package ships its result as `dino_weights: world`.
stage: towers
name: towers_dino
tower: dino
batch_size: 32
optim:
  lr: 1.0e-3
  weight_decay: 0.04
  epochs: 30
trainer:
  accelerator: cpu
  devices: 1
