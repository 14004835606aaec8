"""The typed run configuration: presets, ``base`` inheritance, overrides, errors, saving."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import pytest
import yaml

from hybriddepth.config import (
    BEVConfig,
    CoarseConfig,
    RunConfig,
    TowersConfig,
    VFIConfig,
    _StrictLoader,
    coarse_run_name,
    config_from_dict,
    config_to_dict,
    list_presets,
    load_config,
    parse_override,
    preset_stage,
    save_config,
    vfi_run_name,
)
from hybriddepth.errors import ConfigError, check_choice
from hybriddepth.models import (
    create_depth_net,
    is_multi_frame,
    list_depth_nets,
    list_pose_nets,
    list_vfi_nets,
    uses_neighbour_frames,
)
from hybriddepth.models.registry import WEIGHT_OPTIONS, _registry


def _write(path, text):
    path.write_text(text)
    return path


def test_the_documented_presets_ship():
    assert {"demo", "monodepth2_ms_r18", "monodepth2_r18", "monodepth2_r50", "tiny"} <= set(
        list_presets()
    )


COARSE_PRESETS = [p for p in list_presets() if preset_stage(p) == "coarse"]
VFI_PRESETS = [p for p in list_presets() if preset_stage(p) == "vfi"]
FINE_PRESETS = [p for p in list_presets() if preset_stage(p) == "fine"]
BEV_PRESETS = [p for p in list_presets() if preset_stage(p) == "bev"]
TOWER_PRESETS = [p for p in list_presets() if preset_stage(p) == "towers"]


def test_every_preset_is_of_one_stage_and_the_coarse_ones_say_so_in_their_name():
    stages = COARSE_PRESETS + VFI_PRESETS + FINE_PRESETS + BEV_PRESETS + TOWER_PRESETS
    assert sorted(stages) == list_presets()
    assert TOWER_PRESETS == ["towers_clip", "towers_dino", "towers_resnet"]
    assert COARSE_PRESETS == [p for p in list_presets() if "coarse" in p]
    assert VFI_PRESETS == ["demo_vfi", "vfi_ifrnet_l", "vfi_ifrnet_s", "vfi_tiny"]
    assert BEV_PRESETS == [p for p in list_presets() if p.startswith("bevdet_")]


@pytest.mark.parametrize("preset", BEV_PRESETS)
def test_every_bev_preset_loads_and_names_a_registered_detector(preset):
    from hybriddepth.models import list_nets

    config = load_config(preset, kind=BEVConfig)
    assert config.name == preset and config.stage == "bev"
    assert config.model.bev_net in list_nets("bev") and config.model.bev_net in preset


def test_the_bevdet_r50_preset_trains_as_bevdets_config_says():
    """configs/bevdet/bevdet-r50.py: AdamW 2e-4, weight decay 1e-7, gradient norm 5, 24 epochs,
    batch 8 per GPU, 256x704 inputs, nuScenes' ten classes."""
    config = load_config("bevdet_r50", kind=BEVConfig)
    optim, data = config.optim, config.data
    assert (optim.optimizer, optim.lr, optim.weight_decay, optim.epochs) == (
        "adamw",
        2e-4,
        1e-7,
        24,
    )
    assert config.trainer.gradient_clip_val == 5.0 and data.batch_size == 8
    assert data.image_size == [256, 704] and len(data.classes) == 10
    assert config.model.bev_args == {"pretrained": True}


@pytest.mark.parametrize("preset", FINE_PRESETS)
def test_every_fine_preset_loads_and_names_registered_nets(preset):
    config = load_config(preset)
    assert isinstance(config, RunConfig)
    assert config.name == preset
    assert config.model.depth_net in list_depth_nets()
    assert config.model.pose_net in list_pose_nets()


@pytest.mark.parametrize("preset", VFI_PRESETS)
def test_every_vfi_preset_loads_and_names_a_registered_interpolator(preset):
    config = load_config(preset, kind=VFIConfig)
    assert config.name == preset and config.stage == "vfi"
    assert config.model.vfi_net in list_vfi_nets()


def test_the_ifrnet_presets_train_as_mono_vifis_configs_say():
    """configs/vfi/IFRNet_{L,S}_KITTI.txt and options.py: AdamW 1e-4 (decay 0.01) to 1e-5 by a
    per-step cosine, 150 epochs, batch 16, 640x192 cropped to 576x160, gradient norm 5."""
    for preset, net in (("vfi_ifrnet_l", "ifrnet_l"), ("vfi_ifrnet_s", "ifrnet_s")):
        config = load_config(preset, kind=VFIConfig)
        optim, data = config.optim, config.data
        assert config.model.vfi_net == net
        assert (optim.optimizer, optim.lr, optim.weight_decay) == ("adamw", 1e-4, 1e-2)
        assert (optim.scheduler, optim.cosine_min_lr, optim.epochs) == ("cosine", 1e-5, 150)
        assert (data.height, data.width, data.crop, data.batch_size) == (192, 640, [160, 576], 16)
        assert config.trainer.gradient_clip_val == 5.0


@pytest.mark.parametrize("preset", COARSE_PRESETS)
def test_every_coarse_preset_loads_and_names_a_hybrid_net(preset):
    config = load_config(preset, kind=CoarseConfig)
    assert config.name == preset and config.stage == "coarse"
    assert config.model.depth_net.startswith("hybrid_")


