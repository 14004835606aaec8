"""The ``hybrid-depth`` command: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from hybriddepth.errors import HybridDepthError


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


def _cmd_export_gt(args: argparse.Namespace) -> None:
    from hybriddepth.data.kitti import export_ground_truth

    path = export_ground_truth(
        args.data_path, args.split_file, args.out, source=args.source, duplicates=args.duplicates
    )
    print(f"wrote {path}")


def _cmd_demo(args: argparse.Namespace) -> None:
    from hybriddepth.demo import run_demo

    run_demo(args.out, preset=args.preset, seed=args.seed)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hybrid-depth", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    synth = sub.add_parser(
        "synth", help="generate the procedural driving world (KITTI raw/odometry + TuSimple)"
    )
    synth.add_argument("--preset", default="tiny", help="tiny | small | kitti (default: tiny)")
    synth.add_argument("--out", required=True, help="output folder")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--drives", type=int, help="number of drives (default: the preset's)")
    synth.add_argument("--frames", type=int, help="frames per drive (default: the preset's)")
    synth.add_argument(
        "--stereo", action="store_true", help="also render image_03 (0.54 m baseline)"
    )
    synth.add_argument(
        "--moving-objects", type=int, help="moving cars per drive (default: the preset's)"
    )
    synth.add_argument(
        "--workers", type=int, default=1, help="render drives in this many processes"
    )
    synth.set_defaults(func=_cmd_synth)

    export = sub.add_parser("export-gt", help="export ground-truth depth of a split to one .npz")
    export.add_argument(
        "--data-path", required=True, help="KITTI raw root (holding the <date> folders)"
    )
    export.add_argument(
        "--split-file", required=True, help="split file, 'folder frame side' per line"
    )
    export.add_argument("--out", required=True, help="output .npz")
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
        help="reference: Monodepth2's duplicate-pixel handling, bit for bit (default); exact: true duplicates only",
    )
    export.set_defaults(func=_cmd_export_gt)

    demo = sub.add_parser("demo", help="run the demo on the procedural world")
    demo.add_argument("--out", default="runs/demo", help="run folder (default: runs/demo)")
    demo.add_argument("--preset", default="small", help="world preset (default: small)")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except HybridDepthError as err:
        print(f"hybrid-depth {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
