"""``hybrid-depth pretrain-towers``: each pretraining learns on tiny stills, a run writes its
tower and card, and the same seed gives the same tower."""

import json

import pytest
import safetensors.torch
import torch

from hybriddepth.cli import main
from hybriddepth.config import TowersConfig, config_to_dict, load_config
from hybriddepth.data.synthetic.stills import render_stills
from hybriddepth.errors import ConfigError
from hybriddepth.train import towers

# Stills of 64x32, crops to match; the probes' 2 stills (one fits, one scores) at 320x96.
TINY = [
    "data.width=64",
    "data.height=32",
    "data.scenes=2",
    "data.frames=4",
    "data.workers=1",
    "batch_size=4",
    "optim.epochs=1",
    "probe.scenes=2",
    "probe.frames=1",
    "dino.global_crops=[28,56]",
    "dino.local_size=[14,28]",
    "dino.local_crops=2",
    "trainer.progress_bar=false",
]


@pytest.fixture(scope="module")
def batch():
    stills = render_stills(3, 2, 4, 64, 32)
    tokens = towers._tokenizer(77)(stills.captions)
    data = towers.StillsDataset(stills, tokens)
    return {k: torch.stack([data[i][k] for i in range(len(data))]) for k in data[0]}


@pytest.mark.parametrize("tower", ["clip", "dino", "resnet"])
def test_each_pretraining_s_loss_falls_in_a_few_steps(tower, batch):
    config = load_config(f"towers_{tower}", TINY, TowersConfig)
    torch.manual_seed(0)
    task = towers.TASKS[tower](config_to_dict(config))

    def loss() -> float:
        torch.manual_seed(1)  # the same crops and colours each time
        with torch.no_grad():
            return float(task.loss(batch))

    before = loss()
    optimizer = torch.optim.Adam([p for p in task.parameters() if p.requires_grad], lr=2e-3)
    for _ in range(8):
        optimizer.zero_grad()
        task.loss(batch).backward()
        optimizer.step()
        if tower == "dino":
            task.update_teacher(0.9)
    assert loss() < 0.95 * before


def test_the_teacher_is_an_ema_of_the_student():
    task = towers.DinoTask(config_to_dict(load_config("towers_dino", TINY, TowersConfig)))
    with torch.no_grad():
        for p in task.model.parameters():
            p.add_(1.0)
    teacher = [p.clone() for p in task.teacher.parameters()]
    student = [p.clone() for p in task.student().parameters()]
    task.update_teacher(0.75)
    for t, before, s in zip(task.teacher.parameters(), teacher, student, strict=True):
        torch.testing.assert_close(t, 0.75 * before + 0.25 * s)


def test_a_crop_s_labels_are_the_classes_covering_a_hundredth_of_it():
    labels = torch.zeros(1, 20, 40, dtype=torch.long)
    labels[0, :, 30:] = 4  # a car on the right
    labels[0, 0, 0:3] = 5  # 3 pixels of pole in the corner
    whole = torch.tensor([[0.0, 0.0, 40.0, 20.0]])
    assert towers.present_in_boxes(labels, whole, 7).tolist() == [[1, 0, 0, 0, 1, 0, 0]]
    corner = torch.tensor([[0.0, 0.0, 10.0, 10.0]])  # 3 of 100 pixels pole, no car
    assert towers.present_in_boxes(labels, corner, 7).tolist() == [[1, 0, 0, 0, 0, 1, 0]]


def test_colour_jitter_of_strength_0_keeps_the_images_and_a_grey_share_of_1_greys_them_all():
    images = torch.rand(4, 3, 8, 16)
    torch.testing.assert_close(towers.colour_jitter(images, 0.0, grey_share=0.0), images)
    grey = towers.colour_jitter(images, 0.0, grey_share=1.0)
    torch.testing.assert_close(grey, images.mean(1, keepdim=True).expand_as(images))
    jittered = towers.colour_jitter(images, 0.3, grey_share=0.0)
    ratio = jittered.mean((1, 2, 3)) / images.mean((1, 2, 3))
    assert ((ratio > 0.6) & (ratio < 1.4)).all() and not torch.allclose(ratio, torch.ones(4))
    flipped = towers.flip_half(images)
    assert all(
        torch.equal(f, i) or torch.equal(f, i.flip(-1))
        for f, i in zip(flipped, images, strict=True)
    )


