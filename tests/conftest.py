import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a hub call would otherwise retry for ~47 s
# One thread per pytest-xdist worker, no oversubscription; torch.compile too compiles in the
# worker (no pool of compile processes to start beside it: 85 -> 77 s for a cold compile test).
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TORCHINDUCTOR_COMPILE_THREADS", "1")

import pytest


def pytest_collection_modifyitems(items):
    """Every test not marked e2e or slow is a unit test (see pyproject's markers)."""
    for item in items:
        if not any(item.get_closest_marker(m) for m in ("e2e", "slow")):
            item.add_marker(pytest.mark.unit)


@pytest.fixture(scope="session")
def write_depth_net():
    """``write(path, name, kwargs=None, **card) -> net``: a random-weight depth net (seed 0) saved
    as training exports it, 192x64 with the standard depth range unless ``card`` says otherwise."""
    import torch

    from hybriddepth.checkpoint import NetworkCard, save_network
    from hybriddepth.models import create_depth_net

    def write(path, name, kwargs=None, **card):
        kwargs = kwargs or {}
        torch.manual_seed(0)
        net = create_depth_net(name, **kwargs).eval()
        card = dict(height=64, width=192, min_depth=0.1, max_depth=100.0, scale="relative") | card
        save_network(path, net, NetworkCard("depth", name, kwargs, **card))
        return net

    return write


@pytest.fixture(scope="session")
def relabel():
    """``relabel(source, path, raw=None, **fields) -> path``: ``source``'s tensors written to
    ``path`` under its network card with ``fields`` changed (a field given as None is removed),
    then the metadata keys in ``raw`` replaced as given."""
    import json

    from safetensors.torch import load_file, safe_open, save_file

    from hybriddepth.checkpoint import FORMAT

    def write(source, path, raw=None, **fields):
        with safe_open(str(source), framework="pt") as f:
            card = json.loads(f.metadata()["card"])
        card = {k: v for k, v in (card | fields).items() if v is not None}
        metadata = {"format": FORMAT, "card": json.dumps(card)} | (raw or {})
        save_file(load_file(str(source)), str(path), metadata=metadata)
        return path

    return write


@pytest.fixture(scope="session")
def bad_input_env(tmp_path_factory, write_depth_net, relabel):
    """The read-only inputs of the bad-input matrix (``support.bad_inputs.Env``)."""
    from support.bad_inputs import build_env

    return build_env(tmp_path_factory.mktemp("bad_inputs"), write_depth_net, relabel)
