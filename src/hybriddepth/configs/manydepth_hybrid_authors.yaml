# The authors' ManyDepth variant (DESIGN section 6): the cost volume on CLIP layer1 only, DINO
# frozen, 128 tokens, with their other departures from the paper (monodepth2_hybrid_authors):
# 672x224, ALIGN concat, their fusion, nearest CLIP resizing, no input normalisation, text
# embeddings/LayerNorm/projection trained, and their 30 epochs (teacher and pose frozen at 22, the
# reference's three quarters).
base: manydepth_hybrid
name: manydepth_hybrid_authors
data:
  height: 224
  width: 672
model:
  depth_args:
    clip_weights: openai
    dino_weights: true
    num_tokens: 128
    freeze_dino: true
    align: concat
    fusion: authors
    clip_resize: nearest
    normalise_inputs: false
    text_trainable: authors
  init_from: runs/coarse_authors/stage1.safetensors  # hybrid-depth coarse --config coarse_authors
multi:
  freeze_epoch: 22
optim:
  epochs: 30
  lr_step_epochs: 24
