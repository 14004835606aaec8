# World-pretrained tiny CLIP (hybrid_tiny's image and text towers): open_clip's contrastive loss
# on the world's stills and their captions; no depth. `hybrid-depth pretrain-towers clip` runs
# it; the package ships its result as `clip_weights: world`.
stage: towers
name: towers_clip
tower: clip
batch_size: 64
optim:
  lr: 2.0e-3
  epochs: 30
trainer:
  accelerator: cpu
  devices: 1
