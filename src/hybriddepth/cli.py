"""The ``hybrid-depth`` command: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import sys
import textwrap
import warnings
from argparse import SUPPRESS
from collections.abc import Sequence

from hybriddepth.constants import IMPORT_FORMATS, SAVE_FORMATS, TOWERS
from hybriddepth.errors import ConfigError, HybridDepthError


def _cmd_synth(args: argparse.Namespace) -> None:
    from hybriddepth.data.synthetic import generate_world, resolve_config

    config = resolve_config(
        args.preset,
        seed=args.seed,
        drives=args.drives,
        frames=args.frames,
        stereo=args.stereo or None,
        moving_objects=args.moving_objects,
    )
    manifest = generate_world(args.out, config, workers=args.workers)
    lines = manifest["split_lines"]
    print(
        f"wrote {config.drives} drives x {config.frames} frames at {config.width}x{config.height} to {args.out} "
        f"({manifest['frames_per_second']:.2f} frames/s); split lines train/val/test = "
        f"{lines['train']}/{lines['val']}/{lines['test']} in {args.out}/splits/synthetic/"
    )


def _cmd_synth_nuscenes(args: argparse.Namespace) -> None:
    from hybriddepth.data.synthetic.nuscenes import generate_nuscenes, resolve_config

    config = resolve_config(
        args.preset,
        seed=args.seed,
        scenes=args.scenes,
        keyframes=args.keyframes,
        val_scenes=args.val_scenes,
    )
    manifest = generate_nuscenes(args.out, config, workers=args.workers)
    boxes = ", ".join(f"{n} {name}" for name, n in manifest["annotations"].items())
    print(
        f"wrote {config.scenes} scenes x {config.keyframes} samples (6 cameras at "
        f"{config.width}x{config.height}, a 32-beam LiDAR; {boxes}) to {args.out}; the devkit "
        f"loads it as NuScenes(version='{manifest['version']}', dataroot='{args.out}'), splits "
        + ", ".join(f"{k} ({len(v)} scenes)" for k, v in manifest["splits"].items())
    )


def _cmd_export_gt(args: argparse.Namespace) -> None:
    from hybriddepth.data.kitti import export_ground_truth

    path = export_ground_truth(
        args.data_path,
        args.split_file,
        args.out_file,
        source=args.source,
        duplicates=args.duplicates,
    )
    print(f"wrote {path}")


def _run_config(args: argparse.Namespace, kind: str):
    """The command's merged config, or None once ``--print-config`` has printed it."""
    from hybriddepth import config

    merged = config.load_config(args.config, args.overrides, getattr(config, kind))
    if args.print_config:
        print(config.config_yaml(merged), end="")
        return None
    return merged


def _cmd_train(args: argparse.Namespace) -> None:
    config = _run_config(args, "RunConfig")
    if config is not None:
        from hybriddepth.train import train

        train(config, resume=args.resume)  # it prints its summary


def _cmd_coarse(args: argparse.Namespace) -> None:
    config = _run_config(args, "CoarseConfig")
    if config is None:
        return
    from hybriddepth.train.coarse import train_coarse

    run_dir = train_coarse(config, resume=args.resume)
    print(
        f"run directory: {run_dir}; the fine stage starts from it with model.init_from={run_dir / 'stage1.safetensors'}"
    )


def _cmd_train_vfi(args: argparse.Namespace) -> None:
    config = _run_config(args, "VFIConfig")
    if config is None:
        return
    from hybriddepth.train.vfi import train_vfi

    run_dir = train_vfi(config, resume=args.resume)
    print(f"run directory: {run_dir}; its interpolator: {run_dir / 'vfi_net.safetensors'}")


def _cmd_bev_train(args: argparse.Namespace) -> None:
    config = _run_config(args, "BEVConfig")
    if config is None:
        return
    from hybriddepth.train.bev import train_bev

    run_dir = train_bev(config, resume=args.resume)
    print(f"run directory: {run_dir}; its detector: {run_dir / 'bev_net.safetensors'}")


