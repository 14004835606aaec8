"""Depth from your own images: ``DepthPredictor``, and what ``hybrid-depth predict`` writes.

A predictor runs any of our depth files: a training run's ``depth_net.safetensors`` (or the run
directory), or an export bundle (``hybrid-depth export``). Inputs of any size are resized to the
model's training size and the prediction is mapped back to the input's size.

What comes out, per image (``DepthResult``):

- ``disparity``: the network's sigmoid disparity in (0, 1), at the input's size;
- ``depth``: ``1 / (1/max + (1/min - 1/max) * disparity)`` with the training's depth range
  (0.1 and 100), times 5.4 for stereo-trained models (Monodepth2's fixed 0.1 baseline against
  KITTI's 0.54 m), whose depth is then metric (``scale == "metric"``). Monocular models give
  depth up to an unknown scale (``scale == "relative"``): multiply by a known distance's ratio,
  or by the median ratio to ground truth as the Eigen protocol does.

Files written by ``predict`` (``--save``):

- ``<name>_depth.npy``: float32 (H, W) depth;
- ``<name>_depth.png``: uint16 (H, W), ``depth = value / 256`` (KITTI's encoding), 0 where
  the depth does not fit (above 255.99);
- ``<name>_color.png``: the colour-mapped disparity (near = bright);
- ``<name>.ply``: a coloured point cloud (binary PLY, x right, y down, z forward, in the depth's
  unit), from intrinsics given as JSON (see ``read_intrinsics``).

A multi-frame (ManyDepth) run also matches each image's previous frame (``infer(previous=...)``;
``predict`` takes the inputs of one folder or video as a sequence), with the poses of the run's
pose net and the camera's intrinsics (KITTI's by default). Without a previous frame it predicts
from the current frame alone, as at the start of a sequence.
"""

from __future__ import annotations

import glob
import json
import math
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from hybriddepth.checkpoint import (
    DEPTH_FILE,
    FORMAT,
    POSE_FILE,
    build_network,
    load_network,
    parse_device,
    read_metadata,
)
from hybriddepth.constants import MAX_DEPTH, MIN_DEPTH
from hybriddepth.data.io import read_rgb
from hybriddepth.data.kitti import DEFAULT_INTRINSICS, pixel_intrinsics
from hybriddepth.errors import ConfigError, DataError
from hybriddepth.eval.protocol import STEREO_SCALE_FACTOR, post_process_disparity
from hybriddepth.geometry import disp_to_depth
from hybriddepth.models import is_multi_frame
from hybriddepth.models.manydepth import MATCHING_SCALE, infer_with_lookups

ImageLike = Image.Image | np.ndarray | torch.Tensor | str | os.PathLike
BUNDLE_CONFIG, BUNDLE_WEIGHTS, BUNDLE_ONNX = "config.json", "model.safetensors", "model.onnx"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
SAVE_FORMATS = ("npy", "png16", "color", "ply")
PNG16_SCALE = 256.0  # KITTI's depth PNG encoding: depth = value / 256


@dataclass
class DepthResult:
    """One image's prediction, at the input's size (see the module for the units)."""

    disparity: np.ndarray  # (H, W) float32 sigmoid disparity in (0, 1)
    depth: np.ndarray  # (H, W) float32, metres when scale == "metric"
    scale: str  # "metric" | "relative"
    input_size: tuple[int, int]  # (H, W)


