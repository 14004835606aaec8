"""Typed run configuration: defaults here, YAML presets over them, ``key.sub=value`` overrides last.

A preset may start from another with ``base: <preset name or file>``. Unknown keys and values of
the wrong type stop with a message naming the key; the merged result is written into every run
directory, with the code revision, so a run can be repeated exactly.
"""

from __future__ import annotations

import dataclasses
import re
import subprocess
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from hybriddepth.constants import MAX_DEPTH, MIN_DEPTH, RANK_WORDS
from hybriddepth.errors import ConfigError, nearest


@dataclass
class DataConfig:
    data_path: str = "kitti_data"  # KITTI raw root, holding the <date> folders
    train_split: str = "eigen_zhou/train"  # a shipped split ("name/which") or a split file
    val_split: str = "eigen_zhou/val"  # likewise; "" skips validation
    height: int = 192  # network input height (multiple of the net's input_multiple)
    width: int = 640  # network input width
    frame_ids: list[int] = field(
        default_factory=lambda: [0, -1, 1]
    )  # target first, then temporal sources
    stereo: bool = False  # add the stereo partner as a source (M+S; S alone with frame_ids [0])
    batch_size: int = 12  # per device
    num_workers: int = 4  # data-loading processes per device
    img_ext: str | None = None  # png | jpg | None to detect what is on disk
    val_depth: bool = True  # load LiDAR depth in validation for depth metrics
    depth_shape: list[int] = field(
        default_factory=lambda: [375, 1242]
    )  # validation depth size (H, W)


@dataclass
class ModelConfig:
    depth_net: str = (
        "monodepth2_r18"  # a registered depth net (hybriddepth.models.list_depth_nets())
    )
    depth_args: dict[str, Any] = field(default_factory=lambda: {"pretrained": True})  # its options
    pose_net: str = "posenet_r18"  # a registered pose net
    pose_args: dict[str, Any] = field(default_factory=lambda: {"pretrained": True})  # its options
    min_depth: float = MIN_DEPTH  # m, disparity 1
    max_depth: float = MAX_DEPTH  # m, disparity 0
    init_from: str | None = None  # a stage-1 checkpoint (hybrid-depth coarse) to start from
    teacher_net: str = "monodepth2_r18"  # multi-frame nets: the single-frame teacher
    teacher_args: dict[str, Any] = field(default_factory=lambda: {"pretrained": True})  # options
    teacher_from: str | None = None  # a single-frame run (or its depth file) to start the teacher
    # and, if it has one, the pose net from (the reference's --mono_weights_folder)
    teacher_init_from: str | None = None  # a stage-1 checkpoint for a Hybrid-depth teacher


@dataclass
class LossConfig:
    automask: bool = True  # Monodepth2's auto-masking of static pixels
    smoothness_weight: float = 1e-3  # edge-aware smoothness weight (divided by 2^scale)


@dataclass
class OptimConfig:
    optimizer: str = "adam"  # adam | adamw
    lr: float = 1e-4  # the rate (onecycle: its peak)
    weight_decay: float = 0.0  # (decoupled for adamw; the paper presets take PyTorch's 1e-2)
    epochs: int = 20  # passes over the training split
    scheduler: str = "step"  # step (StepLR per epoch) | onecycle | cosine (per step)
    lr_step_epochs: int = 15  # StepLR step size in epochs
    lr_gamma: float = 0.1  # StepLR decay factor
    onecycle_div_factor: float = 25.0  # OneCycleLR: the start rate is lr / this
    onecycle_final_div_factor: float = 1e4  # OneCycleLR: the last rate is the start / this
    cosine_min_lr: float = 0.0  # cosine: the rate it anneals to at the last step
    warmup_steps: int = 0  # step schedule: a linear warm-up over the first steps (0: none),
    warmup_ratio: float = 0.001  # from lr * this (mmcv's "linear"; BEVDet: 200 steps, 0.001)


