# Tests and smoke runs: the tiny Mono-ViFI net and pose net on the tiny world, with a tiny
# interpolator (vifi.vfi_from set by the caller: a train-vfi run of vfi_tiny).
base: tiny
name: monovifi_tiny
model:
  depth_net: monovifi_tiny
vifi:
  vfi_from: runs/vfi_tiny/vfi_net.safetensors
optim:
  optimizer: adamw
  weight_decay: 1.0e-2
trainer:
  gradient_clip_val: 5.0
