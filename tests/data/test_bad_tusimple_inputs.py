"""TuSimple label files made bad.

The machinery and the shared inputs are in ``support/bad_inputs.py``."""

from __future__ import annotations

from hybriddepth.data.lanes import LanePatchDataset
from hybriddepth.data.tusimple import TuSimpleDataset, read_tusimple_labels
from hybriddepth.errors import DataError
from support.bad_inputs import (
    case,
    label_line,
    labels,
    matrix_tests,
    png_bytes,
    write,
)


def label_case(id: str, line: str, message: str) -> None:
    case(f"tusimple/{id}", DataError, rf"{{tmp}}/labels\.json:2: {message}")(
        lambda tmp, env: read_tusimple_labels(labels(tmp, label_line(), line))
    )


label_case(
    "missing-lanes",
    label_line(lanes=None),
    r"missing key 'lanes'; every line needs raw_file, h_samples, lanes",
)

label_case(
    "lane-of-wrong-length",
    label_line(lanes=[[5.0, 6.0], [7.0]]),
    r"lane 1 has 1 x values but h_samples has 2; give one x per row \(-2 where the lane is absent\)",
)

label_case(
    "invalid-json",
    '{"raw_file": "clips/a/20.jpg",',
    r"not valid JSON \(.* at column \d+\); each line must be one JSON object",
)

label_case("not-an-object", "[1, 2]", r"expected a JSON object, got list")

label_case(
    "non-integer-row",
    label_line(h_samples=[10, 20.5]),
    r"h_samples\[1\] is 20\.5; expected an integer image row",
)

label_case(
    "non-finite-x",
    label_line().replace("6.0", "NaN"),
    r"lane 0, x\[1\] is nan; expected a finite number \(-2 where absent\)",
)

label_case("lanes-not-a-list", label_line(lanes=3), r"lanes must be a JSON list, got int")

label_case("empty-raw-file", label_line(raw_file=""), r"raw_file must be a non-empty path string")

label_case(
    "depths-per-lane",
    label_line(depths=[]),
    r"depths has 0 lanes but lanes has 1; give one depth list per lane",
)


@case(
    "tusimple/missing-file",
    DataError,
    r"{tmp}/label_data_0313\.json: label file not found; check the path or the dataset root",
)
def _(tmp, env):
    TuSimpleDataset(tmp, "label_data_0313.json", 64, 192)


@case(
    "tusimple/not-utf8",
    DataError,
    r"{tmp}/labels\.json: cannot read label file .*expected UTF-8 JSON lines",
)
def _(tmp, env):
    read_tusimple_labels(write(tmp / "labels.json", b"\xff\xfe{}"))


@case(
    "tusimple/no-usable-lane",
    DataError,
    r"{tmp}: none of the 1 labelled images .* has a lane with 7 visible rows; check the label files",
)
def _(tmp, env):
    write(tmp / "clips" / "a" / "20.jpg", png_bytes())
    LanePatchDataset(tmp, labels(tmp, label_line()), 64, 192)


# Points outside the 32x24 image the label names: past the right edge, below the bottom, above the
# top, and a label of a larger image (TuSimple's 1280x720 on a resized copy).
for name, change, where in (
    ("x-past-the-right-edge", {"lanes": [[5.0, 32.0]]}, "x=32, y=20"),
    ("row-below-the-image", {"h_samples": [10, 24]}, "x=6, y=24"),
    ("negative-row", {"h_samples": [-1, 10]}, "x=5, y=-1"),
    ("labels-of-a-larger-image", {"h_samples": [160, 710], "lanes": [[600.0, 1100.0]]}, "x=600"),
):

    @case(
        f"tusimple/point-outside/{name}",
        DataError,
        r"{tmp}/labels\.json:1: lane 0 has \d of 2 points outside its 32x24 image "
        rf"{{tmp}}/clips/a/20\.jpg \(the first at {where}",
        r"labels are in pixels of the image they name",
    )
    def _(tmp, env, change=change):
        write(tmp / "clips" / "a" / "20.jpg", png_bytes())
        TuSimpleDataset(tmp, labels(tmp, label_line(**change)), 64, 192)


# the module's part of the matrix: its categories and how many cases they hold
(
    test_the_matrix_covers_every_kind_of_input_here,
    test_a_bad_input_gets_a_specific_helpful_message,
) = matrix_tests({"tusimple"}, 16)