@dataclass
class MultiFrameConfig:
    """ManyDepth's training of a multi-frame depth net (the reference's values)."""

    num_matching_frames: int = 1  # previous frames matched in the cost volume (-1 .. -n)
    freeze_epoch: int = 15  # teacher and pose net stop training from this epoch on (0: never train)
    restart_optimizer_at_freeze: bool = True  # the reference's fresh Adam and StepLR at freezing
    motion_masking: bool = True  # consistency loss where cost volume and teacher disagree
    matching_augmentation: bool = True  # static-camera and zero-pose lookups when training
    static_camera_prob: float = 0.25  # lookups replaced by the current frame
    zero_pose_prob: float = 0.25  # lookup poses zeroed (no cost volume)


@dataclass
class MonoViFiConfig:
    """Mono-ViFI's training of a neighbour-frame depth net (its ``ResNet18_KITTI_MR``'s values)."""

    vfi_from: str | None = None  # the frozen interpolator of training: a vfi_net.safetensors or
    # run (hybrid-depth train-vfi, or import-weights --format mono-vifi-vfi); Mono-ViFI's IFRNet-L
    test_vfi_from: str | None = None  # the interpolator evaluation and inference run (IFRNet-S
    # in Mono-ViFI); None: vfi_from's
    start_from: str | None = None  # a single-frame run (or its depth file) of the same encoder
    # and decoder: both decoders start from its decoder, the pose net from its pose net if any
    consistency_weight: float = 0.2  # its lamda: the log-depth consistency terms
    affine: bool = True  # the zoom-rotate-crop views and their photometric and consistency terms
    affine_ratio: list[float] = field(default_factory=lambda: [1.2, 2.0])  # zoom range
    affine_angle: list[float] = field(default_factory=lambda: [-5.0, 5.0])  # degrees
    view_restoration: str = "exact"  # how a view's depth returns to its frame for the
    # consistency terms: exact (one read through the view's map, over the pixels the view
    # covers) | monovifi (Mono-ViFI's: resized, turned back, masked > 0; a rim blended with 0)


@dataclass
class TrainerConfig:
    accelerator: str = "auto"  # cpu | gpu | auto
    devices: int | str = "auto"  # devices per node
    num_nodes: int = 1  # machines (DDP over devices x num_nodes processes)
    strategy: str = "auto"  # auto | ddp | ...
    precision: str = "32-true"  # 32-true | 16-mixed | bf16-mixed
    max_steps: int = -1  # stop after this many optimiser steps (-1: run all epochs)
    limit_train_batches: float | int = 1.0  # fraction (float) or number (int) of batches per epoch
    limit_val_batches: float | int = 1.0  # the same for validation
    check_val_every_n_epoch: int = 1  # validate after every N-th epoch (metrics.json's
    # "trained" is the last validation's)
    log_every_n_steps: int = 50  # scalar logging (TensorBoard, CSV)
    image_log_every_n_steps: int = 250  # TensorBoard image panels
    progress_bar: bool = True  # Lightning's progress bar
    max_nonfinite_steps: int = 5  # skipped non-finite steps in a row before the run stops
    gradient_clip_val: float = 0.0  # clip gradients to this (0: no clipping)
    gradient_clip_algorithm: str = "norm"  # norm (the total 2-norm) | value (each element)


class _Run:
    @property
    def directory(self) -> Path:
        return Path(self.run_dir) if self.run_dir else Path("runs") / self.name


@dataclass
class RunConfig(_Run):
    """The fine stage (``hybrid-depth train``): self-supervised depth from video or stereo."""

    stage: str = "fine"
    name: str = "monodepth2_r18"  # run name; the run directory defaults to runs/<name>
    run_dir: str | None = None  # where config, logs and checkpoints go
    seed: int = 0  # Python, NumPy and torch generators (data order, augmentation, init)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    multi: MultiFrameConfig = field(default_factory=MultiFrameConfig)  # multi-frame nets only
    vifi: MonoViFiConfig = field(default_factory=MonoViFiConfig)  # neighbour-frame nets only


