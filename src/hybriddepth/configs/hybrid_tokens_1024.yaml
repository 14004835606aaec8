# Ablation: 1024 learnable depth tokens (the paper's token-count table; 256 is the default).
base: monodepth2_hybrid
name: hybrid_tokens_1024
model:
  depth_args: {num_tokens: 1024}
