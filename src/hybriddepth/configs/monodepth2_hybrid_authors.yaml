# The authors' public code instead of the paper: 672x224, ALIGN concat, their CLIP/DINO fusion,
# nearest CLIP resizing, no input normalisation, text embeddings/LayerNorm/projection trained,
# 30 epochs. (Their single-scale ReLU disparity head is not offered: it breaks the Monodepth2
# multi-scale loss this pipeline trains with.)
base: monodepth2_hybrid
name: monodepth2_hybrid_authors
data:
  height: 224
  width: 672
model:
  depth_args:
    clip_weights: openai
    dino_weights: true
    num_tokens: 256
    align: concat
    fusion: authors
    clip_resize: nearest
    normalise_inputs: false
    text_trainable: authors
  init_from: runs/coarse_authors/stage1.safetensors  # hybrid-depth coarse --config coarse_authors
optim:
  epochs: 30
  lr_step_epochs: 24