class DepthPredictor:
    """A depth net ready for inference on images of any size.

    Build with ``from_checkpoint``; ``infer`` takes one image (PIL, numpy HxWx3 uint8 or float
    in [0, 1], a (3, H, W) tensor, a path) or a list of them, or a (B, 3, H, W) tensor. A
    multi-frame net comes with its run's pose net (``pose_net``).
    """

    def __init__(
        self,
        net: torch.nn.Module,
        meta: dict[str, Any],
        device: str | None = None,
        pose_net: torch.nn.Module | None = None,
    ):
        self.device = parse_device(device)
        if hasattr(net, "for_inference"):  # Hybrid-depth: prompts folded, the text tower let go
            net = net.for_inference()
        self.net = net.to(self.device).eval()
        self.multi_frame = is_multi_frame(meta["name"])
        if self.multi_frame and pose_net is None:
            raise ConfigError(f"{meta['name']} is a multi-frame net: give its run's pose net")
        self.pose_net = None if pose_net is None else pose_net.to(self.device).eval()
        self.num_lookups = int(meta.get("matching_frames", 1)) if self.multi_frame else 0
        self.meta = meta
        self.name: str = meta["name"]
        self.height, self.width = int(meta["height"]), int(meta["width"])
        self.min_depth = float(meta.get("min_depth", MIN_DEPTH))
        self.max_depth = float(meta.get("max_depth", MAX_DEPTH))
        self.scale: str = meta["scale"]
        self.depth_factor = STEREO_SCALE_FACTOR if self.scale == "metric" else 1.0

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: str | None = None) -> DepthPredictor:
        """From a depth-net file, a training run directory or an export bundle directory (a
        multi-frame net: its run directory, or its file with the run's pose net beside it)."""
        net, meta = load_depth_model(path)
        pose_net = None
        if is_multi_frame(meta["name"]):
            pose_file = (Path(path) if Path(path).is_dir() else Path(path).parent) / POSE_FILE
            if not pose_file.is_file():
                raise DataError(
                    f"{pose_file} not found: {meta['name']} matches previous frames with the "
                    "poses of its run's pose net; pass the run directory"
                )
            pose_net, _ = load_network(pose_file, "pose")
        return cls(net, meta, device, pose_net)

    def __repr__(self) -> str:
        return (
            f"DepthPredictor({self.name}, {self.width}x{self.height}, {self.scale}, {self.device})"
        )

    def infer(
        self,
        images: ImageLike | Sequence[ImageLike],
        post_process: bool = False,
        batch_size: int = 8,
        previous: ImageLike | Sequence[ImageLike | None] | None = None,
        intrinsics: dict[str, float | bool] | None = None,
    ) -> DepthResult | list[DepthResult]:
        """Depth of one image (a ``DepthResult``) or of several (a list), ``batch_size`` at a
        time; ``post_process`` averages with the prediction of the mirrored image.

        Multi-frame nets only: ``previous`` is the frame before the image (for several images,
        one per image, None where there is none), and ``intrinsics`` the camera's (as
        ``read_intrinsics`` returns them; KITTI's normalised ones by default). A net that
        matches n > 1 frames takes, per image, a list of up to n previous frames, latest first
        (fewer at a sequence's start: the missing ones are skipped, as in evaluation).
        """
        if batch_size < 1:
            raise ConfigError(f"batch_size {batch_size}: give 1 or more")
        single = not isinstance(images, (list, tuple)) and not (
            isinstance(images, torch.Tensor) and images.ndim == 4
        )
        batch = [images] if single else list(images)
        before = self._previous_frames(previous, len(batch), single)
        if self.multi_frame and post_process:
            raise ConfigError(
                "post-processing (the flipped prediction) is not defined for a multi-frame net"
            )
        results = []
        for start in range(0, len(batch), batch_size):
            tensors = [to_tensor(image) for image in batch[start : start + batch_size]]
            lookups = [
                [to_tensor(frame) for frame in frames]
                for frames in before[start : start + batch_size]
            ]
            results.extend(self._infer_tensors(tensors, post_process, lookups, intrinsics))
        return results[0] if single else results

    def _previous_frames(self, previous, count: int, single: bool) -> list[list]:
        """``previous`` as one list of lookup frames per image (empty: none)."""
        if previous is None:
            return [[] for _ in range(count)]
        if not self.multi_frame:
            raise ConfigError(f"{self.name} is a single-frame net: it takes no previous frame")
        if not single and not isinstance(previous, (list, tuple)):
            raise ConfigError(
                "for several images, give previous as a list: one frame (or None) each"
            )
        per_image = [previous] if single else list(previous)
        if len(per_image) != count:
            raise ConfigError(f"give one previous frame per image: {len(per_image)} for {count}")
        out = []
        for frames in per_image:
            frames = [] if frames is None else frames
            frames = list(frames) if isinstance(frames, (list, tuple)) else [frames]
            if len(frames) > self.num_lookups:
                raise ConfigError(
                    f"{self.name} matches {self.num_lookups} previous frame(s) per image, "
                    f"got {len(frames)}"
                )
            out.append(frames)
        return out

    def _resize(self, tensors: list[torch.Tensor]) -> torch.Tensor:
        size = (self.height, self.width)
        return torch.stack(
            [
                F.interpolate(t[None], size=size, mode="bilinear", antialias=True)[0]
                if tuple(t.shape[-2:]) != size
                else t
                for t in tensors
            ]
        ).to(self.device)

    def _matching_intrinsics(
        self, intrinsics: dict[str, float | bool] | None, sizes: list[tuple[int, int]]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 4, 4) K and its inverse in pixels of the net's stride-4 grid, per image."""
        grid_w, grid_h = self.width // 2**MATCHING_SCALE, self.height // 2**MATCHING_SCALE
        matrices = []
        for height, width in sizes:
            normalised = DEFAULT_INTRINSICS
            if intrinsics is not None:
                fx, fy, cx, cy = (intrinsics[k] for k in ("fx", "fy", "cx", "cy"))
                if not intrinsics["normalized"]:
                    fx, cx, fy, cy = fx / width, cx / width, fy / height, cy / height
                normalised = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
            matrices.append(pixel_intrinsics(normalised, grid_w, grid_h))
        K = torch.from_numpy(np.stack(matrices))
        return K.float().to(self.device), torch.linalg.inv(K).float().to(self.device)

    @torch.inference_mode()
    def _infer_tensors(
        self,
        tensors: list[torch.Tensor],
        post_process: bool,
        lookups: list[list[torch.Tensor]] | None = None,
        intrinsics: dict[str, float | bool] | None = None,
    ) -> list[DepthResult]:
        x = self._resize(tensors)
        if not self.multi_frame:
            disp = self.net(x)[0]
        else:
            lookups = lookups or [[] for _ in tensors]
            n = self.num_lookups
            present = torch.tensor(
                [[i < len(frames) for i in range(n)] for frames in lookups], device=self.device
            )
            frame = x.shape[1:]  # absent lookups are black, as in evaluation
            frames = torch.stack(
                [
                    torch.cat(
                        [
                            self._resize(f) if f else x.new_zeros(0, *frame),
                            x.new_zeros(n - len(f), *frame),
                        ]
                    )
                    for f in lookups
                ]
            )
            sizes = [tuple(t.shape[-2:]) for t in tensors]
            K, inv_K = self._matching_intrinsics(intrinsics, sizes)
            disp = infer_with_lookups(self.net, self.pose_net, x, frames, K, inv_K, present)[0]
        if post_process:
            disp = post_process_disparity(disp, self.net(x.flip(-1))[0].flip(-1))
        results = []
        for t, d in zip(tensors, disp, strict=True):
            height, width = t.shape[-2:]
            d = F.interpolate(d[None].float(), size=(height, width), mode="bilinear")[0, 0]
            depth = disp_to_depth(d, self.min_depth, self.max_depth)[1] * self.depth_factor
            results.append(
                DepthResult(
                    d.cpu().numpy(), depth.cpu().numpy(), self.scale, (int(height), int(width))
                )
            )
        return results


