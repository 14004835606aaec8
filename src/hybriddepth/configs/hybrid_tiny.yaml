# Tests and smoke runs: the tiny hybrid net on the tiny procedural world (paths set by the caller).
base: tiny
name: hybrid_tiny
model:
  depth_net: hybrid_tiny
  depth_args: {}
optim:
  optimizer: adamw