def test_a_crop_reads_its_box():
    image = torch.arange(2 * 3 * 8 * 16, dtype=torch.float).reshape(2, 3, 8, 16)
    boxes = torch.tensor([[0.0, 0.0, 16.0, 8.0], [4.0, 2.0, 8.0, 6.0]])
    out = towers.crop(image, boxes, (8, 16))
    torch.testing.assert_close(out[0], image[0])  # the whole image, unchanged
    small = towers.crop(image, boxes, (4, 4))[1]
    torch.testing.assert_close(small, image[1, :, 2:6, 4:8])  # pixel centres on the grid


def pretrain(tmp_path, tower: str, name: str, *extra: str) -> dict:
    out = tmp_path / name
    assert main(["pretrain-towers", tower, "--out", str(out), *TINY, *extra]) == 0
    card = json.loads((out / "card.json").read_text())
    assert card["file"]["sha256"] == towers.sha256(out / "tower.safetensors")
    return card


@pytest.mark.e2e
def test_a_pretraining_writes_its_tower_and_card_and_repeats_bit_for_bit(tmp_path, capsys):
    card = pretrain(tmp_path, "dino", "a")
    again = pretrain(tmp_path, "dino", "b")
    assert card["file"]["sha256"] == again["file"]["sha256"]  # CPU: bit-identical
    assert card["probes"] == again["probes"]
    assert card["steps"] == 2 and card["stills"] == {
        "seed": 100,
        "scenes": 2,
        "frames_per_scene": 4,
        "size": [32, 64],
    }
    assert set(card["probes"]) == {"pretrained", "pretrained_fp32", "random"}
    state = safetensors.torch.load_file(str(tmp_path / "a" / "tower.safetensors"))
    assert {v.dtype for v in state.values()} == {torch.float16}
    assert "pretrained dino: 2 steps" in capsys.readouterr().out
    other = pretrain(tmp_path, "dino", "c", "seed=1")
    assert other["file"]["sha256"] != card["file"]["sha256"]


@pytest.mark.e2e
@pytest.mark.parametrize("tower", ["clip", "resnet"])
def test_the_clip_and_resnet_pretrainings_run_end_to_end(tower, tmp_path, capsys):
    card = pretrain(tmp_path, tower, tower)
    keys = {"segmentation_miou"} | (
        {"retrieval_top1", "retrieval_top5"} if tower == "clip" else set()
    )
    assert set(card["probes"]["pretrained"]) == keys
    for scores in card["probes"].values():
        assert all(0 <= v <= 1 for v in scores.values())
    assert main(["pretrain-towers", tower, "--out", str(tmp_path / tower), *TINY]) == 2
    assert "already holds a run; pass --resume" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("tower=vit", "tower='vit'"),
        ("probe.seed=100", "both 100"),
        ("data.width=100", "multiples of 32"),
        ("batch_size=0", "batch_size=0"),
        ("batch_size=9", "fewer than batch_size=9"),
        ("dino.mask_ratio=[0.5]", "give \\[low, high\\]"),
        ("dino.global_crops=[28]", "give \\[height, width\\]"),
        ("dino.teacher_temperature=0", "a positive temperature"),
        ("probe.frames=0", "probe.frames=0"),
    ],
)
def test_a_bad_tower_config_stops_naming_the_key(override, message):
    config = load_config(
        "towers_resnet",
        [o for o in TINY if not o.startswith(override.split("=")[0] + "=")] + [override],
        TowersConfig,
    )
    with pytest.raises(ConfigError, match=message):
        towers.check_towers_config(config)


def test_the_command_refuses_a_preset_of_another_tower(tmp_path, capsys):
    assert main(["pretrain-towers", "clip", "--config", "towers_dino", "--out", str(tmp_path)]) == 2
    assert "pretrains the dino tower, not clip" in capsys.readouterr().err
    for given in (["dino"], ["--config", "towers_dino"]):
        assert (
            main(["pretrain-towers", *given, "--out", str(tmp_path / "x"), "--print-config"]) == 0
        )
        printed = capsys.readouterr().out
        assert "tower: dino" in printed and f"run_dir: {tmp_path / 'x'}" in printed
    assert not (tmp_path / "x").exists()
    assert main(["pretrain-towers", "--out", str(tmp_path / "x")]) == 2
    assert "name the tower (clip, dino, resnet) or a preset" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--scenes", "1"], "probe.scenes must be 2 or more"),
        (["--frames", "0"], "probe.frames=0"),
        (["--weights", "vit=x.safetensors"], "TOWER one of"),
    ],
)
def test_probe_towers_refuses_held_out_stills_it_cannot_probe(argv, message, capsys):
    assert main(["probe-towers", *argv]) == 2
    assert message in capsys.readouterr().err