@dataclass
class LaneDataConfig:
    data_path: str = "tusimple/train_set"  # TuSimple-format root (raw_file paths are relative to
    # it)
    train_labels: list[str] = field(
        default_factory=lambda: ["label_data_0313.json", "label_data_0531.json"]
    )  # label files (JSON lines), relative to root or absolute
    val_labels: list[str] = field(
        default_factory=lambda: ["label_data_0601.json"]
    )  # held-out lanes for the ordinal metrics; [] skips validation
    height: int = 352  # network input height (TuSimple is 1280x720)
    width: int = 640  # network input width
    batch_size: int = 16  # per device
    num_workers: int = 4  # data-loading processes per device
    flip_prob: float = 0.5  # random horizontal flips when training
    patch_rows: str = "runs"  # runs (one row per run of the lane's rows) | authors (fixed rows)
    point_scaling: str = "centres"  # lane points: pixel centres | authors (times the height ratio)


@dataclass
class CoarseModelConfig:
    depth_net: str = "hybrid_rn50_vitb14"  # the Hybrid-depth net whose towers train
    depth_args: dict[str, Any] = field(
        default_factory=lambda: {"clip_weights": "openai", "dino_weights": True}
    )  # its options, as the fine stage will give them
    freeze_dino: bool = False  # paper: DINO trains; the authors' code freezes it
    rank_words: list[str] = field(
        default_factory=lambda: list(RANK_WORDS)
    )  # farthest first; one patch per word
    prompt_order: str = "paper"  # paper: patch 0 (farthest) <-> first word | reversed (authors)
    patch_feature: str = (
        "paper"  # paper (bilinear, levels averaged) | authors (cells, channels cut)
    )


@dataclass
class CoarseLossConfig:
    language_weight: float = 1.0  # L_c, patches against the rank prompts (0: "w/ L_i", "w/o co-gc")
    intramodal_weight: float = 1.0  # L_i, patches across two views (0: "w/ L_c")
    intramodal: str = "two_view"  # two_view (paper) | authors (distance-weighted cosine)
    margin: float = 0.0  # inside the two-view L_i hinge
    logit_scale: float = 1 / 0.07  # s = scale * <f, T> in L_c (CLIP's initial temperature)
    text_norm: str = "row"  # T: unit rows | frobenius (also / the matrix's Frobenius norm: authors)
    language_average: str = "lanes"  # L_c summed per lane, averaged over lanes | images (authors)


@dataclass
class CoarseConfig(_Run):
    """The coarse stage (``hybrid-depth coarse``): lane-patch ranking against depth prompts."""

    stage: str = "coarse"
    name: str = "coarse"  # run name; the run directory defaults to runs/<name>
    run_dir: str | None = None  # where config, logs and checkpoints go
    seed: int = 0  # Python, NumPy and torch generators (data order, augmentation, init)
    data: LaneDataConfig = field(default_factory=LaneDataConfig)
    model: CoarseModelConfig = field(default_factory=CoarseModelConfig)
    loss: CoarseLossConfig = field(default_factory=CoarseLossConfig)
    optim: OptimConfig = field(
        default_factory=lambda: OptimConfig(
            optimizer="adamw", lr=1e-4, weight_decay=1e-2, epochs=10, lr_step_epochs=8, lr_gamma=0.1
        )
    )
    trainer: TrainerConfig = field(default_factory=TrainerConfig)


@dataclass
class VFIDataConfig:
    data_path: str = "kitti_data"  # KITTI raw root
    train_split: str = "eigen_zhou/train"  # its lines' frames with both neighbours: triplets
    val_split: str = "eigen_zhou/val"  # held-out triplets for PSNR; "" skips validation
    height: int = 192  # frames are resized to this ...
    width: int = 640  # ... and this
    crop: list[int] = field(default_factory=lambda: [160, 576])  # ... then cropped (H, W) to train
    channel_flip_prob: float = 0.5  # training augmentation: RGB -> BGR
    vertical_flip_prob: float = 0.3  # training augmentation: upside down
    horizontal_flip_prob: float = 0.5  # training augmentation: mirrored
    time_reversal_prob: float = 0.5  # the outer frames swapped
    batch_size: int = 16  # per device
    num_workers: int = 4  # data-loading processes per device
    img_ext: str | None = None  # png | jpg | None to detect


