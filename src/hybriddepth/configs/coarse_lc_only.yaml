# Ablation row "w/ L_c": stage 1 with the language-guided ranking loss alone.
base: coarse
name: coarse_lc_only
loss:
  intramodal_weight: 0.0