def _cmd_pretrain_towers(args: argparse.Namespace) -> None:
    from hybriddepth import config

    if not (args.tower or args.config):
        raise config.ConfigError(
            f"pretrain-towers: name the tower ({', '.join(TOWERS)}) or a preset (--config)"
        )
    overrides = [f"run_dir={args.out}", *args.overrides]
    merged = config.load_config(
        args.config or f"towers_{args.tower}", overrides, config.TowersConfig
    )
    if args.tower and merged.tower != args.tower:
        raise config.ConfigError(
            f"{args.config} pretrains the {merged.tower} tower, not {args.tower}: give "
            f"pretrain-towers {merged.tower}, or a preset of the {args.tower} tower"
        )
    if args.print_config:
        print(config.config_yaml(merged), end="")
        return
    from hybriddepth.train.towers import pretrain_tower

    run_dir = pretrain_tower(merged, resume=args.resume)
    print(f"run directory: {run_dir}; the tower: {run_dir / 'tower.safetensors'}")


def _cmd_probe_towers(args: argparse.Namespace) -> None:
    from hybriddepth.config import ProbeConfig
    from hybriddepth.eval.probes import format_probes, probe_towers
    from hybriddepth.train.towers import check_probe_config

    weights = _tower_weights(args.weights)
    config = ProbeConfig(seed=args.seed, scenes=args.scenes, frames=args.frames)
    check_probe_config(config)
    _check_json(args.json)
    rows = probe_towers(args.towers, weights, config)
    print(format_probes(rows))
    _write_json(args.json, {"probe": vars(config), "towers": rows})


def _tower_weights(pairs: list[str]) -> dict[str, str]:
    """``TOWER=FILE`` arguments as {tower: file}."""
    from hybriddepth.errors import ConfigError

    weights = {}
    for pair in pairs:
        tower, _, file = pair.partition("=")
        if tower not in TOWERS or not file:
            raise ConfigError(f"--weights {pair!r}: give TOWER=FILE, TOWER one of {TOWERS}")
        weights[tower] = file
    return weights


def _cmd_presets(args: argparse.Namespace) -> None:
    from hybriddepth.reference import preset_summary, presets_by_command

    for command, names in presets_by_command().items():
        if args.for_command in (None, command):
            print(f"hybrid-depth {command} --config PRESET:")
            width = max(map(len, names))
            for name in names:
                print(f"  {name:<{width}}  {preset_summary(name)}")


def _cmd_bev_eval(args: argparse.Namespace) -> None:
    from hybriddepth.bev.devkit import format_summary
    from hybriddepth.train.bev import evaluate_bev

    summary = evaluate_bev(
        args.checkpoint,
        args.data_path,
        args.nuscenes_version,
        args.split,
        args.out,
        args.batch_size,
    )
    print(format_summary(summary))
    print(f"wrote {args.out}/results.json and {args.out}/metrics_summary.json")


def _cmd_evaluate(args: argparse.Namespace) -> None:
    from hybriddepth.eval import evaluate_checkpoint, format_metrics_table

    _check_json(args.json)
    row = evaluate_checkpoint(
        args.checkpoint,
        args.data_path,
        args.split_file,
        args.gt,
        protocol=args.protocol,
        post_process=args.post_process,
        batch_size=args.batch_size,
        device=args.device,
        mode=args.mode,
    )
    extra = {
        "model": row["model"],
        "split": args.split_file,
        "resolution": row["resolution"],
        "post-processed": row["post_process"],
        "protocol": row["protocol"],
    }
    if "mode" in row:
        extra["multi-frame mode"] = row["mode"]
    if "frames_without_previous" in row:
        extra["frames without a previous frame"] = row["frames_without_previous"]
    if "frames_without_neighbours" in row:
        extra["frames missing a neighbour"] = row["frames_without_neighbours"]
    if row["ratio_median"] is not None:
        extra["scale ratio median / std"] = f"{row['ratio_median']:.3f} / {row['ratio_std']:.3f}"
    print(format_metrics_table(row["metrics"], extra))
    _write_json(args.json, row)


