import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a hub call would otherwise retry for ~47 s
os.environ.setdefault(
    "OMP_NUM_THREADS", "1"
)  # one thread per pytest-xdist worker: no oversubscription

import pytest


@pytest.fixture(scope="session")
def write_depth_net():
    """``write(path, name, kwargs=None, **meta) -> net``: a random-weight depth net (seed 0) saved
    as training exports it, 192x64 with the standard depth range unless ``meta`` says otherwise."""
    import torch

    from hybriddepth.checkpoint import save_network
    from hybriddepth.models import create_depth_net

    def write(path, name, kwargs=None, **meta):
        kwargs = kwargs or {}
        torch.manual_seed(0)
        net = create_depth_net(name, **kwargs).eval()
        meta = dict(height=64, width=192, min_depth=0.1, max_depth=100.0, scale="relative") | meta
        save_network(path, net, "depth", name, kwargs, **meta)
        return net

    return write
