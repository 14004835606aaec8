from pathlib import Path

import pytest

from hybriddepth.data.synthetic import generate_world, resolve_config


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> Path:
    """The tiny procedural world with stereo, for the training tests."""
    out = tmp_path_factory.mktemp("world")
    generate_world(out, resolve_config("tiny", seed=1, stereo=True), progress=False)
    return out


@pytest.fixture(scope="session")
def world_paths(world) -> list[str]:
    """The config overrides that point a tiny preset at ``world``."""
    return [
        f"data.data_path={world / 'kitti'}",
        f"data.train_split={world / 'splits/synthetic/train_files.txt'}",
        f"data.val_split={world / 'splits/synthetic/val_files.txt'}",
    ]
