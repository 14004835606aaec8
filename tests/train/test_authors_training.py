"""The authors' stage-2 and ManyDepth switches through the real training entry point, on tiny
nets and the tiny world: a single-scale ReLU head trains, exports and predicts; a hybrid teacher
starts from stage 1."""

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from hybriddepth.checkpoint import save_stage1
from hybriddepth.config import config_to_dict, load_config, under
from hybriddepth.models import create_depth_net
from hybriddepth.train import train
from hybriddepth.train.multiframe import MultiFrameDepthTask

pytestmark = pytest.mark.e2e  # runs of the commands, end to end

# monodepth2_hybrid_authors' net options on the tiny net (its own token count)
STAGE2 = (
    "{align: concat, align_scale: 100.0, text_norm: frobenius, fusion: authors, "
    "clip_resize: nearest, clip_normalisation: none, dino_normalisation: none, "
    "text_trainable: authors, dino_trainable: last_block, decoder: authors}"
)
# manydepth_hybrid_authors' student and teacher
STUDENT = dict(
    align="concat",
    align_scale=100.0,
    text_norm="frobenius",
    fusion="authors",
    clip_resize="nearest",
    clip_normalisation="imagenet",
    dino_normalisation="none",
    text_trainable="all",
    dino_trainable="none",
    decoder="authors",
)
TEACHER = dict(STUDENT, clip_normalisation="none")
LIVE_HEAD_SEED = 1  # about half the initialisations of the ReLU head give zero disparity


def _yaml(options: dict) -> str:
    return "{" + ", ".join(f"{k}: {v}" for k, v in options.items()) + "}"


def test_the_authors_stage_2_trains_a_single_relu_scale_and_predicts(world_paths, tmp_path):
    from hybriddepth.inference import DepthPredictor

    overrides = [
        f"run_dir={tmp_path / 'run'}",
        f"seed={LIVE_HEAD_SEED}",
        "trainer.max_steps=3",
        "data.val_split=",
        "data.height=56",  # the authors' head tiles the DINO patch grid: multiples of 14
        "data.width=196",
        f"model.depth_args={STAGE2}",
        "model.pose_args={input_normalisation: none}",
    ]
    overrides = under(world_paths, overrides)
    config = load_config("hybrid_tiny", overrides)
    torch.manual_seed(LIVE_HEAD_SEED)
    initial = create_depth_net("hybrid_tiny", **config.model.depth_args).state_dict()
    run = train(config)
    trained = load_file(str(run / "depth_net.safetensors"))
    moved = [
        k for k in initial if k.startswith("decoder.") and not torch.equal(initial[k], trained[k])
    ]
    assert moved, "the head learnt nothing (a dead ReLU head?)"
    frozen_dino = [k for k in initial if k.startswith("encoder.dino.") and "blocks.3." not in k]
    assert all(torch.equal(initial[k], trained[k]) for k in frozen_dino)  # only the last block
    result = DepthPredictor.from_checkpoint(run, device="cpu").infer(
        np.random.default_rng(0).integers(0, 255, (70, 240, 3), dtype=np.uint8)
    )
    assert result.disparity.shape == (70, 240) and (result.disparity >= 0).all()


def test_the_authors_manydepth_starts_student_and_hybrid_teacher_from_stage_1(
    world_paths, tmp_path
):
    torch.manual_seed(3)
    source = create_depth_net("hybrid_tiny", **STUDENT)
    stage1 = save_stage1(tmp_path / "stage1.safetensors", source.stage1_modules(), {})
    overrides = [
        f"run_dir={tmp_path / 'run'}",
        f"seed={LIVE_HEAD_SEED}",
        "trainer.max_steps=2",
        "data.val_split=",
        "data.batch_size=1",
        "data.height=224",  # the matching's 32 and the head's 14
        "data.width=224",
        f"model.depth_args={_yaml(STUDENT)}",
        "model.teacher_net=hybrid_tiny",
        f"model.teacher_args={_yaml(TEACHER)}",
        f"model.init_from={stage1}",
        f"model.teacher_init_from={stage1}",
        "trainer.gradient_clip_val=10.0",
    ]
    overrides = under(world_paths, overrides)
    config = load_config("manydepth_hybrid_tiny", overrides)
    task = MultiFrameDepthTask(config_to_dict(config))
    state = load_file(str(stage1))
    for net in (task.depth_net.hybrid, task.teacher):
        loaded = {f"encoder.{k}": v for k, v in net.encoder.state_dict().items()}
        loaded |= {f"text.{k}": v for k, v in net.prompts.text.state_dict().items()}
        assert all(torch.equal(loaded[k], v) for k, v in state.items())
    assert task.depth_net.num_scales == task.teacher.num_scales == 1
    run = train(config)
    assert (run / "teacher_net.safetensors").is_file() and (run / "depth_net.safetensors").is_file()


def test_a_missing_teacher_stage_1_file_names_its_key(world_paths, tmp_path):
    from hybriddepth.errors import DataError

    overrides = [
        *world_paths,
        "model.teacher_net=hybrid_tiny",
        f"model.teacher_init_from={tmp_path / 'absent'}",
    ]
    config = load_config("manydepth_hybrid_tiny", overrides)
    with pytest.raises(DataError, match=r"absent.*model\.teacher_init_from=null"):
        MultiFrameDepthTask(config_to_dict(config))
