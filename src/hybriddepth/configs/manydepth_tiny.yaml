# Tests and smoke runs: the tiny ManyDepth net, its tiny teacher and pose net on the tiny
# procedural world (paths set by the caller); teacher and pose freeze after the first epoch.
base: tiny
name: manydepth_tiny
model:
  depth_net: manydepth_tiny
  depth_args: {}
  teacher_net: monodepth2_tiny
  teacher_args: {}
multi:
  freeze_epoch: 1
optim:
  epochs: 2
