# Ablation: 128 learnable depth tokens (the paper's token-count table; 256 is the default).
base: monodepth2_hybrid
name: hybrid_tokens_128
model:
  depth_args: {num_tokens: 128}