@dataclass
class VFIModelConfig:
    vfi_net: str = "ifrnet_l"  # a registered interpolator (hybriddepth.models.list_vfi_nets())
    vfi_args: dict[str, Any] = field(default_factory=dict)  # its options
    init_from: str | None = None  # a vfi_net.safetensors (or run) to start from


@dataclass
class VFILossConfig:
    census_weight: float = 1.0  # the 7x7 census term beside the Charbonnier one
    geometry_weight: float = 0.01  # the decoders' feature estimates against the true frame's


@dataclass
class VFIConfig(_Run):
    """The frame interpolator's training (``hybrid-depth train-vfi``): triplets of a video."""

    stage: str = "vfi"
    name: str = "vfi"  # run name; the run directory defaults to runs/<name>
    run_dir: str | None = None  # where config, logs and checkpoints go
    seed: int = 1234  # Python, NumPy and torch generators (data order, augmentation, init)
    data: VFIDataConfig = field(default_factory=VFIDataConfig)
    model: VFIModelConfig = field(default_factory=VFIModelConfig)
    loss: VFILossConfig = field(default_factory=VFILossConfig)
    optim: OptimConfig = field(
        default_factory=lambda: OptimConfig(
            optimizer="adamw",
            lr=1e-4,
            weight_decay=1e-2,
            epochs=150,
            scheduler="cosine",
            cosine_min_lr=1e-5,
        )
    )
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(gradient_clip_val=5.0))


@dataclass
class BEVDataConfig:
    data_path: str = "data/nuscenes"  # the folder holding <version>/ (the devkit's dataroot)
    version: str = "v1.0-trainval"  # the tables' folder (v1.0-synthetic for synth-nuscenes)
    train_split: str = "train"  # a devkit split or one of <version>/splits.json
    val_split: str = "val"  # held out, scored by the devkit's DetectionEval; "" skips it
    image_size: list[int] = field(default_factory=lambda: [256, 704])  # (H, W) of the inputs
    classes: list[str] = field(default_factory=lambda: ["car", "pedestrian"])  # detected
    augment: bool = True  # BEVDet's image and BEV augmentation when training
    batch_size: int = 8  # per device
    num_workers: int = 4  # data-loading processes per device


@dataclass
class BEVModelConfig:
    bev_net: str = "bevdet_r50"  # a registered BEVDet (hybriddepth.bev.model)
    bev_args: dict[str, Any] = field(default_factory=dict)  # its options (image_size and
    # classes come from data.*)


@dataclass
class EMAConfig:
    """An exponential moving average of the weights, BEVDet's ``MEGVIIEMAHook``: after each
    optimiser step every float tensor of the net (parameters and BN statistics) moves to
    ``d * ema + (1 - d) * net`` with ``d = decay * (1 - exp(-updates / 2000))``, ``updates``
    counted from ``init_updates``. Validation scores and the exports hold the averaged net."""

    enabled: bool = True  # average the weights (validation and exports use the average)
    decay: float = 0.999  # the decay the ramp rises to
    init_updates: int = 10560  # BEVDet-R50's (its ramp then starts at d = 0.994)


@dataclass
class BEVConfig(_Run):
    """BEV detection (``hybrid-depth bev-train``): BEVDet on nuScenes-layout data."""

    stage: str = "bev"
    name: str = "bevdet_r50"  # run name; the run directory defaults to runs/<name>
    run_dir: str | None = None  # where config, logs and checkpoints go
    seed: int = 0  # Python, NumPy and torch generators (data order, augmentation, init)
    data: BEVDataConfig = field(default_factory=BEVDataConfig)
    model: BEVModelConfig = field(default_factory=BEVModelConfig)
    optim: OptimConfig = field(
        default_factory=lambda: OptimConfig(
            optimizer="adamw",
            lr=2e-4,
            weight_decay=1e-7,
            epochs=24,
            lr_step_epochs=24,
            warmup_steps=200,
        )
    )
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(gradient_clip_val=5.0))
    ema: EMAConfig = field(default_factory=EMAConfig)