# Options that leave the encoder and text tower (what a stage-1 checkpoint holds) unchanged.
_FINE_ONLY_OPTIONS = {"align", "align_scale", "text_norm", "num_tokens", "decoder"}
_FINE_ONLY_OPTIONS |= {
    "clip_normalisation",
    "dino_normalisation",
    "text_trainable",
    "dino_trainable",
}
_FINE_ONLY_OPTIONS |= {"num_depth_bins", "binning"}  # the multi-frame nets'
# A multi-frame Hybrid-depth net holds the single-frame net whose stage 1 it loads.
_SINGLE_FRAME = {
    "manydepth_hybrid": "hybrid_rn50_vitb14",
    "manydepth_hybrid_tiny": "hybrid_tiny",
    "monovifi_hybrid": "hybrid_rn50_vitb14",
    "monovifi_hybrid_tiny": "hybrid_tiny",
    "monovifi_r18": "monodepth2_r18",
    "monovifi_tiny": "monodepth2_tiny",
}


def _init_from(preset: str) -> str | None:
    return load_config(preset).model.init_from


STAGED_PRESETS = [p for p in FINE_PRESETS if _init_from(p) is not None]
# Hybrid-depth presets that start without a stage-1 run, on purpose: the "w/o co" ablation and the
# tiny nets of the tests and the quick demo.
UNSTAGED_HYBRID_PRESETS = {
    "demo_hybrid_wo_co",
    "monodepth2_hybrid_wo_co",
    "hybrid_tiny",
    "manydepth_hybrid_tiny",
    "monovifi_hybrid_tiny",
}


def test_a_hybrid_preset_starts_from_stage_1_unless_it_is_meant_not_to():
    unstaged = set()
    for preset in FINE_PRESETS:
        config = load_config(preset)
        # a Mono-ViFI preset may start from a fine run instead (tested below)
        if config.model.init_from is None and config.vifi.start_from is None:
            unstaged |= {preset} if "hybrid" in config.model.depth_net else set()
    assert unstaged == UNSTAGED_HYBRID_PRESETS
    assert len(STAGED_PRESETS) >= 10


MONO_VIFI_PRESETS = [
    p for p in FINE_PRESETS if uses_neighbour_frames(load_config(p).model.depth_net)
]


@pytest.mark.parametrize("preset", MONO_VIFI_PRESETS)
def test_mono_vifi_presets_name_the_presets_of_their_interpolators_and_start_runs(preset):
    """``runs/<preset>/...`` as the demo runs them: interpolators trained at the depth net's
    size, and a start run of the single-frame net the Mono-ViFI net holds."""
    config = load_config(preset)
    vifi = config.vifi
    for path in filter(None, (vifi.vfi_from, vifi.test_vfi_from)):
        vfi = load_config(vfi_run_name(path), kind=VFIConfig)
        assert (vfi.data.height, vfi.data.width) == (config.data.height, config.data.width)
    if vifi.start_from:
        start = load_config(Path(vifi.start_from).name)
        assert start.model.depth_net == _SINGLE_FRAME[config.model.depth_net]
        assert start.model.depth_args == config.model.depth_args
        assert (start.data.height, start.data.width) == (config.data.height, config.data.width)


def _bases(preset: str) -> list[str]:
    """The presets ``preset`` derives from, nearest first (their ``base:`` keys)."""
    import hybriddepth.configs

    folder, bases = Path(hybriddepth.configs.__file__).parent, []
    while preset := yaml.safe_load((folder / f"{preset}.yaml").read_text()).get("base"):
        bases.append(preset)
    return bases


def test_the_demo_s_other_rows_keep_the_step_schedules_they_were_measured_with():
    """The demo's R18 row trains on a one-cycle schedule; the rows derived from it were measured
    (docs/experiments.md) on step schedules and must not inherit it."""
    assert load_config("demo").optim.scheduler == "onecycle"
    derived = [p for p in FINE_PRESETS if "demo" in _bases(p)]
    assert {"demo_hybrid", "demo_manydepth", "demo_monovifi_hybrid"} <= set(derived)
    for preset in derived:
        assert load_config(preset).optim.scheduler == "step", preset


@pytest.mark.parametrize("preset", STAGED_PRESETS)
def test_fine_presets_start_from_a_coarse_run_of_the_same_encoder(preset):
    config = load_config(preset)
    name = coarse_run_name(config.model.init_from)
    assert name, config.model.init_from
    coarse = load_config(name, kind=CoarseConfig)
    assert coarse.name == name
    net = config.model.depth_net
    assert coarse.model.depth_net == _SINGLE_FRAME.get(net, net)

    def encoder_args(args):
        return {k: v for k, v in args.items() if k not in _FINE_ONLY_OPTIONS}

    assert encoder_args(coarse.model.depth_args) == encoder_args(config.model.depth_args)


_PAPER_PRESETS = {
    "coarse": CoarseConfig,
    "coarse_lc_only": CoarseConfig,
    "coarse_li_only": CoarseConfig,
    "coarse_clip_only": CoarseConfig,
    "coarse_dino_only": CoarseConfig,
    "monodepth2_hybrid": RunConfig,
    "monodepth2_hybrid_wo_co": RunConfig,
    "monodepth2_hybrid_wo_fi_gc": RunConfig,
    "hybrid_clip_only": RunConfig,
    "hybrid_dino_only": RunConfig,
    "hybrid_tokens_128": RunConfig,
    "hybrid_tokens_512": RunConfig,
    "hybrid_tokens_1024": RunConfig,
    "manydepth_hybrid": RunConfig,
    "monovifi_hybrid": RunConfig,
}


@pytest.mark.parametrize("preset", sorted(_PAPER_PRESETS))
def test_the_paper_presets_use_adamw_with_pytorchs_weight_decay(preset):
    """The paper says AdamW and gives no decay: PyTorch's default 1e-2 (weight_decay 0 is Adam)."""
    optim = load_config(preset, kind=_PAPER_PRESETS[preset]).optim
    assert (optim.optimizer, optim.weight_decay, optim.scheduler) == ("adamw", 1e-2, "step")


