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


# the module's part of the matrix: its categories and how many cases they hold
(
    test_the_matrix_covers_every_kind_of_input_here,
    test_a_bad_input_gets_a_specific_helpful_message,
) = matrix_tests({"tusimple"}, 12)
