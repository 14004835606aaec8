# Monodepth2 w/ Hybrid-depth (stage 2), the paper's setting: CLIP RN50 + DINOv2 ViT-B/14 started
# from the stage-1 checkpoint (run `hybrid-depth coarse --config coarse` first), 256 learnable
# depth tokens, AdamW 1e-4 (PyTorch's weight decay 1e-2: the paper names AdamW and gives none;
# the authors' stage 2 uses the same), StepLR, 10 epochs, batch 16, 640x192, monocular, KITTI
# eigen_zhou. The paper does not give the StepLR step; 8 epochs here. monodepth2_hybrid_wo_co
# skips stage 1. Offline, point the weights at local files: model.depth_args={clip_weights:
# /path/RN50.pt, ...}.
base: monodepth2_r18
name: monodepth2_hybrid
data:
  batch_size: 16
model:
  depth_net: hybrid_rn50_vitb14
  depth_args: {clip_weights: openai, dino_weights: true, num_tokens: 256}
  init_from: runs/coarse/stage1.safetensors
optim:
  optimizer: adamw
  lr: 1.0e-4
  weight_decay: 1.0e-2
  epochs: 10
  lr_step_epochs: 8
  lr_gamma: 0.1