@pytest.mark.parametrize("preset", ["hybrid_clip_only", "hybrid_dino_only"])
def test_the_tower_ablations_start_from_a_stage_1_of_their_own_architecture(preset):
    """The tower comparison keeps stage 1 in every row ("w/o co" is another ablation)."""
    config = load_config(preset)
    name = coarse_run_name(config.model.init_from)
    assert name == preset.replace("hybrid_", "coarse_")
    coarse = load_config(name, kind=CoarseConfig)
    for tower in ("use_clip", "use_dino"):
        assert coarse.model.depth_args.get(tower, True) == config.model.depth_args.get(tower, True)


def _get(config, dotted):
    value = config
    for part in dotted.split("."):
        value = value[part] if isinstance(value, dict) else getattr(value, part)
    return value


# The authors' value of every switch (docs/authors.md), per preset.
_AUTHORS_STAGE2 = {
    "model.depth_args.align": "concat",
    "model.depth_args.align_scale": 100.0,
    "model.depth_args.text_norm": "frobenius",
    "model.depth_args.fusion": "authors",
    "model.depth_args.clip_resize": "nearest",
    "model.depth_args.decoder": "authors",
    "model.init_from": "runs/coarse_authors/stage1.safetensors",
    "data.height": 224,
    "data.width": 672,
    "optim.optimizer": "adamw",
    "optim.weight_decay": 1e-2,
    "optim.lr": 1e-4,
}
_AUTHORS = {
    ("coarse_authors", CoarseConfig): {
        "data.height": 224,
        "data.width": 392,
        "data.batch_size": 6,
        "data.flip_prob": 0.0,
        "data.patch_rows": "authors",
        "data.point_scaling": "authors",
        "model.depth_args.fusion": "authors",
        "model.depth_args.clip_resize": "nearest",
        "model.depth_args.clip_normalisation": "imagenet",
        "model.freeze_dino": True,
        "model.prompt_order": "reversed",
        "model.patch_feature": "authors",
        "loss.logit_scale": 100.0,
        "loss.text_norm": "frobenius",
        "loss.language_average": "images",
        "loss.intramodal": "authors",
        "optim.optimizer": "adamw",
        "optim.lr": 3.57e-4,
        "optim.weight_decay": 0.1,
        "optim.epochs": 20,
        "optim.scheduler": "onecycle",
        "optim.onecycle_div_factor": 25.0,
        "optim.onecycle_final_div_factor": 100.0,
        "trainer.gradient_clip_val": 0.1,
    },
    ("monodepth2_hybrid_authors", RunConfig): _AUTHORS_STAGE2
    | {
        "model.depth_args.num_tokens": 256,
        "model.depth_args.clip_normalisation": "none",
        "model.depth_args.dino_normalisation": "none",
        "model.depth_args.text_trainable": "authors",
        "model.depth_args.dino_trainable": "last_block",
        "model.pose_args.input_normalisation": "none",
        "data.batch_size": 16,
        "optim.epochs": 30,
        "optim.lr_step_epochs": 15,
    },
    ("manydepth_hybrid_authors", RunConfig): _AUTHORS_STAGE2
    | {
        "model.depth_args.num_tokens": 128,
        "model.depth_args.clip_normalisation": "imagenet",
        "model.depth_args.dino_normalisation": "none",
        "model.depth_args.text_trainable": "all",
        "model.depth_args.dino_trainable": "none",
        "model.teacher_net": "hybrid_rn50_vitb14",
        "model.teacher_args.decoder": "authors",
        "model.teacher_args.text_trainable": "all",
        "model.teacher_args.dino_trainable": "none",
        "model.teacher_args.clip_normalisation": "none",
        "model.teacher_init_from": "runs/coarse_authors/stage1.safetensors",
        "data.batch_size": 12,
        "optim.epochs": 20,
        "optim.lr_step_epochs": 15,
        "multi.freeze_epoch": 15,
        "multi.restart_optimizer_at_freeze": True,
        "trainer.gradient_clip_val": 10.0,
    },
}


@pytest.mark.parametrize(("preset", "kind"), list(_AUTHORS), ids=[p for p, _ in _AUTHORS])
def test_the_authors_presets_set_every_authors_switch(preset, kind):
    config = load_config(preset, kind=kind)
    wrong = {
        key: _get(config, key)
        for key, value in _AUTHORS[(preset, kind)].items()
        if _get(config, key) != value
    }
    assert not wrong


def test_the_authors_manydepth_teacher_is_the_students_net_but_for_its_raw_inputs():
    model = load_config("manydepth_hybrid_authors").model
    student = dict(model.depth_args, clip_normalisation="none")
    assert model.teacher_args == student


def test_a_config_of_the_other_stage_is_refused_naming_the_command():
    with pytest.raises(
        ConfigError,
        match=r"coarse.*'coarse' config given to hybrid-depth train; run it with hybrid-depth coarse",
    ):
        load_config("coarse")
    with pytest.raises(
        ConfigError,
        match=r"'fine' config given to hybrid-depth coarse; run it with hybrid-depth train",
    ):
        load_config("demo", kind=CoarseConfig)


def test_no_preset_gives_the_defaults():
    assert load_config() == RunConfig()
    assert load_config(None, []) == RunConfig()


