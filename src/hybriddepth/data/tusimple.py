"""TuSimple lane labels: reading, validating and writing the label files (no torch here; the
dataset of images with their lanes, for stage-1 patch ranking, is ``tusimple_dataset``'s
``TuSimpleDataset``, importable from this module too).

A TuSimple label file is JSON lines. Each line is one object with ``raw_file`` (the image path
relative to the dataset root), ``h_samples`` (image rows y) and ``lanes`` (per lane, one x per
row, negative where the lane is absent; TuSimple writes -2). An optional ``depths`` key, in the
layout of ``lanes``, gives each lane point's camera depth in metres (the procedural world writes
it; real TuSimple has none). Other keys, such as ``run_time``, are ignored.

Lane coordinates follow the pixel-centre convention: pixel (i, j) covers [j, j+1) x [i, i+1) and
its centre is (j + 0.5, i + 0.5) in continuous terms, written (j, i) in pixel coordinates. Resizing
by a factor s maps x to (x + 0.5) * s - 0.5, which is the geometry of PIL's ``resize`` (and of
``torch.nn.functional.interpolate`` with ``align_corners=False``), so a lane point stays on the
same image content after resizing.
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hybriddepth.errors import DataError

REQUIRED_KEYS = ("raw_file", "h_samples", "lanes")


@dataclass(frozen=True)
class TuSimpleLabel:
    """One line of a TuSimple label file.

    Attributes:
        raw_file: image path relative to the dataset root, e.g. ``"clips/0313-1/6040/20.jpg"``.
        h_samples: image rows y at which each lane gives an x, length R.
        lanes: per lane, R x values; a negative x means the lane is absent at that row.
        source: the label file this line came from (for messages).
        line: the 1-based line number in ``source``.
        depths: per lane, R depths in metres (the layout of ``lanes``), or None when unknown.
    """

    raw_file: str
    h_samples: tuple[int, ...]
    lanes: tuple[tuple[float, ...], ...]
    source: str
    line: int
    depths: tuple[tuple[float, ...], ...] | None = None

    @property
    def where(self) -> str:
        """``"file:line"`` of this label, the prefix of every message about it."""
        return f"{self.source}:{self.line}"

    def lane_points(self, i: int) -> np.ndarray:
        """Returns the visible points of lane ``i``, top to bottom.

        Returns:
            float32 (n, 2) array of (x, y) in original image pixels, ordered by increasing y
            (farthest first); rows where the lane is absent (negative x) are left out.
        """
        xs = np.asarray(self.lanes[i], dtype=np.float32)
        ys = np.asarray(self.h_samples, dtype=np.float32)
        points = np.stack([xs, ys], axis=1)[xs >= 0]
        return points[np.argsort(points[:, 1], kind="stable")]

    def lane_depths(self, i: int) -> np.ndarray | None:
        """The depths (n,) in metres of ``lane_points(i)``, in the same order; None when unknown."""
        if self.depths is None:
            return None
        xs = np.asarray(self.lanes[i], dtype=np.float32)
        ys = np.asarray(self.h_samples, dtype=np.float32)[xs >= 0]
        depths = np.asarray(self.depths[i], dtype=np.float32)[xs >= 0]
        return depths[np.argsort(ys, kind="stable")]


def read_tusimple_labels(path: str | Path) -> list[TuSimpleLabel]:
    """Reads a TuSimple JSON-lines label file; blank lines are skipped.

    Raises:
        DataError: the file is missing or unreadable, or a line is not valid JSON, lacks a key, or
            holds a malformed value; the message names the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: label file not found; check the path or the dataset root")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(
            f"{path}: cannot read label file ({err}); expected UTF-8 JSON lines"
        ) from err
    labels = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            labels.append(
                _label_from_object(_decode_line(line, path, line_number), path, line_number)
            )
    return labels


def write_tusimple_labels(path: str | Path, labels: Iterable[Mapping[str, Any]]) -> None:
    """Writes labels as TuSimple JSON lines, one compact object per line.

    Each label is a mapping with ``raw_file``, ``h_samples`` and ``lanes`` (lists or numpy arrays;
    -2 where a lane is absent); extra keys are written as given. Every label is checked as
    ``read_tusimple_labels`` would check it before anything is written, so a written file always
    reads back. Parent folders are created.

    Raises:
        DataError: a label is malformed; the message names ``path`` and the line it would take.
    """
    path = Path(path)
    lines = []
    for line_number, label in enumerate(labels, start=1):
        obj = json.loads(json.dumps(dict(label), default=_numpy_to_json))
        _label_from_object(obj, path, line_number)
        lines.append(json.dumps(obj, separators=(",", ":")) + "\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(lines), encoding="utf-8")


def _decode_line(line: str, path: Path, line_number: int) -> Any:
    try:
        return json.loads(line)
    except json.JSONDecodeError as err:
        raise DataError(
            f"{path}:{line_number}: not valid JSON ({err.msg} at column {err.colno}); "
            "each line must be one JSON object"
        ) from err


def _label_from_object(obj: Any, path: Path, line_number: int) -> TuSimpleLabel:
    where = f"{path}:{line_number}"
    if not isinstance(obj, dict):
        raise DataError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    for key in REQUIRED_KEYS:
        if key not in obj:
            raise DataError(
                f"{where}: missing key '{key}'; every line needs {', '.join(REQUIRED_KEYS)}"
            )
    raw_file, h_samples, lanes = (obj[key] for key in REQUIRED_KEYS)
    if not isinstance(raw_file, str) or not raw_file:
        raise DataError(f"{where}: raw_file must be a non-empty path string, got {raw_file!r}")
    rows = _rows(h_samples, f"{where}: h_samples")
    lanes = tuple(
        _lane(lane, len(rows), f"{where}: lane {i}")
        for i, lane in enumerate(_list(lanes, f"{where}: lanes"))
    )
    depths = None
    if "depths" in obj:
        depths = tuple(
            _lane(lane, len(rows), f"{where}: depths of lane {i}")
            for i, lane in enumerate(_list(obj["depths"], f"{where}: depths"))
        )
        if len(depths) != len(lanes):
            raise DataError(
                f"{where}: depths has {len(depths)} lanes but lanes has {len(lanes)}; "
                "give one depth list per lane"
            )
    return TuSimpleLabel(raw_file, rows, lanes, str(path), line_number, depths)


def _rows(value: Any, where: str) -> tuple[int, ...]:
    return tuple(_integer(y, f"{where}[{j}]") for j, y in enumerate(_list(value, where)))


def _lane(value: Any, num_rows: int, where: str) -> tuple[float, ...]:
    xs = _list(value, where)
    if len(xs) != num_rows:
        raise DataError(
            f"{where} has {len(xs)} x values but h_samples has {num_rows}; "
            "give one x per row (-2 where the lane is absent)"
        )
    return tuple(_number(x, f"{where}, x[{j}]") for j, x in enumerate(xs))


def _list(value: Any, where: str) -> list:
    if not isinstance(value, list):
        raise DataError(f"{where} must be a JSON list, got {type(value).__name__}")
    return value


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise DataError(f"{where} is {value!r}; expected a finite number (-2 where absent)")
    return float(value)


def _integer(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise DataError(f"{where} is {value!r}; expected an integer image row")
    return int(value)


def _numpy_to_json(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def __getattr__(name: str):
    if name in ("TuSimpleDataset", "collate_lanes"):  # they need torch, the labels do not
        from hybriddepth.data import tusimple_dataset

        return getattr(tusimple_dataset, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
