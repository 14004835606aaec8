"""A Monodepth2 weights folder imported (written in its layout by ``support.monodepth2_files``):
the imported nets must compute what Monodepth2's nets compute with those tensors."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import pytest
import torch

from hybriddepth.checkpoint import DEPTH_FILE, POSE_FILE, read_card
from hybriddepth.cli import main
from hybriddepth.errors import CheckpointError, ConfigError
from hybriddepth.inference import load_model
from hybriddepth.published import IMPORTED_FILE, import_weights
from support.monodepth2_files import (
    HEIGHT,
    WIDTH,
    reference_disparities,
    reference_pose,
    write_monodepth2_folder,
)


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> tuple[Path, Path, dict]:
    root = tmp_path_factory.mktemp("monodepth2")
    files = write_monodepth2_folder(root / "mono_192x64")
    import_weights("monodepth2", root / "mono_192x64", root / "run")
    return root / "mono_192x64", root / "run", files


def test_the_imported_depth_net_computes_what_monodepth2_computes(imported) -> None:
    _, run, files = imported
    model = load_model(run)
    images = torch.rand(2, 3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        found, expected = model.net(images), reference_disparities(files, images)
    assert sorted(found) == sorted(expected) == [0, 1, 2, 3]
    for scale in expected:
        torch.testing.assert_close(found[scale], expected[scale], atol=1e-5, rtol=1e-4)
    assert float((expected[0] - 0.5).abs().max()) > 1e-3  # the weights matter


def test_the_imported_pose_net_computes_what_monodepth2_computes(imported) -> None:
    _, run, files = imported
    model = load_model(run)  # a single-frame net: the pose net is read on its own here
    from hybriddepth.checkpoint import load_network

    pose, card = load_network(run / POSE_FILE, "pose")
    pair = torch.rand(2, 6, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        axisangle, translation = pose(pair)
        want_axisangle, want_translation = reference_pose(files, pair)
    torch.testing.assert_close(axisangle, want_axisangle, atol=1e-6, rtol=1e-4)
    torch.testing.assert_close(translation, want_translation, atol=1e-6, rtol=1e-4)
    assert (card.height, card.width) == (model.card.height, model.card.width)


def test_the_cards_and_the_report(imported) -> None:
    folder, run, _ = imported
    card = read_card(run / DEPTH_FILE)
    assert (card.name, card.options, card.height, card.width) == ("monodepth2_r18", {}, 64, 192)
    assert (card.scale, card.min_depth, card.max_depth, card.stage) == (
        "relative",
        0.1,
        100.0,
        "fine",
    )
    report = (run / IMPORTED_FILE).read_text()
    for name in ("encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth"):
        digest = hashlib.sha256((folder / name).read_bytes()).hexdigest()
        assert f"| `{folder / name}` | `{digest}` |" in report
    # each dropped tensor is named with its reason: torchvision's classifier, in both encoders
    assert report.count("encoder.fc.weight`: torchvision's ImageNet classifier") == 2
    assert sorted(p.name for p in run.iterdir()) == sorted([DEPTH_FILE, IMPORTED_FILE, POSE_FILE])


def test_a_stereo_model_is_metric_and_the_cli_imports_it(tmp_path, capsys) -> None:
    write_monodepth2_folder(tmp_path / "stereo", stereo=True, seed=3)
    code = main(
        [
            "import-weights",
            "--format",
            "monodepth2",
            str(tmp_path / "stereo"),
            "--out",
            str(tmp_path / "run"),
        ]
    )
    assert code == 0, capsys.readouterr().err
    assert read_card(tmp_path / "run" / DEPTH_FILE).scale == "metric"


# --- what is refused, by class of fault --------------------------------------------------------


def _edit(folder: Path, name: str, change) -> None:
    content = torch.load(folder / name, weights_only=True)
    change(content)
    torch.save(content, folder / name)


class _NotATensor:
    pass


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda f: _edit(
                f,
                "depth.pth",
                lambda c: c.update({"decoder.99.conv.weight": c.pop("decoder.13.conv.weight")}),
            ),
            r"depth net: not the published layout this format reads: 1 keys with no place in our "
            r"net: 'decoder\.99\.conv\.weight'; 1 missing keys: 'decoder\.heads\.3\.weight'",
        ),
        (
            lambda f: _edit(f, "depth.pth", lambda c: c.pop("decoder.0.conv.conv.bias")),
            r"1 missing keys: 'decoder\.up_in\.4\.conv\.bias'",
        ),
        (
            lambda f: _edit(
                f, "depth.pth", lambda c: c.update({"decoder.10.conv.bias": torch.zeros(2)})
            ),
            r"mis-shaped keys: 'decoder\.heads\.0\.bias' \(2,\) in the file, \(1,\) in the model",
        ),
        (
            lambda f: _edit(f, "encoder.pth", lambda c: c.pop("height")),
            r"encoder\.pth: expected the training size saved with the encoder \(height, width\), "
            r"found \{'height': None, 'width': 192\}",
        ),
        (
            lambda f: _edit(f, "encoder.pth", lambda c: c.update({"use_stereo": 1})),
            r"encoder\.pth: expected the stereo flag saved with the encoder \(use_stereo\), found "
            r"\{'use_stereo': 1\}",
        ),
        (
            lambda f: (f / "depth.pth").write_bytes((f / "depth.pth").read_bytes()[:5000]),
            r"depth\.pth: cannot be read as a plain state dict",
        ),
        (
            lambda f: torch.save({"decoder": _NotATensor()}, f / "depth.pth"),
            r"depth\.pth: cannot be read as a plain state dict \(it pickles "
            r"test_monodepth2_import\._NotATensor, which needs code to load\); nothing in it was run",
        ),
        (lambda f: (f / "encoder.pth").unlink(), r"encoder\.pth: not found"),
        (
            lambda f: _edit(
                f, "encoder.pth", lambda c: c.update({"decoder.0.conv.conv.bias": torch.zeros(256)})
            ),
            r"encoder\.pth and depth\.pth both hold 'decoder\.0\.conv\.conv\.bias'; check --format",
        ),
    ],
    ids=[
        "renamed-key",
        "missing-key",
        "mis-shaped",
        "no-height",
        "int-flag",
        "truncated",
        "pickled-object",
        "no-encoder",
        "key-in-both-files",
    ],
)
def test_a_folder_not_in_the_published_layout_stops_naming_what(tmp_path, change, message) -> None:
    folder = tmp_path / "weights"
    write_monodepth2_folder(folder)
    change(folder)
    with pytest.raises(CheckpointError, match=message):
        import_weights("monodepth2", folder, tmp_path / "run")
    assert not (tmp_path / "run" / DEPTH_FILE).exists()


def test_a_bad_destination_or_format_stops_before_reading(tmp_path) -> None:
    folder = tmp_path / "weights"
    write_monodepth2_folder(folder)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    (tmp_path / "file").write_text("x")
    for out, pattern in (
        (tmp_path / "full", "not empty"),
        (tmp_path / "file", "a file, not a folder"),
    ):
        with pytest.raises(ConfigError, match=re.escape(f"--out {out}: {pattern}")):
            import_weights("monodepth2", folder, out)
    with pytest.raises(ConfigError, match=r"--format='caffe': choose one of"):
        import_weights("caffe", folder, tmp_path / "run")
    with pytest.raises(
        CheckpointError, match=r"not a folder; --format monodepth2 reads a weights folder"
    ):
        import_weights("monodepth2", folder / "encoder.pth", tmp_path / "run")


@pytest.mark.e2e
def test_evaluate_predict_and_export_take_the_imported_run(
    imported, bad_input_env, tmp_path
) -> None:
    from hybriddepth.eval import evaluate_checkpoint

    _, run, _ = imported
    env = bad_input_env  # a tiny procedural world with its test split and ground truth
    row = evaluate_checkpoint(
        run, env.world / "kitti", env.test_split, env.gt, progress=False, device="cpu"
    )
    assert row["model"] == "monodepth2_r18" and row["resolution"] == "192x64"
    assert 0 < row["metrics"]["abs_rel"] < 10
    image = Path(__file__).parents[1] / "fixtures" / "real" / "kitti_like_test_image.jpg"
    assert (
        main(["predict", "--checkpoint", str(run), str(image), "--out", str(tmp_path / "depth")])
        == 0
    )
    assert (tmp_path / "depth" / "kitti_like_test_image_depth.npy").is_file()
    assert main(["export", "--checkpoint", str(run), "--out", str(tmp_path / "bundle")]) == 0
    assert read_card(tmp_path / "bundle" / "model.safetensors").name == "monodepth2_r18"
