"""What ``predict`` is given, made bad: intrinsics files and inputs (each bad one skipped with a
warning, the command exiting 1).

The machinery and the shared inputs are in ``support/bad_inputs.py``."""

from __future__ import annotations

from hybriddepth.errors import ConfigError, DataError
from hybriddepth.inference import DepthPredictor, predict_files, read_intrinsics
from support.bad_inputs import (
    DECODE,
    case,
    cli,
    intrinsics,
    matrix_tests,
    predict_cli,
    write,
)

SHAPES = r'intrinsics must be a 3x3 matrix, \{"K": matrix\} or \{"fx", "fy", "cx", "cy"\}'

for name, text, expected in [
    ("malformed", "{not json", r"cannot read intrinsics JSON \(Expecting property name"),
    (
        "negative-focal",
        '{"fx": -700, "fy": 700, "cx": 320, "cy": 96}',
        r"focal lengths must be positive, got fx=-700\.0",
    ),
    (
        "zero-focal",
        '{"fx": 700, "fy": 0, "cx": 320, "cy": 96}',
        r"focal lengths must be positive, got fx=700\.0, fy=0\.0",
    ),
    ("missing-key", '{"fx": 700, "fy": 700, "cx": 320}', SHAPES + r" \('cy'\)"),
    ("matrix-2x2", "[[1, 0], [0, 1]]", SHAPES + r" \(K has shape \(2, 2\), not 3x3\)"),
    ("K-2x3", '{"K": [[1, 0, 0], [0, 1, 0]]}', SHAPES + r" \(K has shape \(2, 3\), not 3x3\)"),
    (
        "text-value",
        '{"fx": "wide", "fy": 700, "cx": 320, "cy": 96}',
        SHAPES + r" \(could not convert",
    ),
    ("null", "null", SHAPES),
]:
    case(f"intrinsics/{name}", DataError, r"{tmp}/camera\.json: " + expected)(
        lambda tmp, env, text=text: read_intrinsics(intrinsics(tmp, text))
    )

case(
    "intrinsics/absent",
    DataError,
    r"{tmp}/camera\.json: cannot read intrinsics JSON \(.*No such file",
)(lambda tmp, env: read_intrinsics(tmp / "camera.json"))

case(
    "intrinsics/cli-negative-focal",
    2,
    r"^hybrid-depth predict: error: {tmp}/camera\.json: focal lengths must be positive",
)(
    lambda tmp, env: predict_cli(
        env,
        tmp,
        env.image,
        options=["--intrinsics", intrinsics(tmp, "[[-5, 0, 3], [0, 5, 2], [0, 0, 1]]")],
    )
)

case("intrinsics/not-finite", DataError, r"{tmp}/camera\.json: intrinsics must be finite")(
    lambda tmp, env: read_intrinsics(
        intrinsics(tmp, '{"fx": NaN, "fy": 1.92, "cx": 0.5, "cy": 0.5}')
    )
)


case(
    "predict/missing-path",
    1,
    r"warning: skipped {tmp}/nowhere\.jpg: not found",
    r"1 input\(s\) failed: {tmp}/nowhere\.jpg",
)(lambda tmp, env: predict_cli(env, tmp, tmp / "nowhere.jpg"))

case(
    "predict/empty-folder",
    1,
    r"warning: skipped {tmp}/empty: folder without images or videos",
)(lambda tmp, env: (tmp / "empty").mkdir() or predict_cli(env, tmp, tmp / "empty"))

case(
    "predict/glob-matching-nothing",
    1,
    r"warning: skipped {tmp}/\*\.tiff: no file matches this pattern",
)(lambda tmp, env: predict_cli(env, tmp, f"{tmp}/*.tiff"))

case(
    "predict/text-file-named-jpg",
    1,
    r"warning: skipped {tmp}/notes\.jpg: {tmp}/notes\.jpg: " + DECODE,
    r"1 input\(s\) failed: {tmp}/notes\.jpg\n",  # and the good image beside it was predicted
)(lambda tmp, env: predict_cli(env, tmp, write(tmp / "notes.jpg", "not an image"), env.image))

case(
    "predict/corrupt-video",
    1,
    r"warning: skipped {tmp}/clip\.mp4: cannot open the video \(",
)(lambda tmp, env: predict_cli(env, tmp, write(tmp / "clip.mp4", b"not a video" * 8)))

case(
    "predict/unknown-save-format",
    ConfigError,
    r"--save exr: choose among npy,png16,color,ply",
)(
    lambda tmp, env: predict_files(
        env.mono, [str(env.image)], tmp / "out", ["exr"], device="cpu", progress=False
    )
)

case(
    "predict/ply-without-intrinsics",
    2,
    r"^hybrid-depth predict: error: --save ply needs camera intrinsics: --intrinsics FILE\.json",
)(lambda tmp, env: predict_cli(env, tmp, env.image, options=["--save", "ply"]))

case(
    "predict/cli-lightning-ckpt",
    2,
    r"^hybrid-depth predict: error: {tmp}/last\.ckpt: a Lightning training checkpoint",
)(
    lambda tmp, env: cli(
        "predict",
        "--checkpoint",
        write(tmp / "last.ckpt", b"PK"),
        "--out",
        tmp / "out",
        env.image,
    )
)

case("predict/out-is-a-file", ConfigError, r"--out {tmp}/out\.txt: a file, not a folder")(
    lambda tmp, env: predict_files(
        env.mono, [str(env.image)], write(tmp / "out.txt", "x"), device="cpu", progress=False
    )
)

case("predict/bad-device", ConfigError, r"--device 'tpu9': not a device")(
    lambda tmp, env: DepthPredictor.from_checkpoint(env.mono, device="tpu9")
)


# the module's part of the matrix: its categories and how many cases they hold
(
    test_the_matrix_covers_every_kind_of_input_here,
    test_a_bad_input_gets_a_specific_helpful_message,
) = matrix_tests({"intrinsics", "predict"}, 21)