def test_base_inheritance():
    r18, r50 = load_config("monodepth2_r18"), load_config("monodepth2_r50")
    assert r50.name == "monodepth2_r50"
    assert r50.model.depth_net == "monodepth2_r50"
    assert r50.model.pose_net == r18.model.pose_net == "posenet_r18"
    assert r50.optim == r18.optim
    assert r50.optim.lr == pytest.approx(1e-4)
    assert r50.data == r18.data
    # A preset overrides single nested keys and keeps its base's others.
    ms = load_config("monodepth2_ms_r18")
    assert ms.data.stereo is True and r18.data.stereo is False
    assert ms.data.frame_ids == r18.data.frame_ids == [0, -1, 1]


def test_net_options_replace_each_other_whole_when_the_net_changes():
    # tiny's nets take no "pretrained" option, so its {} must not inherit its base's
    # {pretrained: true}.
    assert load_config("monodepth2_r18").model.depth_args == {"pretrained": True}
    assert load_config("tiny").model.depth_args == {}
    assert load_config("tiny").model.pose_args == {}
    # the net named on the command line takes only the options given with it
    config = load_config(
        "monodepth2_hybrid", ["model.depth_net=hybrid_tiny", "model.depth_args={num_tokens: 4}"]
    )
    assert config.model.depth_args == {"num_tokens": 4}


def test_net_options_merge_into_the_base_s_while_the_net_stays():
    weights = {"clip_weights": "openai", "dino_weights": True}
    assert load_config("monodepth2_hybrid").model.depth_args == {**weights, "num_tokens": 256}
    assert load_config("hybrid_tokens_128").model.depth_args == {**weights, "num_tokens": 128}
    assert load_config("hybrid_dino_only").model.depth_args == {
        **weights,
        "num_tokens": 256,
        "use_clip": False,
    }
    # overrides merge the same way: one option changes, the weights stay
    config = load_config("monodepth2_hybrid", ["model.depth_args={align: concat}"])
    assert config.model.depth_args == {**weights, "num_tokens": 256, "align": "concat"}
    config = load_config("monodepth2_r18", ["model.pose_args={pretrained: false}"])
    assert config.model.pose_args == {"pretrained": False}


@pytest.mark.parametrize(
    ("kind", "preset", "override", "kept"),
    [
        ("BEVConfig", "bevdet_r50", "trainer.max_steps=3", ("trainer", "gradient_clip_val", 5.0)),
        ("BEVConfig", "bevdet_r50", "optim.lr=1e-3", ("optim", "warmup_steps", 200)),
        ("VFIConfig", "vfi_ifrnet_l", "optim.epochs=2", ("optim", "scheduler", "cosine")),
        ("CoarseConfig", "coarse", "trainer.devices=2", ("optim", "optimizer", "adamw")),
        ("TowersConfig", "towers_dino", "optim.lr=1e-4", ("trainer", "log_every_n_steps", 10)),
    ],
)
def test_a_section_given_in_part_keeps_its_stage_s_defaults_for_the_rest(
    kind, preset, override, kept
):
    import hybriddepth.config as C

    section, key, value = kept
    config = load_config(preset, [override], getattr(C, kind))
    assert getattr(getattr(config, section), key) == value
    stage = getattr(C, kind)
    blank = C.config_from_dict({"stage": config.stage, section: {}}, stage)
    assert getattr(getattr(blank, section), key) == getattr(getattr(stage(), section), key)


def test_overrides_of_nested_keys():
    config = load_config(
        "tiny",
        [
            "optim.lr=3e-4",  # YAML 1.1 reads this as a string; the float field converts it
            "data.frame_ids=[0, -2, 2]",
            "data.height=128",
            "loss.automask=false",
            "trainer.devices=2",
            "data.val_split=",  # an empty value is the empty string (no validation)
            "data.img_ext=jpg",
            "model.depth_args={pretrained: false}",
        ],
    )
    assert config.optim.lr == 3e-4 and type(config.optim.lr) is float
    assert config.data.frame_ids == [0, -2, 2]
    assert config.data.height == 128
    assert config.loss.automask is False
    assert config.trainer.devices == 2
    assert config.data.val_split == ""
    assert config.data.img_ext == "jpg"
    assert config.model.depth_args == {"pretrained": False}
    # The keys not overridden keep the preset's values.
    assert config.data.width == 192


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["optim.lr=1", "optim.lr=2e-3"], "optim.lr"),  # the same key twice
        (["data.img_ext=png", " data.img_ext =null"], "data.img_ext"),  # spaces around it
        (["model.depth_args={a: 1}", "model.depth_args.a=2"], "model.depth_args"),  # parent first
        (["model.depth_args.a=2", "model.depth_args={a: 1}"], "model.depth_args"),  # child first
        (["optim={lr: 1}", "data.height=96", "optim.lr=2"], "optim"),  # apart, a section
    ],
)
def test_a_key_given_twice_on_the_command_line_is_refused(overrides, key):
    with pytest.raises(ConfigError, match=rf"both set '{re.escape(key)}'; give each key once"):
        load_config("tiny", overrides)


def test_keys_that_share_a_prefix_are_not_repeats():
    config = load_config("tiny", ["optim.lr=1e-3", "optim.lr_step_epochs=5", "data.height=64"])
    assert config.optim.lr == 1e-3 and config.data.height == 64


def test_parse_override():
    assert parse_override("optim.lr=2e-4") == {"optim": {"lr": "2e-4"}}
    assert parse_override("data.frame_ids=[0, 1]") == {"data": {"frame_ids": [0, 1]}}
    assert parse_override("name=a=b") == {"name": "a=b"}


@pytest.mark.parametrize("text", ["optim.lr", "optim.lr 2e-4", "=3", " =3"])
def test_malformed_override(text):
    with pytest.raises(ConfigError, match=r"must look like key\.sub=value"):
        load_config("tiny", [text])


