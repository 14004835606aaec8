# Ablation rows "w/ L_i" (Table: loss) and "w/o co-gc" (Table: granularity calibration): stage 1
# without language guidance, the intramodal two-view loss alone. The paper describes both rows as
# this same stage-1 setting (cross-modal loss disabled, fusion and L_i unchanged).
base: coarse
name: coarse_li_only
loss:
  language_weight: 0.0
