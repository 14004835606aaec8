# The demo's "w/o co" row: demo_hybrid trained without the coarse stage, from random towers.
base: demo_hybrid
name: demo_hybrid_wo_co
model:
  init_from: null