@pytest.mark.parametrize(
    ("override", "key", "valid"),
    [
        ("optimiser.lr=1", "optimiser", ["data", "model", "optim", "trainer"]),
        ("optim.lrr=1", "optim.lrr", ["lr", "lr_gamma", "optimizer", "weight_decay"]),
        ("data.hieght=96", "data.hieght", ["height", "width", "frame_ids"]),
    ],
)
def test_unknown_key_names_the_dotted_key_and_the_valid_ones(override, key, valid):
    with pytest.raises(ConfigError, match=re.escape(f"unknown config key(s) [{key!r}]")) as err:
        load_config("tiny", [override])
    message = str(err.value)
    where = f"under {key.rpartition('.')[0]!r}" if "." in key else "at the top level"
    assert f"valid keys {where}" in message
    for name in valid:
        assert repr(name) in message


def test_unknown_key_in_a_preset_file(tmp_path):
    path = _write(tmp_path / "bad.yaml", "base: tiny\nloss:\n  smoothnes_weight: 1.0e-3\n")
    with pytest.raises(ConfigError, match=r"\['loss\.smoothnes_weight'\].*'smoothness_weight'"):
        load_config(str(path))


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("data.height=abc", "data.height"),  # str for int
        ("data.height=true", "data.height"),  # bool for int
        ("data.height=96.0", "data.height"),  # float for int
        ("seed=1.5", "seed"),
        ("optim.lr=fast", "optim.lr"),  # str for float
        ("optim.lr=true", "optim.lr"),  # bool for float
        ("loss.automask=1", "loss.automask"),  # int for bool
        ("name=7", "name"),  # int for str
        ("data.frame_ids=[0, x]", "data.frame_ids[1]"),  # the offending list item
        ("data.frame_ids=0", "data.frame_ids"),  # a scalar for a list
        ("model.depth_args=3", "model.depth_args"),
        ("trainer.devices=[1]", "trainer.devices"),  # neither int nor str
    ],
)
def test_wrong_type_names_the_key(override, key):
    with pytest.raises(ConfigError, match=re.escape(f"config key {key!r}: ")):
        load_config("tiny", [override])


def test_a_section_must_be_a_mapping():
    with pytest.raises(ConfigError, match=r"config key 'optim' must be a mapping"):
        load_config("tiny", ["optim=3"])


@pytest.mark.parametrize(
    ("name", "guess"),
    [("monodepth2_r81", "monodepth2_r18"), ("Tiny", "tiny"), ("coarse_authrs", "coarse_authors")],
)
def test_an_unknown_preset_suggests_the_nearest_and_where_the_list_is(name, guess):
    with pytest.raises(ConfigError) as err:
        load_config(name)
    assert str(err.value) == (
        f"unknown preset {name!r} (did you mean {guess!r}?); `hybrid-depth presets` lists them "
        "(or give a .yaml file)"
    )
    assert guess in list_presets()
    with pytest.raises(ConfigError, match=r"unknown preset 'zzzz'; `hybrid-depth presets`"):
        load_config("zzzz")  # nothing near: no guess
    with pytest.raises(ConfigError, match=r"config file nowhere\.yaml not found"):
        load_config("nowhere.yaml")


def test_yaml_file_preset_with_a_shipped_base(tmp_path):
    path = _write(
        tmp_path / "mine.yaml",
        "base: monodepth2_r18\nname: mine\ndata:\n  height: 96\n  width: 320\noptim:\n  lr: 2.0e-4\n",
    )
    config = load_config(str(path), ["optim.epochs=3"])
    r18 = load_config("monodepth2_r18")
    assert config.name == "mine"
    assert (config.data.height, config.data.width) == (96, 320)
    assert config.optim.lr == 2e-4 and config.optim.epochs == 3
    assert config.data.frame_ids == r18.data.frame_ids
    assert config.model == r18.model
    assert config.optim.lr_step_epochs == r18.optim.lr_step_epochs


def test_a_base_chain_through_files(tmp_path):
    first = _write(tmp_path / "first.yaml", "base: tiny\nseed: 3\n")
    second = _write(tmp_path / "second.yaml", f"base: {first}\nname: second\n")
    config = load_config(str(second))
    assert (config.name, config.seed, config.model.depth_net) == ("second", 3, "monodepth2_tiny")


def test_a_relative_base_file_is_found_next_to_its_preset(tmp_path, monkeypatch):
    presets = tmp_path / "presets"
    presets.mkdir()
    _write(presets / "parent.yaml", "base: tiny\nseed: 5\n")
    child = _write(presets / "child.yaml", "base: parent.yaml\nname: child\n")
    monkeypatch.chdir(tmp_path)
    assert load_config(str(child)).seed == 5


def test_a_base_cycle_is_refused(tmp_path):
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    _write(a, f"base: {b}\nseed: 1\n")
    _write(b, f"base: {a}\nseed: 2\n")
    with pytest.raises(ConfigError, match=r"'base' presets form a cycle"):
        load_config(str(a))
    selfish = _write(tmp_path / "self.yaml", f"base: {tmp_path / 'self.yaml'}\n")
    with pytest.raises(ConfigError, match=r"self\.yaml: 'base' presets form a cycle"):
        load_config(str(selfish))


def test_every_preset_reads_as_pyyamls_own_parser_reads_it():
    """Presets are read through libyaml's parser: each file means what the pure-Python one says."""
    from importlib import resources

    for preset in list_presets():
        text = (resources.files("hybriddepth.configs") / f"{preset}.yaml").read_text("utf-8")
        assert yaml.load(text, Loader=_StrictLoader) == yaml.safe_load(text), preset


