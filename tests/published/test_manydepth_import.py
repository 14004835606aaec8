"""A ManyDepth weights folder (``KITTI_MR``'s layout) imported: the matching encoder's tensors
renamed from ManyDepth's layer0/layer1 split, the tracked depth range, the teacher and the pose
net, each checked against what ManyDepth computes with the same tensors."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from hybriddepth.checkpoint import DEPTH_FILE, TEACHER_FILE, load_network, read_card
from hybriddepth.inference import load_model
from hybriddepth.published import IMPORTED_FILE, import_weights
from support.monodepth2_files import (
    HEIGHT,
    POSE_LAYOUT,
    WIDTH,
    decoder_layout,
    encoder_features,
    random_tensors,
    reference_decoder,
    resnet18_state,
)

BINS = 96


def _matching_encoder(generator: torch.Generator) -> dict:
    """ManyDepth's ResnetEncoderMatching: torchvision's ResNet-18 as layer0 = (conv1, bn1, relu),
    layer1 = (maxpool, layer1), layer2..4; the prematching and reduce convolutions; the
    back-projection grid it keeps as parameters; the size and the tracked depth range."""
    resnet = {k[len("encoder.") :]: v for k, v in resnet18_state(3, generator).items()}
    state = {"layer0.0.weight": resnet.pop("conv1.weight")}
    for key in list(resnet):
        if key.startswith("bn1."):
            state[f"layer0.1.{key[4:]}"] = resnet.pop(key)
        elif key.startswith("layer1."):
            state[f"layer1.1.{key[7:]}"] = resnet.pop(key)
        elif key.startswith(("layer2.", "layer3.", "layer4.")):
            state[key] = resnet.pop(key)
    h, w = HEIGHT // 4, WIDTH // 4
    state |= {
        "prematching_conv.0.weight": torch.randn(16, 64, 1, 1, generator=generator),
        "prematching_conv.0.bias": torch.zeros(16),
        "reduce_conv.0.weight": torch.randn(64, 64 + BINS, 3, 3, generator=generator) * 0.02,
        "reduce_conv.0.bias": torch.randn(64, generator=generator) * 0.02,
        "backprojector.id_coords": torch.zeros(2, h, w),
        "backprojector.ones": torch.ones(BINS, 1, h * w),
        "backprojector.pix_coords": torch.zeros(BINS, 3, h * w),
        "height": HEIGHT,
        "width": WIDTH,
        "min_depth_bin": 0.4,
        "max_depth_bin": torch.tensor(21.5),
    }
    return state


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("manydepth")
    folder, generator = root / "KITTI_MR", torch.Generator().manual_seed(0)
    folder.mkdir()
    files = {
        "encoder.pth": _matching_encoder(generator),
        "depth.pth": random_tensors(decoder_layout(), generator),
        "mono_encoder.pth": resnet18_state(3, generator),
        "mono_depth.pth": random_tensors(decoder_layout(), generator),
        "pose_encoder.pth": resnet18_state(6, generator),
        "pose.pth": random_tensors(POSE_LAYOUT, generator),
    }
    for name, content in files.items():
        torch.save(content, folder / name)
    import_weights("manydepth", folder, root / "run")
    return root / "run", files


def test_the_multi_frame_net_without_lookups_computes_what_manydepth_computes(imported) -> None:
    """With no lookup frame the cost volume is empty (zeros, confidence 0): ManyDepth's encoder
    is layer0, layer1, reduce(cat[features, 0]), layer2..4, then its decoder, whose stride-4
    skip is layer1's map before the reduction."""
    run, files = imported
    model = load_model(run)
    assert model.multi_frame and model.lookups == (-1,)
    images = torch.rand(2, 3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(1))
    enc = files["encoder.pth"]
    resnet = {"encoder.conv1.weight": enc["layer0.0.weight"]}
    resnet |= {f"encoder.bn1.{k[9:]}": v for k, v in enc.items() if k.startswith("layer0.1.")}
    resnet |= {f"encoder.layer1.{k[9:]}": v for k, v in enc.items() if k.startswith("layer1.1.")}
    resnet |= {
        f"encoder.{k}": v for k, v in enc.items() if k.startswith(("layer2", "layer3", "layer4"))
    }
    resnet |= {"encoder.fc.weight": torch.zeros(1000, 512), "encoder.fc.bias": torch.zeros(1000)}
    stem = encoder_features(resnet, images, 3)[:2]
    matched = F.relu(
        F.conv2d(
            torch.cat([stem[1], torch.zeros(2, BINS, *stem[1].shape[-2:])], 1),
            enc["reduce_conv.0.weight"],
            enc["reduce_conv.0.bias"],
            padding=1,
        )
    )
    import torchvision

    net = torchvision.models.resnet18()
    net.load_state_dict({k[len("encoder.") :]: v for k, v in resnet.items()})
    net.eval()
    features = [*stem, net.layer2(matched)]  # the stride-4 skip is the unmatched map
    for layer in (net.layer3, net.layer4):
        features.append(layer(features[-1]))
    with torch.no_grad():
        expected = reference_decoder(files["depth.pth"], features)
        found = model.net(images)
    for scale in expected:
        torch.testing.assert_close(found[scale], expected[scale], atol=1e-5, rtol=1e-4)