def _cmd_evaluate_pose(args: argparse.Namespace) -> None:
    from hybriddepth.eval import evaluate_pose_checkpoint

    _check_json(args.json)
    row = evaluate_pose_checkpoint(
        args.checkpoint,
        args.data_path,
        args.split_file,
        end_snippets=not args.full_snippets_only,
        batch_size=args.batch_size,
        device=args.device,
    )
    ate = row["ate"]
    snippets = f"{row['snippet_length']}-frame snippets" + (
        " (the shorter end ones included, as Monodepth2)" if row["end_snippets"] else ""
    )
    print(
        f"{row['model']} on {row['split']}: ATE {ate['mean']:.4f} +- {ate['std']:.4f} m "
        f"over {ate['count']} {snippets}"
    )
    _write_json(args.json, row)


def _check_json(path: str | None) -> None:
    """``--json``'s file checked before the evaluation that fills it."""
    if path:
        from hybriddepth.files import out_file

        out_file(path, "--json", ".json")


def _write_json(path: str | None, row: dict) -> None:
    if path:
        import json
        from pathlib import Path

        from hybriddepth.files import atomic_write

        text = json.dumps(row, indent=2) + "\n"
        atomic_write(Path(path), lambda tmp: Path(tmp).write_text(text))
        print(f"wrote {path}")