@dataclass
class StillsConfig:
    """Stills of the procedural world (``hybriddepth.data.synthetic.stills``): scenes of their
    own random stream, none of them a drive of the demo's world (seed 0) or of the probes'."""

    seed: int = 100  # the stream the scenes are drawn from
    scenes: int = 160  # scenes drawn
    frames: int = 8  # stills per scene, 5 frames (about 5 m) apart
    width: int = 320  # still width, pixels (the demo's training width)
    height: int = 96  # still height, pixels
    workers: int = 2  # processes rendering the stills (the stills do not depend on it)


@dataclass
class DinoPretrainConfig:
    """DINOv2-style self-distillation (the ``dino`` tower only)."""

    prototypes: int = 256  # the heads' output dimension K
    head_hidden: int = 256  # the heads' MLP width
    head_bottleneck: int = 64  # the heads' bottleneck before the prototypes
    student_temperature: float = 0.1  # softmax temperature of the student
    teacher_temperature: float = 0.04  # of the teacher (sharpening)
    centring: str = "sinkhorn"  # the teacher's targets: sinkhorn (DINOv2's Sinkhorn-Knopp:
    # every prototype an equal share of the batch) | ema (DINO's: minus a running centre)
    center_momentum: float = 0.9  # ema centring: the running centre's momentum
    freeze_prototypes_epochs: int = 1  # epochs the prototypes stay as drawn (DINO's
    # freeze_last_layer)
    teacher_momentum: float = 0.99  # the teacher's EMA of the student at the first step;
    # it rises to 1 on a cosine over the run
    global_crops: list[int] = field(default_factory=lambda: [84, 252])  # (H, W) of the 2 global
    # crops: 6x18 patches of 14
    global_scale: list[float] = field(default_factory=lambda: [0.35, 1.0])  # share of the still
    local_crops: int = 4  # local crops per still, seen by the student only
    local_size: list[int] = field(default_factory=lambda: [42, 126])  # (H, W) of each
    local_scale: list[float] = field(default_factory=lambda: [0.08, 0.35])  # share of the still
    colour_jitter: float = 0.1  # brightness, contrast and saturation factors in 1 +- this, no
    # grey views: colour is most of what tells this world's classes apart, and invariance to it
    # (DINO's strong jitter) loses it
    mask_ratio: list[float] = field(default_factory=lambda: [0.1, 0.5])  # iBOT's masked-patch
    # term: the share of each global view's patches the student sees masked (drawn per still)
    patch_weight: float = 1.0  # the masked-patch term's weight beside the image-level one (0:
    # DINO's image-level term alone)


@dataclass
class ProbeConfig:
    """The probes run at the end (``hybrid-depth probe-towers``): stills of one more stream."""

    seed: int = 200  # the probes' stream: neither the pretraining's nor the demo's
    scenes: int = 50  # the first half's stills fit the linear probe, the second's score it
    frames: int = 4  # stills per scene


@dataclass
class TowersConfig(_Run):
    """Pretraining of a tower on the world's stills (``hybrid-depth pretrain-towers``): no
    depth, pose or distance signal."""

    stage: str = "towers"
    name: str = "towers_resnet"  # run name; the run directory defaults to runs/<name>
    run_dir: str | None = None  # where config, logs, checkpoints and the tower go
    seed: int = 0  # Python, NumPy and torch generators (init, crops, order)
    tower: str = "resnet"  # clip (contrastive on captions) | dino (self-distillation) | resnet
    # (multi-label classes present in each crop): the towers of the demo's nets
    batch_size: int = 32  # stills per step
    data: StillsConfig = field(default_factory=StillsConfig)
    dino: DinoPretrainConfig = field(default_factory=DinoPretrainConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    optim: OptimConfig = field(
        default_factory=lambda: OptimConfig(
            optimizer="adamw", lr=1e-3, weight_decay=0.05, epochs=10, scheduler="onecycle"
        )
    )
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(log_every_n_steps=10))


