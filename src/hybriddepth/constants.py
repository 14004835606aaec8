"""Constants shared by the configuration, the command line, the networks, the losses and the
evaluation.

This module imports nothing: ``hybriddepth.config`` reads it without pulling in torch.
"""

# Monodepth2's depth range: the depth a network's disparity 1 (nearest) and 0 (farthest) stand
# for, in metres for a stereo-trained net (after the x5.4 of its 0.1 baseline), otherwise in the
# training's own unit.
MIN_DEPTH = 0.1
MAX_DEPTH = 100.0

# Metres per unit of depth of stereo-trained models: they assume a baseline of 0.1 units, and the
# KITTI rig's is 0.54 m.
STEREO_SCALE_FACTOR = 5.4

# The published formats ``hybrid-depth import-weights`` reads (``hybriddepth.published``).
IMPORT_FORMATS = (
    "monodepth2",
    "manydepth",
    "hybrid-depth-authors",
    "hybrid-depth-authors-stage1",
    "mono-vifi",
    "mono-vifi-vfi",
)

# The towers ``hybrid-depth pretrain-towers`` pretrains and the package ships, by the ``world`` tag.
TOWERS = ("clip", "dino", "resnet")

# What ``hybrid-depth predict --save`` writes per input (``hybriddepth.inference.outputs``).
SAVE_FORMATS = ("npy", "png16", "color", "ply")

# Stage 1's rank words, farthest first: rank prompt i is meant for lane patch i.
RANK_WORDS = (
    "very distant",
    "distant",
    "slightly distant",
    "neither close nor distant",
    "slightly close",
    "close",
    "very close",
)
