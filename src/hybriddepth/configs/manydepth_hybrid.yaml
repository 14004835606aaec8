# ManyDepth w/ Hybrid-depth: the cost volume on CLIP RN50's stride-4 layer1 features, DINOv2
# ViT-B/14 and the fusion on the current frame, ALIGN with 256 learnable depth tokens, the DPT
# decoder; started from the stage-1 checkpoint (`hybrid-depth coarse --config coarse` first).
# The paper's stage-2 schedule (AdamW 1e-4, weight decay 1e-2, batch 16, 10 epochs, StepLR) with ManyDepth's
# machinery and its R18 teacher and pose net; the paper gives no freeze epoch, so the teacher
# and pose freeze at 8 of 10, the reference's three quarters (15 of 20). The paper's StepLR
# decays at 8 as it does for Monodepth2 w/ Hybrid-depth: the reference's restart of the optimiser
# at the freeze (which would keep the rate at 1e-4) is off.
base: manydepth_r18
name: manydepth_hybrid
data:
  batch_size: 16
model:
  depth_net: manydepth_hybrid
  depth_args: {clip_weights: openai, dino_weights: true, num_tokens: 256}
  init_from: runs/coarse/stage1.safetensors
multi:
  freeze_epoch: 8
  restart_optimizer_at_freeze: false
optim:
  optimizer: adamw
  lr: 1.0e-4
  weight_decay: 1.0e-2
  epochs: 10
  lr_step_epochs: 8
  lr_gamma: 0.1
