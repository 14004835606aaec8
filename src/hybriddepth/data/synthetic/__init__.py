"""The procedural driving world: deterministic, ray-cast driving sequences with exact depth.

It writes the exact file formats of KITTI raw, KITTI odometry and TuSimple, so the real loaders,
the LiDAR ground-truth export and the evaluation run end to end on it, and tests can state what
must come out because the world's geometry is known.

>>> from hybriddepth.data.synthetic import generate_world, resolve_config
>>> manifest = generate_world("world", resolve_config("tiny", seed=0))  # doctest: +SKIP
"""

from hybriddepth.data.synthetic.scene import CLASS_NAMES
from hybriddepth.data.synthetic.world import (
    PRESETS,
    WorldConfig,
    generate_world,
    read_labels,
    resolve_config,
)

__all__ = [
    "CLASS_NAMES",
    "PRESETS",
    "WorldConfig",
    "generate_world",
    "read_labels",
    "resolve_config",
]
