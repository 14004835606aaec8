from pathlib import Path

import pytest

from support.kitti_files import make_raw_tree


@pytest.fixture
def raw_root(tmp_path: Path) -> Path:
    """A fake raw KITTI tree (``support.kitti_files.make_raw_tree``)."""
    return make_raw_tree(tmp_path / "kitti")
