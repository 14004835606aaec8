# Stage 1 as the authors' public code runs it, each departure from the paper a switch: DINO frozen,
# prompts in reversed order, their distance-weighted cosine for L_i, their fusion and nearest
# CLIP resizing, 224x224 inputs (they resize to 256 and crop 224 at random; no crop here).
base: coarse
name: coarse_authors
data:
  height: 224
  width: 224
model:
  depth_args: {clip_weights: openai, dino_weights: true, num_tokens: 256, fusion: authors, clip_resize: nearest}
  freeze_dino: true
  prompt_order: reversed
loss:
  intramodal: authors