def test_invalid_yaml_names_the_file(tmp_path):
    path = _write(tmp_path / "broken.yaml", "data:\n  height: [96\n")
    with pytest.raises(ConfigError, match=re.escape(f"{path}: not valid YAML")):
        load_config(str(path))


@pytest.mark.parametrize(
    ("text", "line"),
    [
        ("seed: 1\nseed: 2\n", 1),  # top level
        ("optim:\n  lr: 1.0e-4\n  lr: 2.0e-4\n", 2),  # nested
        ("model:\n  depth_args: {a: 1, a: 2}\n", 2),  # flow style
    ],
)
def test_a_key_twice_in_a_yaml_file_is_refused(tmp_path, text, line):
    path = _write(tmp_path / "twice.yaml", text)
    with pytest.raises(ConfigError, match=rf"found the key .* twice \(first at line {line}\)"):
        load_config(str(path))


def test_merge_keys_may_be_overridden_and_unhashable_keys_are_refused(tmp_path):
    merged = _write(
        tmp_path / "m.yaml", "x: &o {lr: 1.0e-3, epochs: 3}\noptim: {<<: *o, lr: 2.0e-4}\n"
    )
    with pytest.raises(ConfigError, match=r"unknown config key\(s\) \['x'\]"):  # merged fine
        load_config(str(merged))
    bad = _write(tmp_path / "u.yaml", "{[1]: x}\n")
    with pytest.raises(ConfigError, match=re.escape(f"{bad}: not valid YAML")):
        load_config(str(bad))


@pytest.mark.parametrize(
    ("data", "ok"),
    [
        ("seed: 3\n".encode("utf-8-sig"), True),  # a byte-order mark
        (b"seed: 3\r\nname: x\r\n", True),  # Windows line ends
        ("name: caf\u00e9\nseed: 3\n".encode("utf-8"), True),
        ("name: caf\u00e9\nseed: 3\n".encode("latin-1"), False),
        ("seed: 3\n".encode("utf-16"), False),
        (b"seed: 3\n\xff\xfe\n", False),
    ],
)
def test_config_file_encodings(tmp_path, data, ok):
    path = tmp_path / "enc.yaml"
    path.write_bytes(data)
    if ok:
        assert load_config(str(path)).seed == 3
    else:
        with pytest.raises(ConfigError, match=re.escape(f"{path}: not UTF-8 text")):
            load_config(str(path))


def test_an_override_that_is_not_yaml_names_itself():
    with pytest.raises(
        ConfigError, match=r"override 'model.depth_args=\{a: 1': the value is not valid YAML"
    ):
        load_config("tiny", ["model.depth_args={a: 1"])


def test_a_yaml_that_is_not_a_mapping(tmp_path):
    path = _write(tmp_path / "list.yaml", "- 1\n- 2\n")
    with pytest.raises(ConfigError, match=re.escape(f"{path}: a config file must be a mapping")):
        load_config(str(path))


def test_an_empty_yaml_gives_the_defaults(tmp_path):
    assert load_config(str(_write(tmp_path / "empty.yaml", ""))) == RunConfig()


def test_a_fractional_batch_limit_stays_a_float():
    # Lightning reads an int as a number of batches and a float as a fraction of the epoch.
    config = load_config("tiny", ["trainer.limit_val_batches=0.25"])
    assert config.trainer.limit_val_batches == 0.25


def test_an_int_batch_limit_is_not_turned_into_a_fraction():
    config = load_config("tiny", ["trainer.limit_train_batches=1", "trainer.limit_val_batches=5"])
    assert type(config.trainer.limit_train_batches) is int
    assert type(config.trainer.limit_val_batches) is int


def test_save_config_round_trips(tmp_path):
    config = load_config(
        "tiny",
        ["optim.lr=3e-4", "data.frame_ids=[0, -1, 1, 2]", "run_dir=somewhere", "seed=7"],
    )
    path = tmp_path / "run" / "config.yaml"  # the folder does not exist yet
    save_config(config, path)

    text = path.read_text()
    first_line = text.splitlines()[0]
    assert first_line.startswith("# hybrid-depth ")
    assert len(first_line) > len("# hybrid-depth ")  # a revision or version follows
    data = yaml.safe_load(text)
    assert data == config_to_dict(config)
    assert config_from_dict(data) == config
    assert load_config(str(path)) == config  # the written file is itself a preset
    assert config_from_dict(config_to_dict(RunConfig())) == RunConfig()


def test_config_from_dict_checks_like_load_config():
    with pytest.raises(ConfigError, match=r"\['data\.hight'\]"):
        config_from_dict({"data": {"hight": 1}})
    with pytest.raises(ConfigError, match=r"config key 'optim\.epochs'"):
        config_from_dict({"optim": {"epochs": "many"}})


@pytest.mark.e2e
def test_the_config_module_imports_no_deep_learning_library():
    """Reading a config must not pull in torch, timm or open_clip (seconds of start-up)."""
    import subprocess
    import sys

    code = "import sys, hybriddepth.config; print(sorted({'torch', 'timm', 'open_clip'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# Where every preset's nets start: the weights a net's options load, its builder's defaults