def test_the_tracked_range_the_teacher_and_the_card(imported) -> None:
    run, files = imported
    card = read_card(run / DEPTH_FILE)
    assert (card.name, card.matching_frames, card.height, card.width) == (
        "manydepth_r18",
        1,
        HEIGHT,
        WIDTH,
    )
    net, _ = load_network(run / DEPTH_FILE)
    assert net.tracker.min_depth.item() == pytest.approx(0.4)
    assert net.tracker.max_depth.item() == pytest.approx(21.5)
    teacher, teacher_card = load_network(run / TEACHER_FILE)
    assert teacher_card.name == "monodepth2_r18"
    images = torch.rand(1, 3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(2))
    mono = {"encoder.pth": files["mono_encoder.pth"], "depth.pth": files["mono_depth.pth"]}
    with torch.no_grad():
        expected = reference_decoder(
            mono["depth.pth"], encoder_features(mono["encoder.pth"], images, 3)
        )
        torch.testing.assert_close(teacher(images)[0], expected[0], atol=1e-5, rtol=1e-4)
    report = (run / IMPORTED_FILE).read_text()
    assert (
        "`depth net: prematching_conv.0.weight`: a convolution ManyDepth's encoder defines and never calls"
        in report
    )
    assert "`depth net: backprojector.pix_coords`" in report


@pytest.mark.e2e
def test_the_imported_run_evaluates_in_every_mode(imported, bad_input_env) -> None:
    from hybriddepth.eval import evaluate_checkpoint

    run, _ = imported
    env = bad_input_env
    for mode in ("previous", "zero_cost_volume", "teacher"):
        row = evaluate_checkpoint(
            run,
            env.world / "kitti",
            env.test_split,
            env.gt,
            progress=False,
            device="cpu",
            mode=mode,
        )
        assert row["mode"] == mode and 0 < row["metrics"]["abs_rel"] < 10


def test_a_folder_given_with_another_format_stops_naming_the_keys(tmp_path, imported) -> None:
    """The ManyDepth folder read as Monodepth2's, and Monodepth2's as the authors': neither fits."""
    from hybriddepth.errors import CheckpointError
    from support.monodepth2_files import write_monodepth2_folder

    folder = tmp_path / "KITTI_MR"
    folder.mkdir()
    for name, content in imported[1].items():
        torch.save(content, folder / name)
    with pytest.raises(
        CheckpointError, match=r"encoder\.pth: non-tensor entries \['min_depth_bin'\]"
    ):
        import_weights("monodepth2", folder, tmp_path / "a")
    write_monodepth2_folder(tmp_path / "mono")
    with pytest.raises(CheckpointError, match=r"0 depth tokens .*not the encoder of the authors'"):
        import_weights("hybrid-depth-authors", tmp_path / "mono", tmp_path / "b")
    with pytest.raises(
        CheckpointError, match=r"non-tensor entries \['use_stereo'\] .*check --format"
    ):
        import_weights("manydepth", tmp_path / "mono", tmp_path / "c")