def coarse_run_name(init_from: str | None) -> str | None:
    """The coarse run a fine config starts from, when ``model.init_from`` is the conventional
    ``runs/<name>/stage1.safetensors`` (``<name>`` then also names the coarse preset)."""
    return _conventional_run(init_from, "stage1.safetensors")


def vfi_run_name(vfi_from: str | None) -> str | None:
    """The interpolator's run a Mono-ViFI config takes, when ``vifi.vfi_from`` (or
    ``test_vfi_from``) is the conventional ``runs/<name>/vfi_net.safetensors`` (``<name>`` then
    also names the train-vfi preset)."""
    return _conventional_run(vfi_from, "vfi_net.safetensors")


def _conventional_run(path: str | None, file: str) -> str | None:
    match = re.fullmatch(rf"runs/(\w+)/{re.escape(file)}", path or "")
    return match[1] if match else None


STAGE_COMMANDS = {
    "fine": "hybrid-depth train",
    "coarse": "hybrid-depth coarse",
    "vfi": "hybrid-depth train-vfi",
    "bev": "hybrid-depth bev-train",
    "towers": "hybrid-depth pretrain-towers",
}


def list_presets() -> list[str]:
    return sorted(
        p.name.removesuffix(".yaml")
        for p in resources.files("hybriddepth.configs").iterdir()
        if p.name.endswith(".yaml")
    )


def preset_stage(name_or_path: str) -> str:
    """The stage a preset configures: "fine" (``hybrid-depth train``), "coarse", "vfi" or
    "bev"."""
    return _read_yaml(_preset_path(name_or_path)).get("stage", "fine")


def _preset_path(name_or_path: str) -> Path:
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        if not path.is_file():
            raise ConfigError(f"config file {path} not found")
        return path
    packaged = Path(str(resources.files("hybriddepth.configs") / f"{name_or_path}.yaml"))
    if not packaged.is_file():
        raise ConfigError(
            f"unknown preset {name_or_path!r}{nearest(name_or_path, list_presets())}; "
            "`hybrid-depth presets` lists them (or give a .yaml file)"
        )
    return packaged


class _StrictLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """YAML's safe loader, refusing a key given twice in one mapping (PyYAML keeps the last).
    Keys a merge (``<<: *defaults``) brings in may be overridden: only a mapping's own keys
    count. On libyaml's parser where PyYAML has it (its wheels do): reading a preset and its
    bases takes a third to a fifth of the pure-Python parser's time (the tests read 650 while
    they are collected)."""

    def construct_mapping(self, node, deep=False):
        seen: dict[Any, yaml.Mark] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                repeated = key in seen
            except TypeError:  # an unhashable key: the safe loader's own error names it
                break
            if repeated:
                raise yaml.constructor.ConstructorError(
                    "while reading a mapping",
                    node.start_mark,
                    f"found the key {key!r} twice (first at line {seen[key].line + 1}); "
                    "give each key once",
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep)


def _read_yaml(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A preset file as a dict, with its ``base`` chain merged under it."""
    if path.resolve() in seen:
        raise ConfigError(f"{path}: 'base' presets form a cycle: {' -> '.join(map(str, seen))}")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read the config file ({err})") from err
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte {err.start}: {err.reason}); save the file as UTF-8"
        ) from err
    try:
        data = yaml.load(text, Loader=_StrictLoader) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({err})") from err
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path}: a config file must be a mapping of keys, got {type(data).__name__}"
        )
    base = data.pop("base", None)
    data = _canonical(data, str(path))
    if base is None:
        return data
    base_path = Path(str(base))
    if base_path.suffix in (".yaml", ".yml") and not base_path.is_absolute():
        base_path = path.parent / base_path  # relative to the preset that names it
    return _merge(_read_yaml(_preset_path(str(base_path)), (*seen, path.resolve())), data)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` merged into ``base``, key by key. A net's options (``depth_args`` ...) merge into
    the base's while the net stays the same; when ``over`` names another net, the base's options
    go (options differ per net) and only those ``over`` gives with it apply, none if it gives
    none."""
    out = dict(base)
    for args, net in _NET_OPTIONS.items():
        if net in over and over[net] != base.get(net):
            out[args] = {}
    for key, value in over.items():
        if key in _NET_OPTIONS and isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **value}
        elif isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


