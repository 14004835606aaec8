"""Networks, built by name.

Depth-net contract: [0, 1] RGB images (B, 3, H, W) -> {scale s: sigmoid disparity
(B, 1, H/2^s, W/2^s)} for s in 0..3; each net applies its own input normalisation and exposes
``input_multiple`` (H and W must be multiples of it). Training, evaluation and inference never
know which net they run.

Frame interpolators (``create_vfi_net``, Mono-ViFI's IFRNet): two [0, 1] frames and a time t ->
the frame at t, its flows to both frames and their merge mask (``hybriddepth.models.ifrnet``).
"""

from hybriddepth.models import (  # noqa: F401  (registers the nets)
    hybrid,
    ifrnet,
    manydepth,
    monodepth2,
    monovifi,
    pose,
)
from hybriddepth.models.registry import (
    create_depth_net,
    create_net,
    create_pose_net,
    create_vfi_net,
    is_multi_frame,
    list_depth_nets,
    list_nets,
    list_pose_nets,
    list_vfi_nets,
    uses_neighbour_frames,
    without_weights,
)

__all__ = [
    "create_depth_net",
    "create_net",
    "create_pose_net",
    "create_vfi_net",
    "is_multi_frame",
    "list_depth_nets",
    "list_nets",
    "list_pose_nets",
    "list_vfi_nets",
    "uses_neighbour_frames",
    "without_weights",
]
