from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def nuscenes_world(tmp_path_factory) -> Path:
    """The tiny procedural world in the nuScenes layout (3 scenes of 4 keyframes)."""
    from hybriddepth.data.synthetic.nuscenes import generate_nuscenes, resolve_config

    out = tmp_path_factory.mktemp("nuscenes")
    generate_nuscenes(out, resolve_config("tiny"), progress=False)
    return out


@pytest.fixture(scope="session")
def nusc(nuscenes_world):
    """The devkit's NuScenes of the world, loaded unmodified."""
    from hybriddepth.bev.devkit import load_nuscenes
    from hybriddepth.data.synthetic.nuscenes import VERSION

    return load_nuscenes(nuscenes_world, VERSION)