def load_depth_model(path: str | os.PathLike) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The depth net and its metadata from a depth-net file, a run directory or an export
    bundle; any other file stops with what it is and what to give instead."""
    path = Path(path)
    if path.is_dir():
        if (path / BUNDLE_CONFIG).is_file():
            return _load_bundle(path)
        if (path / DEPTH_FILE).is_file():
            path = path / DEPTH_FILE
        else:
            raise DataError(
                f"{path}: neither an export bundle ({BUNDLE_CONFIG}) nor a training run "
                f"({DEPTH_FILE}); pass one of those, or a depth-net .safetensors file"
            )
    if not path.is_file():
        raise DataError(f"{path}: checkpoint not found")
    if path.suffix == ".ckpt":
        raise DataError(
            f"{path}: a Lightning training checkpoint (for resuming); pass the run directory or "
            f"its {DEPTH_FILE}"
        )
    if path.suffix == ".onnx":
        raise DataError(
            f"{path}: an ONNX graph; run it with onnxruntime, or pass its bundle directory here"
        )
    from safetensors.torch import load_file

    meta = _metadata(path)
    if meta["kind"] != "depth":
        raise DataError(
            f"{path}: holds a {meta['kind']} net ({meta['name']}), not a depth net; pass the "
            f"{DEPTH_FILE} beside it"
        )
    return build_network(meta, load_file(str(path)), str(path)), meta


def _metadata(path: Path) -> dict[str, Any]:
    """A depth file's metadata; files from before the scale was recorded are relative."""
    return {"scale": "relative", **read_metadata(path)}