# included ("pretrained" ImageNet, the towers' published weights, a stage-1 file; options that
# load none are left out), and the files a run starts from. Written here, not read from the
# presets, so that no merge rule can drop a start unseen: the paper's presets start as their
# hosts do (Monodepth2, ManyDepth, Mono-ViFI: ImageNet ResNet-18 depth and pose nets; BEVDet:
# ImageNet ResNet-50), the Hybrid-depth nets from CLIP's and DINOv2's weights and stage 1.
IMAGENET = {"pretrained": True}
RANDOM: dict = {}
TOWERS = {"clip_weights": "openai", "dino_weights": True}
CLIP_ONLY = {"clip_weights": "openai"}
STAGE1 = "runs/coarse/stage1.safetensors"
AUTHORS_STAGE1 = "runs/coarse_authors/stage1.safetensors"
DEMO_STAGE1 = "runs/demo_coarse/stage1.safetensors"
STARTS = {
    "bevdet_hybrid": {"bev": {"init_from": STAGE1}},
    "bevdet_hybrid_tiny": {"bev": RANDOM},
    "bevdet_r50": {"bev": IMAGENET},
    "bevdet_r50_tiny": {"bev": RANDOM},
    "coarse": {"depth": TOWERS},
    "coarse_authors": {"depth": TOWERS},
    "coarse_clip_only": {"depth": CLIP_ONLY},
    "coarse_dino_only": {"depth": TOWERS},
    "coarse_lc_only": {"depth": TOWERS},
    "coarse_li_only": {"depth": TOWERS},
    "coarse_tiny": {"depth": RANDOM},
    "demo": {"depth": RANDOM, "pose": RANDOM},
    "demo_coarse": {"depth": RANDOM},
    "demo_hybrid": {"depth": RANDOM, "pose": RANDOM, "init_from": DEMO_STAGE1},
    "demo_hybrid_wo_co": {"depth": RANDOM, "pose": RANDOM},
    "demo_manydepth": {
        "depth": RANDOM,
        "pose": RANDOM,
        "teacher": RANDOM,
        "teacher_from": "runs/demo",
    },
    "demo_manydepth_hybrid": {
        "depth": RANDOM,
        "pose": RANDOM,
        "init_from": DEMO_STAGE1,
        "teacher": RANDOM,
        "teacher_from": "runs/demo",
    },
    "demo_monovifi": {"depth": RANDOM, "pose": RANDOM, "start_from": "runs/demo"},
    "demo_monovifi_hybrid": {"depth": RANDOM, "pose": RANDOM, "start_from": "runs/demo_hybrid"},
    "demo_vfi": {},
    "hybrid_clip_only": {
        "depth": CLIP_ONLY,
        "pose": IMAGENET,
        "init_from": "runs/coarse_clip_only/stage1.safetensors",
    },
    "hybrid_dino_only": {
        "depth": TOWERS,
        "pose": IMAGENET,
        "init_from": "runs/coarse_dino_only/stage1.safetensors",
    },
    "hybrid_tiny": {"depth": RANDOM, "pose": RANDOM},
    "hybrid_tokens_1024": {"depth": TOWERS, "pose": IMAGENET, "init_from": STAGE1},
    "hybrid_tokens_128": {"depth": TOWERS, "pose": IMAGENET, "init_from": STAGE1},
    "hybrid_tokens_512": {"depth": TOWERS, "pose": IMAGENET, "init_from": STAGE1},
    "manydepth_hybrid": {
        "depth": TOWERS,
        "pose": IMAGENET,
        "init_from": STAGE1,
        "teacher": IMAGENET,
    },
    "manydepth_hybrid_authors": {
        "depth": TOWERS,
        "pose": IMAGENET,
        "init_from": AUTHORS_STAGE1,
        "teacher": TOWERS,
        "teacher_init_from": AUTHORS_STAGE1,
    },
    "manydepth_hybrid_tiny": {"depth": RANDOM, "pose": RANDOM, "teacher": RANDOM},
    "manydepth_r18": {"depth": IMAGENET, "pose": IMAGENET, "teacher": IMAGENET},
    "manydepth_tiny": {"depth": RANDOM, "pose": RANDOM, "teacher": RANDOM},
    "monodepth2_hybrid": {"depth": TOWERS, "pose": IMAGENET, "init_from": STAGE1},
    "monodepth2_hybrid_authors": {"depth": TOWERS, "pose": IMAGENET, "init_from": AUTHORS_STAGE1},
    "monodepth2_hybrid_wo_co": {"depth": TOWERS, "pose": IMAGENET},
    "monodepth2_hybrid_wo_fi_gc": {"depth": TOWERS, "pose": IMAGENET, "init_from": STAGE1},
    "monodepth2_ms_r18": {"depth": IMAGENET, "pose": IMAGENET},
    "monodepth2_r18": {"depth": IMAGENET, "pose": IMAGENET},
    "monodepth2_r50": {"depth": IMAGENET, "pose": IMAGENET},
    "monovifi_hybrid": {"depth": TOWERS, "pose": IMAGENET, "init_from": STAGE1},
    "monovifi_hybrid_tiny": {"depth": RANDOM, "pose": RANDOM},
    "monovifi_r18": {"depth": IMAGENET, "pose": IMAGENET},
    "monovifi_tiny": {"depth": RANDOM, "pose": RANDOM},
    "tiny": {"depth": RANDOM, "pose": RANDOM},
    "towers_clip": {"tower": RANDOM},  # pretrainings start from random weights
    "towers_dino": {"tower": RANDOM},
    "towers_resnet": {"tower": RANDOM},
    "vfi_ifrnet_l": {},  # Mono-ViFI's Vimeo90K start: model.init_from= an imported file
    "vfi_ifrnet_s": {},
    "vfi_tiny": {},
}
_STAGES = {
    "fine": RunConfig,
    "coarse": CoarseConfig,
    "vfi": VFIConfig,
    "bev": BEVConfig,
    "towers": TowersConfig,
}


