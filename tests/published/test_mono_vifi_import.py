"""Mono-ViFI's interpolator files imported: every tensor of their IFRNet layout lands where our
net reads it, the size comes from the stem, the training record is listed as not imported."""

from __future__ import annotations

import pytest
import torch

from hybriddepth.checkpoint import VFI_FILE, load_network, read_card
from hybriddepth.errors import CheckpointError
from hybriddepth.published import IMPORTED_FILE, import_weights

# networks/IFRNet.py, IFRNet-S: the encoder's widths and stem kernel, and per decoder its input,
# its width and its transposed convolution's output (4 flow channels + the next level's features;
# 8 at level 1: flows, mask and the residual image Mono-ViFI drops)
ENCODER_S = ((24, 3), (36, 3), (54, 3), (72, 3))
DECODERS_S = {4: (145, 144, 58), 3: (166, 162, 40), 2: (112, 108, 28), 1: (76, 72, 8)}
SIDE_S = 24


def their_state(generator: torch.Generator) -> dict[str, torch.Tensor]:
    """IFRNet-S's state dict as Mono-ViFI saves it: convrelu = Sequential(Conv2d, PReLU)."""
    state = {}

    def convrelu(prefix: str, cin: int, cout: int, kernel: int = 3) -> None:
        state[f"{prefix}.0.weight"] = torch.randn(cout, cin, kernel, kernel, generator=generator)
        state[f"{prefix}.0.bias"] = torch.randn(cout, generator=generator)
        state[f"{prefix}.1.weight"] = torch.rand(cout, generator=generator)

    cin = 3
    for level, (channels, kernel) in enumerate(ENCODER_S, start=1):
        convrelu(f"encoder.pyramid{level}.0", cin, channels, kernel)
        convrelu(f"encoder.pyramid{level}.1", channels, channels)
        cin = channels
    for level, (cin, width, cout) in DECODERS_S.items():
        block = f"decoder{level}.convblock"
        convrelu(f"{block}.0", cin, width)
        for i, channels in ((1, width), (2, SIDE_S), (3, width), (4, SIDE_S)):
            convrelu(f"{block}.1.conv{i}", channels, channels)
        state[f"{block}.1.conv5.weight"] = torch.randn(width, width, 3, 3, generator=generator)
        state[f"{block}.1.conv5.bias"] = torch.randn(width, generator=generator)
        state[f"{block}.1.prelu.weight"] = torch.rand(width, generator=generator)
        state[f"{block}.2.weight"] = torch.randn(width, cout, 4, 4, generator=generator)
        state[f"{block}.2.bias"] = torch.randn(cout, generator=generator)
    return state


@pytest.fixture(scope="module")
def state() -> dict[str, torch.Tensor]:
    return their_state(torch.Generator().manual_seed(0))


def test_their_checkpoint_imports_tensor_for_tensor(state, tmp_path):
    source = tmp_path / "IFRNet_S_KITTI.pth"
    record = {"epoch": 150, "step_in_total": 9000, "batch_idx": 0, "optimizer": {"state": {}}}
    torch.save({"VFI": state, "height": 192, "width": 640, "vfi_scale": "small", **record}, source)

    written = import_weights("mono-vifi-vfi", source, tmp_path / "run")

    assert [p.name for p in written] == [VFI_FILE, IMPORTED_FILE]
    net, card = load_network(tmp_path / "run" / VFI_FILE, kind="vfi")
    assert (card.kind, card.name, card.height, card.width) == ("vfi", "ifrnet_s", 192, 640)
    ours = net.state_dict()
    assert sorted(ours) == sorted(state)
    assert all(torch.equal(ours[k], v) for k, v in state.items())
    report = (tmp_path / "run" / IMPORTED_FILE).read_text()
    assert all(f"`vfi: {k}`" in report for k in record)  # the training record, not imported


def test_a_plain_ifrnet_state_dict_imports_at_mono_vifis_size(state, tmp_path):
    source = tmp_path / "IFRNet_S_Vimeo90K.pth"
    torch.save(state, source)
    import_weights("mono-vifi-vfi", source, tmp_path / "run")
    card = read_card(tmp_path / "run" / VFI_FILE)
    assert (card.name, card.height, card.width) == ("ifrnet_s", 192, 640)


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda s: {**s, "encoder.pyramid1.0.0.weight": torch.zeros(32, 3, 3, 3)},
            r"encoder\.pyramid1\.0\.0\.weight is \(32, 3, 3, 3\), not IFRNet-S's",
        ),
        (
            lambda s: {k: v for k, v in s.items() if k != "encoder.pyramid1.0.0.weight"},
            r"encoder\.pyramid1\.0\.0\.weight is None",
        ),
        (
            lambda s: {k: v for k, v in s.items() if not k.startswith("decoder1.")},
            r"missing keys: .*decoder1\.convblock",
        ),
        (
            lambda s: {"VFI": s, "vfi_scale": "large"},
            r"says vfi_scale 'large', but its tensors are IFRNet-small's",
        ),
        (lambda s: {"VFI": s, "height": "192"}, r"height '192' and width 640: not a size"),
    ],
    ids=["other-stem", "no-stem", "no-decoder1", "wrong-scale", "size-not-int"],
)
def test_files_that_are_not_their_layout_stop_naming_what(state, tmp_path, change, message):
    source = tmp_path / "vfi.pth"
    torch.save(change(state), source)
    with pytest.raises(CheckpointError, match=message):
        import_weights("mono-vifi-vfi", source, tmp_path / "run")


def test_a_folder_is_not_their_file(tmp_path):
    with pytest.raises(CheckpointError, match=r"not a file; --format mono-vifi-vfi reads an"):
        import_weights("mono-vifi-vfi", tmp_path, tmp_path / "run")