def _cmd_predict(args: argparse.Namespace) -> int:
    from hybriddepth.inference.predict import predict_files

    written, failed = predict_files(
        args.checkpoint,
        args.inputs,
        args.out,
        args.save,
        batch_size=args.batch_size,
        intrinsics=args.intrinsics,
        post_process=args.post_process,
        device=args.device,
        precision=args.precision,
        compile=args.compile,
    )
    print(f"wrote {len(written)} files to {args.out}")
    if failed:
        print(f"{len(failed)} input(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def _cmd_export(args: argparse.Namespace) -> None:
    from hybriddepth.inference.bundle import export_bundle

    config = export_bundle(args.checkpoint, args.out, onnx=args.onnx)
    files, card = ", ".join(config["files"].values()), config["card"]
    print(
        f"wrote {args.out}: {files} and config.json ({card['name']}, {card['width']}x{card['height']}, {card['scale']} depth)"
    )


def _cmd_import_weights(args: argparse.Namespace) -> None:
    from hybriddepth.published import import_weights

    written = import_weights(args.format, args.source, args.out, args.vfi)
    print(f"wrote {args.out}: {', '.join(p.name for p in written)}")


def _cmd_serve(args: argparse.Namespace) -> None:
    from hybriddepth.inference.serve import serve

    serve(args.checkpoint, host=args.host, port=args.port, device=args.device)


def _cmd_demo(args: argparse.Namespace) -> None:
    from hybriddepth.demo import FULL_PRESETS, run_bev_demo, run_demo

    if args.full and args.config:
        raise ConfigError("--full picks the presets itself: give --full or --config")
    if args.bev:
        if args.full or args.config:
            raise ConfigError("--bev runs the BEV presets: give it without --full and --config")
        run_bev_demo(args.out, args.seed, overrides=args.overrides)
        return
    run_demo(
        args.out,
        args.world_preset,
        FULL_PRESETS if args.full else args.config,
        args.seed,
        args.drives,
        args.frames,
        args.overrides,
    )


# The fixed sets of values options take, here or in the torch-free constants, so that a wrong one
# is refused before torch is imported (tests/test_cli.py checks those written here against the
# library's own lists).
CHOICES = {
    "world": ("tiny", "small", "kitti"),
    "nuscenes_world": ("tiny", "small", "nuscenes"),
    "protocol": ("eigen", "eigen_stereo", "eigen_benchmark", "eigen_benchmark_stereo"),
    "mode": (
        "previous",
        "zero_cost_volume",
        "static_camera",
        "teacher",
        "neighbours",
        "single_frame",
    ),
    "save": SAVE_FORMATS,
    "format": IMPORT_FORMATS,
    "tower": TOWERS,
}


def _save_formats(text: str) -> list[str]:
    """``--save``'s comma-separated formats, each one of ``CHOICES["save"]``."""
    formats = [f.strip() for f in text.split(",") if f.strip()]
    unknown = [f for f in formats if f not in CHOICES["save"]]
    if unknown or not formats:
        raise argparse.ArgumentTypeError(
            f"{text!r}: choose among {', '.join(CHOICES['save'])} (comma-separated)"
        )
    return formats


def _world_arguments(parser: argparse.ArgumentParser, presets: str, units: str) -> None:
    """The options every world generator takes: its preset, folder, seed and processes."""
    parser.add_argument(
        "--preset",
        default="tiny",
        choices=CHOICES[presets],
        help=f"world size: {' | '.join(CHOICES[presets])}",
    )
    parser.add_argument("--out", required=True, help="folder to write the world into")
    parser.add_argument("--seed", type=int, default=0, help="the world's random seed")
    parser.add_argument(
        "--workers", type=int, default=1, help=f"render {units} in this many processes"
    )


class _Version(argparse.Action):
    """``--version``: the package version and the code revision it runs (git, when a checkout)."""

    def __init__(self, option_strings, dest=SUPPRESS, default=SUPPRESS, help=None):
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from hybriddepth import __version__
        from hybriddepth.config import code_revision

        revision = code_revision()
        shown = "" if revision == __version__ else f" (code revision {revision})"
        print(f"hybrid-depth {__version__}{shown}")
        parser.exit()


# The groups ``hybrid-depth --help`` lists the commands in, in the order people use them.
GROUPS = {
    "synth": "data",
    "synth-nuscenes": "data",
    "export-gt": "data",
    "coarse": "train",
    "train": "train",
    "train-vfi": "train",
    "bev-train": "train",
    "presets": "train",
    "pretrain-towers": "weights",
    "evaluate": "evaluate",
    "evaluate-pose": "evaluate",
    "bev-eval": "evaluate",
    "probe-towers": "evaluate",
    "predict": "use",
    "export": "use",
    "serve": "use",
    "import-weights": "weights",
    "demo": "demo",
}


class _Commands:
    """The subcommands, each with its help line as its description and its defaults shown;
    ``listing()`` is the top-level help's list of them, by group."""

    def __init__(self, subparsers):
        self.subparsers = subparsers
        self.helps: dict[str, str] = {}

    def add_parser(self, name: str, help: str) -> argparse.ArgumentParser:
        self.helps[name] = help
        return self.subparsers.add_parser(
            name,
            description=help[0].upper() + help[1:] + ".",
            formatter_class=_Help,
            allow_abbrev=False,
        )

    def listing(self) -> str:
        width = max(map(len, self.helps))
        lines = []
        for group in dict.fromkeys(GROUPS.values()):
            lines.append(f"  {group}")
            lines += [
                f"    {name:<{width}}  {self.helps[name]}"
                for name in GROUPS
                if GROUPS[name] == group
            ]
        return "\n".join(lines)


class _Help(argparse.HelpFormatter):
    """Help with each option's default appended, where it has one worth showing (not for
    required options, flags, or help that states its default itself)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = not (action.required or any(action.default is v for v in (None, False, SUPPRESS)))
        if shown and "default" not in text and action.option_strings:
            text += " (default: %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    from hybriddepth import reference  # the configs' module: no torch
    from hybriddepth.config import ProbeConfig

    parser = argparse.ArgumentParser(
        prog="hybrid-depth",
        allow_abbrev=False,  # --out never stands for --out-file
        usage="hybrid-depth [-h] [--version] COMMAND ...",
        description=textwrap.fill(
            "Hybrid-depth: self-supervised monocular depth from CLIP and DINOv2 features under "
            "coarse-to-fine language guidance (ICCV 2025), as the depth encoder of the "
            "Monodepth2, ManyDepth and Mono-ViFI hosts and the image encoder of BEVDet.",
            88,
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--version", action=_Version, help="print the version and code revision, and exit"
    )
    sub = _Commands(
        parser.add_subparsers(
            dest="command", required=True, metavar="COMMAND", help=SUPPRESS, prog="hybrid-depth"
        )
    )

    synth = sub.add_parser(
        "synth", help="generate the procedural driving world (KITTI raw/odometry + TuSimple)"
    )
    _world_arguments(synth, "world", "drives")
    synth.add_argument("--drives", type=int, help="number of drives (default: the preset's)")
    synth.add_argument("--frames", type=int, help="frames per drive (default: the preset's)")
    synth.add_argument(
        "--stereo", action="store_true", help="also render image_03 (0.54 m baseline)"
    )
    synth.add_argument(
        "--moving-objects", type=int, help="moving cars per drive (default: the preset's)"
    )
    synth.set_defaults(func=_cmd_synth)

    synth_nuscenes = sub.add_parser(
        "synth-nuscenes",
        help="generate the procedural world in the nuScenes layout (6 cameras, LiDAR, 3D boxes)",
    )
    _world_arguments(synth_nuscenes, "nuscenes_world", "scenes")
    synth_nuscenes.add_argument("--scenes", type=int, help="scenes (default: the preset's)")
    synth_nuscenes.add_argument(
        "--keyframes", type=int, help="samples (2 Hz keyframes) per scene (default: the preset's)"
    )
    synth_nuscenes.add_argument(
        "--val-scenes", type=int, help="scenes of the validation split (default: the preset's)"
    )
    synth_nuscenes.set_defaults(func=_cmd_synth_nuscenes)

    bev_eval = sub.add_parser(
        "bev-eval",
        help="detect on a nuScenes-layout split and score with the devkit's DetectionEval",
    )
    bev_eval.add_argument(
        "--checkpoint", required=True, help="a bev-train run directory or its bev_net.safetensors"
    )
    bev_eval.add_argument(
        "--data-path",
        "--dataroot",
        required=True,
        help="the nuScenes root, holding <version>/ (the devkit's dataroot)",
    )
    bev_eval.add_argument(
        "--nuscenes-version",
        default="v1.0-trainval",
        help="the tables' folder under the root (v1.0-synthetic: the procedural world's)",
    )
    bev_eval.add_argument("--split", default="val", help="a devkit split or one of splits.json")
    bev_eval.add_argument("--out", required=True, help="folder for results.json and the metrics")
    bev_eval.add_argument("--batch-size", type=int, default=2, help="samples per forward pass")
    bev_eval.set_defaults(func=_cmd_bev_eval)

    export = sub.add_parser("export-gt", help="export ground-truth depth of a split to one .npz")
    export.add_argument(
        "--data-path", required=True, help="KITTI raw root (holding the <date> folders)"
    )
    export.add_argument(
        "--split-file",
        required=True,
        help="a split file ('folder frame side' per line) or a packaged split (eigen/test)",
    )
    export.add_argument("--out-file", required=True, help="the .npz file to write")
    export.add_argument(
        "--source",
        choices=["lidar", "annotated"],
        default="lidar",
        help="lidar: project the velodyne scan (Eigen); annotated: proj_depth/groundtruth PNGs (Eigen benchmark)",
    )
    export.add_argument(
        "--duplicates",
        choices=["reference", "exact"],
        default="reference",
        help="reference: Monodepth2's duplicate-pixel handling, bit for bit; exact: true "
        "duplicates only",
    )
    export.set_defaults(func=_cmd_export_gt)

    for name, func, what, example in (
        ("coarse", _cmd_coarse, "stage 1: rank lane patches against depth prompts", "coarse"),
        ("train", _cmd_train, "self-supervised depth training (Lightning)", "monodepth2_r18"),
        (
            "train-vfi",
            _cmd_train_vfi,
            "train a frame interpolator (Mono-ViFI's IFRNet) on a video's triplets",
            "vfi_ifrnet_l",
        ),
        (
            "bev-train",
            _cmd_bev_train,
            "train a BEV detector (BEVDet) on nuScenes-layout data",
            "bevdet_r50",
        ),
    ):
        run = sub.add_parser(name, help=what)
        run.add_argument(
            "--config", required=True, help=f"a preset name (e.g. {example}) or a .yaml file"
        )
        run.add_argument(
            "--resume", action="store_true", help="continue the run from its checkpoints/last.ckpt"
        )
        run.add_argument(
            "--print-config",
            action="store_true",
            help="print the merged config (YAML, as the run directory's config.yaml) and stop",
        )
        run.add_argument(
            "overrides",
            nargs="*",
            metavar="KEY=VALUE",
            help="config overrides, e.g. optim.lr=2e-4 data.batch_size=8",
        )
        run.set_defaults(func=func)

    towers = sub.add_parser(
        "pretrain-towers",
        help="pretrain a tower of the demo's nets on the procedural world (no depth signal)",
    )
    towers.add_argument(
        "tower", nargs="?", choices=CHOICES["tower"], help="clip | dino | resnet (or --config)"
    )
    towers.add_argument(
        "--out", required=True, help="the run folder: config, logs, checkpoints, the tower"
    )
    towers.add_argument(
        "--config", help="a preset or .yaml file (default: the tower's, towers_<tower>)"
    )
    towers.add_argument(
        "--resume", action="store_true", help="continue the run from its checkpoints/last.ckpt"
    )
    towers.add_argument(
        "--print-config", action="store_true", help="print the merged config (YAML) and stop"
    )
    towers.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. optim.epochs=4"
    )
    towers.set_defaults(func=_cmd_pretrain_towers)

    probes = sub.add_parser(
        "probe-towers",
        help="probe towers on held-out stills: linear segmentation, CLIP caption retrieval",
    )
    probes.add_argument(
        "--towers",
        nargs="+",
        default=list(CHOICES["tower"]),
        choices=CHOICES["tower"],
        help="the towers to probe",
    )
    probes.add_argument(
        "--weights",
        nargs="*",
        default=[],
        metavar="TOWER=FILE",
        help="a tower's weights file (a pretrain-towers run's tower.safetensors); the others "
        "take the shipped world-pretrained ones",
    )
    held_out = ProbeConfig()
    probes.add_argument("--seed", type=int, default=held_out.seed, help="the stills' stream")
    probes.add_argument("--scenes", type=int, default=held_out.scenes, help="held-out scenes")
    probes.add_argument("--frames", type=int, default=held_out.frames, help="stills per scene")
    probes.add_argument("--json", help="also write the results to this JSON file")
    probes.set_defaults(func=_cmd_probe_towers)

    presets = sub.add_parser("presets", help="list the packaged presets of each training command")
    presets.add_argument(
        "for_command",
        nargs="?",
        metavar="COMMAND",
        choices=[command for command, _ in reference.COMMANDS.values()],
        help="only this command's presets: train | coarse | train-vfi | bev-train",
    )
    presets.set_defaults(func=_cmd_presets)

    for name, func, what, data in (
        ("evaluate", _cmd_evaluate, "depth (Eigen protocol)", "KITTI raw root"),
        ("evaluate-pose", _cmd_evaluate_pose, "pose (ATE on odometry)", "KITTI odometry root"),
    ):
        ev = sub.add_parser(name, help=f"evaluate {what} of a trained network")
        ev.add_argument(
            "--checkpoint",
            required=True,
            help="a run directory or its depth_net/pose_net .safetensors",
        )
        ev.add_argument("--data-path", required=True, help=data)
        ev.add_argument(
            "--split-file",
            required=True,
            help="a split file or a packaged split name (eigen/test, odom/test_09 ...)",
        )
        ev.add_argument("--batch-size", type=int, default=8, help="images per forward pass")
        ev.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda when available)")
        ev.add_argument("--json", help="also write the results row to this JSON file")
        ev.set_defaults(func=func)
        if name == "evaluate":
            ev.add_argument(
                "--gt",
                required=True,
                help="ground truth from hybrid-depth export-gt for this split",
            )
            ev.add_argument(
                "--protocol",
                default="eigen",
                choices=CHOICES["protocol"],
                help="eigen (median scaling) | eigen_stereo (x5.4: stereo-trained) | "
                "eigen_benchmark | eigen_benchmark_stereo (the improved ground truth)",
            )
            ev.add_argument(
                "--post-process",
                action="store_true",
                help="average with the mirrored prediction (as the paper reports)",
            )
            ev.add_argument(
                "--mode",
                default=None,
                choices=CHOICES["mode"],
                help="multi-frame (ManyDepth) runs: previous (match the previous frame: the "
                "default), zero_cost_volume (single-frame mode), static_camera (the current "
                "frame as the previous one), or teacher (the run's single-frame teacher); "
                "Mono-ViFI runs: neighbours (frames -1 and +1: the default) or single_frame",
            )
        else:
            ev.add_argument(
                "--full-snippets-only",
                action="store_true",
                help="score only the full 5-frame snippets (Monodepth2 also scores the three "
                "shorter ones that start at frames N-4 .. N-2 of an N-frame sequence)",
            )

    predict = sub.add_parser(
        "predict", help="depth of images, folders, globs and videos: .npy, 16-bit PNG, colour, .ply"
    )
    predict.add_argument(
        "--checkpoint",
        required=True,
        help="a run directory, depth_net.safetensors or an export bundle",
    )
    predict.add_argument(
        "inputs",
        nargs="+",
        metavar="INPUT",
        help="image files, folders, globs, videos (a multi-frame run matches each image with "
        "the one before it in its folder or video)",
    )
    predict.add_argument("--out", required=True, help="output folder")
    predict.add_argument(
        "--save",
        default="npy,color",
        type=_save_formats,
        help="comma-separated: npy (float32 depth), png16 (uint16, depth*256), color, ply "
        "(needs --intrinsics)",
    )
    predict.add_argument("--batch-size", type=int, default=8, help="images per forward pass")
    predict.add_argument(
        "--intrinsics",
        help='camera JSON for point clouds: a 3x3 K, {"K": ...} or {"fx","fy","cx","cy"}, pixels or normalised',
    )
    predict.add_argument(
        "--post-process", action="store_true", help="average with the mirrored image's prediction"
    )
    predict.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda when available)")
    predict.add_argument(
        "--precision",
        choices=["fp32", "bf16", "fp16"],
        default="fp32",
        help="bf16 / fp16: autocast the net (fp16 on a GPU only; bf16 helps CPUs with AMX)",
    )
    predict.add_argument(
        "--compile", action="store_true", help="run the net through torch.compile (warms up once)"
    )
    predict.set_defaults(func=_cmd_predict)

    bundle = sub.add_parser(
        "export",
        help="an inference bundle (safetensors + config.json, optionally ONNX) without the text encoder",
    )
    bundle.add_argument(
        "--checkpoint", required=True, help="a run directory or depth_net.safetensors"
    )
    bundle.add_argument("--out", required=True, help="bundle folder")
    bundle.add_argument("--onnx", action="store_true", help="also write model.onnx")
    bundle.set_defaults(func=_cmd_export)

    imports = sub.add_parser(
        "import-weights",
        help="a published model (Monodepth2's, ManyDepth's, the Hybrid-depth authors', "
        "Mono-ViFI's depth models and interpolators) as a run directory",
    )
    imports.add_argument(
        "--format",
        required=True,
        choices=CHOICES["format"],
        help="monodepth2 | manydepth | hybrid-depth-authors (weights folders) | "
        "hybrid-depth-authors-stage1 (their stage1.ckpt) | mono-vifi (a ResNet18_*.pth depth "
        "model, with --vfi) | mono-vifi-vfi (an IFRNet .pth)",
    )
    imports.add_argument(
        "source",
        help="the published weights folder (or the one file): a path, hf://OWNER/REPO[@REVISION]"
        "[/PATH] on the Hugging Face Hub, or an http(s) address of a file or .zip archive",
    )
    imports.add_argument("--out", required=True, help="a new folder: the run directory to write")
    imports.add_argument(
        "--vfi",
        help="--format mono-vifi: the interpolator its fused depth runs with (IFRNet_S_KITTI.pth; "
        "a path, hf:// location or address, as the source)",
    )
    imports.set_defaults(func=_cmd_import_weights)

    serve = sub.add_parser(
        "serve", help="a local web demo (Gradio): upload an image, see its depth"
    )
    serve.add_argument(
        "--checkpoint", required=True, help="a run directory, depth_net.safetensors or bundle"
    )
    serve.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on: 127.0.0.1 is this machine only, 0.0.0.0 every interface",
    )
    serve.add_argument("--port", type=int, default=7860, help="port to listen on")
    serve.add_argument("--device", help="cpu, cuda ... (default: cuda when available)")
    serve.set_defaults(func=_cmd_serve)

    demo = sub.add_parser(
        "demo",
        help="generate the procedural world, train Monodepth2 and Hybrid-depth on it, evaluate, plot",
    )
    demo.add_argument("--out", default="runs/demo", help="output folder")
    demo.add_argument(
        "--world-preset",
        default="small",
        choices=CHOICES["world"],
        help="world size: tiny | small | kitti",
    )
    demo.add_argument("--drives", type=int, default=6, help="drives in the world (one is held out)")
    demo.add_argument("--frames", type=int, default=24, help="frames per drive")
    demo.add_argument(
        "--config",
        action="append",
        help="a training preset, one model each; repeat for several (default: demo, "
        "demo_hybrid and demo_hybrid_wo_co)",
    )
    demo.add_argument(
        "--full",
        action="store_true",
        help="also the ManyDepth and Mono-ViFI rows: demo_manydepth, demo_manydepth_hybrid, "
        "demo_monovifi and demo_monovifi_hybrid (the interpolator demo_vfi first; longer)",
    )
    demo.add_argument(
        "--bev",
        action="store_true",
        help="instead: BEVDet without and with the Hybrid-depth encoder on the world in "
        "nuScenes' layout, scored by the nuscenes-devkit",
    )
    demo.add_argument("--seed", type=int, default=0, help="the world's and the training's seed")
    demo.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="training config overrides")
    demo.set_defaults(func=_cmd_demo)
    parser.epilog = (
        f"commands:\n{sub.listing()}\n\nhybrid-depth COMMAND --help shows a command's options."
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # Lightning's own use of a deprecated torch API; nothing a user can act on.
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)")
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        # KEY=VALUE overrides may come after flags (``train --config x --resume optim.lr=1e-4``).
        if (
            extra
            and hasattr(args, "overrides")
            and all("=" in e and not e.startswith("-") for e in extra)
        ):
            args.overrides = [*args.overrides, *extra]
        elif extra:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as stop:  # a refused command line (argparse said why): its status, 2
        if stop.code in (0, None):  # --help, --version
            raise
        return stop.code
    try:
        return args.func(args) or 0
    except HybridDepthError as err:
        print(f"hybrid-depth {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: the shell's convention, 128 + SIGINT
        print(f"hybrid-depth {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