# Other names of a key, accepted in every file and override: the data root is data.data_path in
# every config (Monodepth2's name); the TuSimple loader's root and the devkit's dataroot stay.
KEY_ALIASES = {"data": {"root": "data_path", "dataroot": "data_path"}}


def _canonical(data: dict[str, Any], where: str) -> dict[str, Any]:
    """One source's keys (a config file's or an override's) under their canonical names; an alias
    given beside its key in the same source is refused."""
    for section, aliases in KEY_ALIASES.items():
        part = data.get(section)
        if not isinstance(part, dict):
            continue
        part = dict(part)
        for alias, key in aliases.items():
            if alias in part:
                if key in part:
                    raise ConfigError(
                        f"{where}: {section}.{alias} and {section}.{key} are one key (the first "
                        "is another name of the second); give it once"
                    )
                part[key] = part.pop(alias)
        data = {**data, section: part}
    return data


_NET_OPTIONS = {
    "depth_args": "depth_net",
    "pose_args": "pose_net",
    "teacher_args": "teacher_net",
    "vfi_args": "vfi_net",
    "bev_args": "bev_net",
}


def parse_override(text: str) -> dict[str, Any]:
    """``"optim.lr=2e-4"`` -> ``{"optim": {"lr": 0.0002}}`` (the value is parsed as YAML)."""
    key, eq, value = text.partition("=")
    if not eq or not key.strip():
        raise ConfigError(f"override {text!r} must look like key.sub=value, e.g. optim.lr=2e-4")
    try:  # "key=" means the empty string
        nested: Any = yaml.load(value, Loader=_StrictLoader) if value.strip() else ""
    except yaml.YAMLError as err:
        raise ConfigError(f"override {text!r}: the value is not valid YAML ({err})") from err
    for part in reversed(key.strip().split(".")):
        nested = {part: nested}
    return _canonical(nested, f"override {text!r}")


def under(defaults: list[str], overrides: list[str]) -> list[str]:
    """``defaults`` (``key=value`` overrides a program supplies: a world's paths, say) without
    those ``overrides`` set again, then ``overrides``: the user's word wins, and says so by
    being the only one given for its key."""
    given = [o.partition("=")[0].strip() for o in overrides]
    return [
        d for d in defaults if not any(_overlap(d.partition("=")[0].strip(), key) for key in given)
    ] + list(overrides)


def _overlap(a: str, b: str) -> bool:
    """Keys ``a`` and ``b`` set the same value: equal, or one a section holding the other."""
    return a == b or a.startswith(b + ".") or b.startswith(a + ".")


def _check_repeats(overrides: list[str]) -> None:
    """Refuses a key given twice, or given beside one of its parents (``model.depth_args={..}``
    and ``model.depth_args.pretrained=..``): which should win is the user's to say."""
    given: dict[str, str] = {}
    for text in overrides:
        parts = text.partition("=")[0].strip().split(".")
        aliases = KEY_ALIASES.get(parts[0], {})
        key = ".".join(
            [parts[0], aliases.get(parts[1], parts[1]), *parts[2:]] if parts[1:] else parts
        )
        for earlier, earlier_text in given.items():
            if _overlap(key, earlier):
                raise ConfigError(
                    f"overrides {earlier_text!r} and {text!r} both set {min(key, earlier, key=len)!r}"
                    "; give each key once"
                )
        given[key] = text