def _load_bundle(directory: Path) -> tuple[torch.nn.Module, dict[str, Any]]:
    from safetensors.torch import load_file

    config_path, weights = directory / BUNDLE_CONFIG, directory / BUNDLE_WEIGHTS
    try:
        meta = json.loads(config_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DataError(f"{config_path}: unreadable bundle config ({err}); export again") from err
    if meta.get("format") != FORMAT or meta.get("kind") != "depth":
        raise DataError(
            f"{config_path}: not a hybrid-depth depth bundle (format {meta.get('format')!r}, "
            f"kind {meta.get('kind')!r}); export one with hybrid-depth export"
        )
    if not weights.is_file():
        raise DataError(f"{weights}: missing from the bundle; export it again")
    return build_network(meta, load_file(str(weights)), str(weights)), meta


def to_tensor(image: ImageLike) -> torch.Tensor:
    """One image as float32 (3, H, W) in [0, 1]: PIL, numpy (H, W[, 3|4]) uint8 or float in
    [0, 1], a (3, H, W) tensor (uint8 or float), or a path."""
    if isinstance(image, (str, os.PathLike)):
        image = read_rgb(image)
    if isinstance(image, Image.Image):
        image = np.asarray(image.convert("RGB"))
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


# --- hybrid-depth predict: inputs, outputs ---------------------------------------------------


class InputImage(NamedTuple):
    name: str  # the output files' stem
    image: Image.Image | None  # None: unreadable
    problem: str | None  # why it is unreadable
    sequence: str  # the video, or the folder of a still image: consecutive items of one sequence


def iter_inputs(specs: Sequence[str]) -> Iterator[InputImage]:
    """An ``InputImage`` for every image behind ``specs``: files, folders (their images and
    videos, sorted), glob patterns and video files (one item per frame, ``<stem>_<frame>``).
    An input that cannot be read comes with ``image=None`` and the problem, and the rest go on."""
    for spec in specs:
        # a pattern, unless a file of that very name exists ("frame[1].jpg")
        matches = (
            sorted(glob.glob(spec)) if glob.has_magic(spec) and not Path(spec).exists() else [spec]
        )
        if not matches:
            yield InputImage(spec, None, "no file matches this pattern", spec)
        for match in matches:
            path = Path(match)
            if path.is_dir():
                files = sorted(
                    p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES + VIDEO_SUFFIXES
                )
                if not files:
                    yield InputImage(str(path), None, "folder without images or videos", str(path))
                for file in files:
                    yield from _read_file(file)
            elif not path.exists():
                yield InputImage(str(path), None, "not found", str(path.parent))
            else:
                yield from _read_file(path)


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
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DataError(f"{path}: cannot read intrinsics JSON ({err})") from err
    flagged = data.get("normalized") if isinstance(data, dict) else None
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
    normalized = bool(flagged) if flagged is not None else (cx <= 1 and cy <= 1)
    return {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "normalized": normalized}


def backproject(depth: np.ndarray, intrinsics: dict[str, float | bool]) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) camera points: x = (u - cx) z / fx, y = (v - cy) z / fy, z,
    with (u, v) the pixel indices (normalised intrinsics are scaled by W and H first)."""
    height, width = depth.shape
    fx, fy, cx, cy = (intrinsics[k] for k in ("fx", "fy", "cx", "cy"))
    if intrinsics["normalized"]:
        fx, cx, fy, cy = fx * width, cx * width, fy * height, cy * height
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    z = depth.astype(np.float64)
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1).astype(np.float32)


_PLY_VERTEX = np.dtype([(a, "<f4") for a in "xyz"] + [(c, "u1") for c in ("red", "green", "blue")])


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> Path:
    """A binary little-endian PLY of (N, 3) float32 points with (N, 3) uint8 colours."""
    vertex = np.empty(len(points), dtype=_PLY_VERTEX)
    for i, a in enumerate("xyz"):
        vertex[a] = points[:, i]
    for i, c in enumerate(("red", "green", "blue")):
        vertex[c] = colors[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())
    return path


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads back ``write_ply``'s files: (N, 3) float32 points and (N, 3) uint8 colours."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    count = int(
        next(
            line for line in data[:end].decode().splitlines() if line.startswith("element vertex")
        ).split()[-1]
    )
    vertex = np.frombuffer(data[end:], dtype=_PLY_VERTEX, count=count)
    points = np.stack([vertex[a] for a in "xyz"], axis=-1)
    return points, np.stack([vertex[c] for c in ("red", "green", "blue")], axis=-1)


def save_result(
    out: Path,
    name: str,
    image: Image.Image,
    result: DepthResult,
    formats: Sequence[str],
    intrinsics: dict[str, float | bool] | None = None,
) -> list[Path]:
    """Writes the ``formats`` of one prediction into ``out``; returns the files."""
    from hybriddepth.data.io import write_uint16_png
    from hybriddepth.viz import colorize_disparity

    written = []
    if "npy" in formats:
        written.append(out / f"{name}_depth.npy")
        np.save(written[-1], result.depth.astype(np.float32))
    if "png16" in formats:
        encoded = np.round(result.depth * PNG16_SCALE)
        encoded = np.where(encoded <= np.iinfo(np.uint16).max, encoded, 0).astype(np.uint16)
        written.append(out / f"{name}_depth.png")
        write_uint16_png(written[-1], encoded)
    if "color" in formats:
        written.append(out / f"{name}_color.png")
        Image.fromarray(colorize_disparity(result.disparity)).save(written[-1])
    if "ply" in formats:
        if intrinsics is None:
            raise ConfigError("--save ply needs camera intrinsics: --intrinsics FILE.json")
        points = backproject(result.depth, intrinsics).reshape(-1, 3)
        colors = np.asarray(image.convert("RGB")).reshape(-1, 3)
        written.append(write_ply(out / f"{name}.ply", points, colors))
    return written


def predict_files(
    checkpoint: str | os.PathLike,
    inputs: Sequence[str],
    out: str | os.PathLike,
    formats: Sequence[str] = ("npy", "color"),
    batch_size: int = 8,
    intrinsics: str | os.PathLike | None = None,
    post_process: bool = False,
    device: str | None = None,
    progress: bool = True,
) -> tuple[list[Path], list[str]]:
    """``hybrid-depth predict``: writes ``formats`` for every input image or video frame into
    ``out``; returns the files written and the inputs that failed (each also warned about).

    A multi-frame net is given, for each image, the images before it in the same folder or video
    (none for the first, or after an unreadable one)."""
    from tqdm import tqdm

    unknown = sorted(set(formats) - set(SAVE_FORMATS))
    if unknown or not formats:
        raise ConfigError(f"--save {','.join(formats)}: choose among {','.join(SAVE_FORMATS)}")
    camera = read_intrinsics(intrinsics) if intrinsics else None
    if "ply" in formats and camera is None:
        raise ConfigError("--save ply needs camera intrinsics: --intrinsics FILE.json")
    predictor = DepthPredictor.from_checkpoint(checkpoint, device)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DataError(f"--out {out}: a file, not a folder; give a folder for the predictions")
    out.mkdir(parents=True, exist_ok=True)
    written, failed, used = [], [], set()

    def flush(pending: list[tuple[str, Image.Image, list | None]]) -> None:
        images = [image for _, image, _ in pending]
        previous = [frames for _, _, frames in pending] if predictor.multi_frame else None
        results = predictor.infer(images, post_process, batch_size, previous, camera)
        for (name, image, _), result in zip(pending, results, strict=True):
            written.extend(save_result(out, name, image, result, formats, camera))
        pending.clear()

    pending: list[tuple[str, Image.Image, list | None]] = []
    history: dict[str, list[Image.Image]] = {}  # per sequence, its latest frames, latest first
    for item in tqdm(iter_inputs(inputs), desc="predicting", unit="image", disable=not progress):
        if item.image is None:
            tqdm.write(f"warning: skipped {item.name}: {item.problem}", file=sys.stderr)
            failed.append(item.name)
            history.pop(item.sequence, None)
            continue
        unique, k = item.name, 1
        while unique in used:
            unique, k = f"{item.name}_{k}", k + 1
        used.add(unique)
        before = history.get(item.sequence, [])
        previous = before or None
        history[item.sequence] = [item.image, *before][: predictor.num_lookups]
        pending.append((unique, item.image, previous))
        if len(pending) == batch_size:
            flush(pending)
    if pending:
        flush(pending)
    return written, failed