def _weight_defaults(kind: str, name: str) -> dict:
    """The weight options' defaults in the signature of the builder of ``kind`` net ``name``
    (a builder wrapping another's takes ``**options``: the wrapped one's, tested below)."""
    builder = _registry(kind)[name]
    return {
        key: parameter.default
        for key, parameter in inspect.signature(builder).parameters.items()
        if key in WEIGHT_OPTIONS and parameter.default is not inspect.Parameter.empty
    }


def _start(preset: str) -> dict:
    """The starts of ``preset``'s nets as ``STARTS`` writes them (unset files left out)."""
    config = load_config(preset, kind=_STAGES[preset_stage(preset)])
    model = getattr(config, "model", None)

    def weights(kind: str, name: str, options: dict) -> dict:
        effective = _weight_defaults(kind, name) | options
        return {
            k: v for k, v in effective.items() if k in WEIGHT_OPTIONS and v != WEIGHT_OPTIONS[k]
        }

    if preset_stage(preset) == "bev":
        return {"bev": weights("bev", model.bev_net, model.bev_args)}
    if preset_stage(preset) == "towers":  # pretraining_model builds them at random
        return {"tower": RANDOM}
    if preset_stage(preset) == "coarse":
        return {"depth": weights("depth", model.depth_net, model.depth_args)}
    if preset_stage(preset) == "vfi":
        return {"init_from": model.init_from} if model.init_from else {}
    start = {
        "depth": weights("depth", model.depth_net, model.depth_args),
        "pose": weights("pose", model.pose_net, model.pose_args),
    }
    files = {"init_from": model.init_from}
    if is_multi_frame(model.depth_net):
        start["teacher"] = weights("depth", model.teacher_net, model.teacher_args)
        files |= {"teacher_init_from": model.teacher_init_from, "teacher_from": model.teacher_from}
    if uses_neighbour_frames(model.depth_net):
        files["start_from"] = config.vifi.start_from
    return start | {k: v for k, v in files.items() if v}


def test_the_table_of_starts_names_every_preset():
    assert sorted(STARTS) == list_presets()


@pytest.mark.parametrize("preset", sorted(STARTS))
def test_every_preset_starts_its_nets_where_the_table_says(preset):
    assert _start(preset) == STARTS[preset]


def test_no_builder_loads_weights_unless_asked_but_bevdet_r50():
    """What ``STARTS`` leaves out loads nothing: every builder's weight options default to no
    weights (bevdet_r50's to ImageNet, as BEVDet's config). A builder wrapping another's
    (``monovifi_hybrid`` ...) passes its options to that one, whose defaults are these."""
    loading = {
        (kind, name): defaults
        for kind in ("depth", "pose", "vfi", "bev")
        for name in sorted(_registry(kind))
        if (
            defaults := {
                k: v for k, v in _weight_defaults(kind, name).items() if v != WEIGHT_OPTIONS[k]
            }
        )
    }
    assert loading == {("bev", "bevdet_r50"): {"pretrained": True}}


@pytest.mark.parametrize(
    ("preset", "kind", "alias"),
    [("coarse_tiny", CoarseConfig, "root"), ("bevdet_r50_tiny", BEVConfig, "dataroot")],
)
def test_the_data_root_is_data_path_everywhere_with_its_old_name_an_alias(preset, kind, alias):
    by_key = load_config(preset, ["data.data_path=/data/x"], kind)
    by_alias = load_config(preset, [f"data.{alias}=/data/x"], kind)
    assert by_key.data.data_path == by_alias.data.data_path == "/data/x"
    assert not hasattr(by_key.data, alias)
    with pytest.raises(ConfigError, match=r"both set 'data.data_path'; give each key once"):
        load_config(preset, [f"data.{alias}=/a", "data.data_path=/b"], kind)


def test_a_key_and_its_other_name_in_one_file_are_refused(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("base: coarse_tiny\ndata:\n  root: /a\n  data_path: /b\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=rf"{re.escape(str(path))}: data.root and data.data_path"):
        load_config(str(path), kind=CoarseConfig)
    path.write_text("base: coarse_tiny\ndata:\n  root: /a\n", encoding="utf-8")
    assert load_config(str(path), kind=CoarseConfig).data.data_path == "/a"  # over its base's


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (
            lambda: load_config("tiny", ["data.heigth=64"]),
            "unknown config key(s) ['data.heigth'] (did you mean 'data.height'?); valid keys",
        ),
        (
            lambda: create_depth_net("hybrid_tinny"),
            "unknown depth net 'hybrid_tinny' (did you mean 'hybrid_tiny'?); registered:",
        ),
        (
            lambda: create_depth_net("monodepth2_tiny", initial_disparty=0.1),
            "depth net 'monodepth2_tiny' has no option(s) ['initial_disparty'] (did you mean "
            "'initial_disparity'?); it accepts",
        ),
        (
            lambda: check_choice("--mode", "neighbors", ("previous", "neighbours")),
            "--mode='neighbors' (did you mean 'neighbours'?): choose one of",
        ),
        (
            lambda: check_choice("--mode", "xyz", ("previous", "neighbours")),
            "--mode='xyz': choose one of",
        ),
    ],
)
def test_an_unknown_name_suggests_the_nearest_valid_one(call, message):
    with pytest.raises(ConfigError) as err:
        call()
    assert str(err.value).startswith(message)


def test_a_saved_config_with_the_data_roots_other_name_still_reads():
    """A run directory's config.yaml written while the coarse stage's key was data.root."""
    saved = {"stage": "coarse", "data": {"root": "/data/tusimple"}}
    assert config_from_dict(saved, CoarseConfig).data.data_path == "/data/tusimple"
