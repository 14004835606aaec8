"""What predictions are made of: images of every kind, folders, patterns, videos, intrinsics."""

from __future__ import annotations

import glob
import json
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from PIL import Image

from hybriddepth.data.io import read_rgb, to_rgb
from hybriddepth.errors import DataError

ImageLike = Image.Image | np.ndarray | torch.Tensor | str | os.PathLike
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


def to_tensor(image: ImageLike) -> torch.Tensor:
    """One image as float32 (3, H, W) in [0, 1]: PIL, numpy (H, W[, 3|4]) uint8 or float in
    [0, 1], a (3, H, W) tensor (uint8 or float), or a path."""
    if isinstance(image, (str, os.PathLike)):
        image = read_rgb(image)
    if isinstance(image, Image.Image):
        image = np.asarray(to_rgb(image))
    if isinstance(image, np.ndarray):
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=-1)
        if image.ndim != 3 or image.shape[-1] not in (3, 4):
            raise DataError(
                f"a numpy image must be (H, W), (H, W, 3) or (H, W, 4), got {image.shape}"
            )
        tensor = torch.from_numpy(np.array(image[..., :3])).permute(2, 0, 1)  # a writable copy
    elif isinstance(image, torch.Tensor):
        tensor = image.detach().cpu()
        if tensor.ndim != 3 or tensor.shape[0] != 3:
            raise DataError(f"a tensor image must be (3, H, W), got {tuple(tensor.shape)}")
    else:
        raise DataError(f"cannot read an image from a {type(image).__name__}")
    if tensor.dtype == torch.uint8:
        return tensor.float() / 255.0
    if not tensor.is_floating_point():
        raise DataError(
            f"{tensor.dtype} images are not supported: give uint8 (0-255) or float in [0, 1]"
        )
    tensor = tensor.float()
    if not torch.isfinite(tensor).all():
        raise DataError("the image holds NaN or infinite values")
    if tensor.numel() and (tensor.min() < 0 or tensor.max() > 1):
        raise DataError(
            f"float images must be in [0, 1], got values in [{tensor.min():.3g}, {tensor.max():.3g}]"
        )
    return tensor


class InputImage(NamedTuple):
    name: str  # the output files' stem
    image: Image.Image | None  # None: unreadable
    problem: str | None  # why it is unreadable
    sequence: str  # the video, or the folder of a still image: consecutive items of one sequence


@dataclass(frozen=True)
class Inputs:
    """What ``specs`` name, resolved before anything is read: the image and video files in order,
    and the specs that name nothing (with the problem). Iterating reads them."""

    items: list[InputImage | Path]  # a file to read, or an input already known to fail

    def count(self) -> int | None:
        """The images these inputs give: one per still, the frame count of each video (None
        when a video does not say it)."""
        total = 0
        for item in self.items:
            if isinstance(item, Path) and item.suffix.lower() in VIDEO_SUFFIXES:
                frames = _video_frames(item)
                if not frames:
                    return None
                total += frames
            else:
                total += 1
        return total

    def __iter__(self) -> Iterator[InputImage]:
        for item in self.items:
            if isinstance(item, InputImage):
                yield item
            else:
                yield from _read_file(item)


def resolve_inputs(specs: Sequence[str]) -> Inputs:
    """The files behind ``specs``: files, folders (their images and videos, sorted), glob
    patterns and video files; a spec that names nothing readable is kept as a failed input."""
    items: list[InputImage | Path] = []
    for spec in specs:
        # a pattern, unless a file of that very name exists ("frame[1].jpg")
        matches = (
            sorted(glob.glob(spec)) if glob.has_magic(spec) and not Path(spec).exists() else [spec]
        )
        if not matches:
            items.append(InputImage(spec, None, "no file matches this pattern", spec))
        for match in matches:
            path = Path(match)
            if path.is_dir():
                files = sorted(
                    p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES + VIDEO_SUFFIXES
                )
                if not files:
                    items.append(
                        InputImage(str(path), None, "folder without images or videos", str(path))
                    )
                items.extend(files)
            elif not path.exists():
                items.append(InputImage(str(path), None, "not found", str(path.parent)))
            else:
                items.append(path)
    return Inputs(items)


def iter_inputs(specs: Sequence[str]) -> Iterator[InputImage]:
    """An ``InputImage`` for every image behind ``specs`` (``resolve_inputs``), video files one
    item per frame (``<stem>_<frame>``). An input that cannot be read comes with ``image=None``
    and the problem, and the rest go on."""
    return iter(resolve_inputs(specs))


def _video_frames(path: Path) -> int:
    """The frame count a video's header states (0 when it states none, or cannot be opened)."""
    import av

    try:
        with av.open(str(path)) as container:
            streams = container.streams.video
            return int(streams[0].frames) if streams else 0
    except av.error.FFmpegError:
        return 0


def _read_file(path: Path) -> Iterator[InputImage]:
    if path.suffix.lower() in VIDEO_SUFFIXES:
        yield from _read_video(path)
        return
    try:
        yield InputImage(path.stem, read_rgb(path), None, str(path.parent))
    except DataError as err:
        yield InputImage(str(path), None, str(err), str(path.parent))


def _read_video(path: Path) -> Iterator[InputImage]:
    import av

    try:
        container = av.open(str(path))
    except av.error.FFmpegError as err:
        yield InputImage(str(path), None, f"cannot open the video ({err})", str(path))
        return
    with container:
        if not container.streams.video:
            yield InputImage(str(path), None, "the file has no video stream", str(path))
            return
        try:
            for index, frame in enumerate(container.decode(video=0)):
                yield InputImage(f"{path.stem}_{index:06d}", frame.to_image(), None, str(path))
        except av.error.FFmpegError as err:
            yield InputImage(str(path), None, f"the video breaks off ({err})", str(path))


def read_intrinsics(path: str | os.PathLike) -> dict[str, float | bool]:
    """Camera intrinsics from JSON: a 3x3 matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, or
    ``{"K": matrix}``, or ``{"fx": .., "fy": .., "cx": .., "cy": ..}``; in pixels of the input
    image, or normalised by its width and height (KITTI's convention, e.g. fx 0.58, cx 0.5).
    Normalised is assumed when ``"normalized": true`` or when cx and cy are both at most 1.

    Returns:
        ``{"fx", "fy", "cx", "cy", "normalized"}``.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"{path}: cannot read intrinsics JSON ({err})") from err
    flagged = data.get("normalized") if isinstance(data, dict) else None
    if flagged is not None and not isinstance(flagged, bool):
        raise DataError(
            f'{path}: "normalized" is {flagged!r}; give true or false (JSON booleans), or leave '
            "it out to decide by cx and cy"
        )
    matrix = data.get("K") if isinstance(data, dict) else data
    try:
        if matrix is not None:
            K = np.asarray(matrix, dtype=np.float64)
            if K.shape != (3, 3):
                raise ValueError(f"K has shape {K.shape}, not 3x3")
            fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        else:
            fx, fy, cx, cy = (float(data[k]) for k in ("fx", "fy", "cx", "cy"))
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(
            f'{path}: intrinsics must be a 3x3 matrix, {{"K": matrix}} or '
            f'{{"fx", "fy", "cx", "cy"}} ({err})'
        ) from err
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise DataError(f"{path}: intrinsics must be finite numbers, got {fx}, {fy}, {cx}, {cy}")
    if min(fx, fy) <= 0:
        raise DataError(f"{path}: focal lengths must be positive, got fx={fx}, fy={fy}")
    normalized = flagged if flagged is not None else bool(cx <= 1 and cy <= 1)
    return {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "normalized": normalized}