def _check_type(value: Any, hint: Any, key: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        # An exact type first: for ``float | int``, 1 must stay the int 1 (one batch), not 1.0.
        exact = [o for o in options if isinstance(o, type) and type(value) is o]
        for option in exact + [o for o in options if o not in exact]:
            try:
                return _check_type(value, option, key)
            except ConfigError:
                continue
        raise ConfigError(f"config key {key!r}: {value!r} is not of type {describe_type(hint)}")
    if hint is type(None):
        if value is None:
            return None
    elif hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "3e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
    elif hint is Any:
        return value
    elif origin is list:
        (item,) = typing.get_args(hint)
        if isinstance(value, list):
            return [_check_type(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
    elif origin is dict:
        if isinstance(value, dict):
            return dict(value)
    elif isinstance(value, hint) and not (hint is int and isinstance(value, bool)):
        return value
    raise ConfigError(f"config key {key!r}: {value!r} is not of type {describe_type(hint)}")


def describe_type(hint: Any) -> str:
    """A type hint as messages and the configuration reference write it."""
    return (
        str(hint).replace("typing.", "")
        if typing.get_origin(hint)
        else getattr(hint, "__name__", str(hint))
    )


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"under {prefix.rstrip('.')!r}" if prefix else "at the top level"
        guesses = "".join(nearest(k, fields).replace("'", f"'{prefix}", 1) for k in unknown)
        raise ConfigError(
            f"unknown config key(s) {[prefix + k for k in unknown]}{guesses}; valid keys {where}: "
            f"{sorted(fields)}"
        )
    values = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(f"config key {prefix + name!r} must be a mapping")
            values[name] = _build(hint, {**_defaults(fields[name]), **value}, f"{prefix}{name}.")
        else:
            values[name] = _check_type(value, hint, prefix + name)
    return cls(**values)


def _defaults(field_: dataclasses.Field) -> dict[str, Any]:
    """The values a nested section's field starts from: its parent's defaults for it (a stage's
    own optimiser, say), which a preset's or override's keys then replace one by one."""
    if field_.default_factory is dataclasses.MISSING:
        return {}
    default = field_.default_factory()
    return {f.name: getattr(default, f.name) for f in dataclasses.fields(default)}


def load_config(preset: str | None = None, overrides: list[str] = (), kind: type = RunConfig):
    """Defaults, then the preset (name or .yaml path), then ``key=value`` overrides, as a
    ``kind`` (RunConfig for the fine stage, CoarseConfig for the coarse one)."""
    data = _read_yaml(_preset_path(preset)) if preset else {}
    _check_repeats(overrides)
    for text in overrides:
        data = _merge(data, parse_override(text))
    return config_from_dict(data, kind, preset)


def config_to_dict(config: RunConfig | CoarseConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def config_from_dict(data: dict[str, Any], kind: type = RunConfig, source: str | None = None):
    """A ``kind`` config from plain data; a config without ``stage`` is a fine-stage one."""
    found = data.get("stage", "fine")
    if found != kind.stage:
        command = STAGE_COMMANDS.get(found)
        where = f"{source}: " if source else ""
        hint = f"run it with {command}" if command else f"stage is one of {list(STAGE_COMMANDS)}"
        if kind.stage == "coarse" and "stage" not in data:
            hint += " (a coarse config says stage: coarse, or starts from base: coarse)"
        raise ConfigError(f"{where}{found!r} config given to {STAGE_COMMANDS[kind.stage]}; {hint}")
    return _build(kind, _canonical(data, source or "config"), "")


def code_revision() -> str:
    """The git revision of the package source (with '+dirty' for local changes), else its version
    (an installed package, even inside some other project's work tree)."""
    from hybriddepth import __version__

    root = Path(__file__).resolve().parents[2]
    try:
        top, rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--show-toplevel", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.splitlines()
        if Path(top).resolve() != root:
            return __version__
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError, ValueError):
        return __version__
    return rev + ("+dirty" if dirty else "")


def config_yaml(config: RunConfig | CoarseConfig) -> str:
    """The merged config as YAML, headed by the code revision (``config.yaml``, ``--print-config``)."""
    return f"# hybrid-depth {code_revision()}\n" + yaml.safe_dump(
        config_to_dict(config), sort_keys=False
    )


def save_config(config: RunConfig | CoarseConfig, path: Path) -> None:
    """Writes the merged config as YAML, headed by the code revision."""
    from hybriddepth.files import atomic_write

    text = config_yaml(config)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))
