"""``DepthPredictor``: depth from images of any size, with any of our depth files.

A predictor runs a ``LoadedModel``: a training run's ``depth_net.safetensors`` (or the run
directory), or an export bundle (``hybrid-depth export``). Inputs of any size are resized to the
model's training size and the prediction is mapped back to the input's size.

What comes out, per image (``DepthResult``):

- ``disparity``: the network's sigmoid disparity in (0, 1), at the input's size;
- ``depth``: ``1 / (1/max + (1/min - 1/max) * disparity)`` with the training's depth range
  (0.1 and 100), times 5.4 for stereo-trained models (Monodepth2's fixed 0.1 baseline against
  KITTI's 0.54 m), whose depth is then metric (``scale == "metric"``). Monocular models give
  depth up to an unknown scale (``scale == "relative"``): multiply by a known distance's ratio,
  or by the median ratio to ground truth as the Eigen protocol does.

A multi-frame (ManyDepth) run also matches each image's previous frame (``infer(previous=...)``),
with the poses of the run's pose net and the camera's intrinsics (KITTI's by default). Without a
previous frame it predicts from the current frame alone, as at the start of a sequence. A
Mono-ViFI run fuses each image with the frames before and after it (``infer(neighbours=...)``)
through its run's interpolator; an image missing either takes itself as both, as Mono-ViFI's
evaluation does.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from hybriddepth.checkpoint import parse_device
from hybriddepth.constants import STEREO_SCALE_FACTOR
from hybriddepth.data.kitti import DEFAULT_INTRINSICS, pixel_intrinsics
from hybriddepth.errors import ConfigError, check_choice
from hybriddepth.geometry import PinholeCamera, disp_to_depth
from hybriddepth.inference.inputs import ImageLike, to_tensor
from hybriddepth.inference.loading import LoadedModel, load_model
from hybriddepth.models.matching import MATCHING_SCALE

PRECISIONS = ("fp32", "bf16", "fp16")
_AUTOCAST = {"bf16": torch.bfloat16, "fp16": torch.float16}  # fp32: no autocast


@dataclass
class DepthResult:
    """One image's prediction, at the input's size (see the module for the units)."""

    disparity: np.ndarray  # (H, W) float32 sigmoid disparity in (0, 1)
    depth: np.ndarray  # (H, W) float32, metres when scale == "metric"
    scale: str  # "metric" | "relative"
    input_size: tuple[int, int]  # (H, W)


class DepthPredictor:
    """A depth net ready for inference on images of any size.

    Build with ``from_checkpoint`` (or from a ``LoadedModel``); ``infer`` takes one image (PIL, numpy HxWx3 uint8 or float
    in [0, 1], a (3, H, W) tensor, a path) or a list of them, or a (B, 3, H, W) tensor. A
    multi-frame net comes with its run's pose net (``model.pose_net``).
    """

    def __init__(
        self,
        model: LoadedModel,
        device: str | None = None,
        precision: str = "fp32",
        compile: bool = False,
    ):
        self.device = parse_device(device)
        check_choice("precision", precision, PRECISIONS)
        if precision == "fp16" and self.device.type == "cpu":
            raise ConfigError("precision fp16 runs on a GPU; on the CPU give bf16 (or fp32)")
        self.precision = precision
        if hasattr(model.net, "for_inference"):  # Hybrid-depth: prompts folded, text tower let go
            model.net = model.net.for_inference()
        self.model = model.to(self.device)
        if compile:  # the same net, traced and fused by torch.compile on its first batch
            self.model.net = torch.compile(self.model.net)
        self.card = card = model.card
        self.multi_frame = model.multi_frame
        self.neighbour_frames = model.neighbour_frames
        self.num_lookups = len(model.lookups) if self.multi_frame else 0
        self.name, self.height, self.width = card.name, card.height, card.width
        self.min_depth, self.max_depth, self.scale = card.min_depth, card.max_depth, card.scale
        self.depth_factor = STEREO_SCALE_FACTOR if self.scale == "metric" else 1.0

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike,
        device: str | None = None,
        precision: str = "fp32",
        compile: bool = False,
    ) -> DepthPredictor:
        """From a depth-net file, a training run directory or an export bundle directory (a
        multi-frame net: its run directory, or its file with the run's pose net beside it).
        ``precision``: fp32, or bf16 / fp16 autocast (fp16 on a GPU only); ``compile``: run the
        net through ``torch.compile``."""
        return cls(load_model(path), device, precision, compile)

    @property
    def net(self) -> torch.nn.Module:
        """The depth net (a Hybrid-depth net in its inference form)."""
        return self.model.net

    @property
    def pose_net(self) -> torch.nn.Module | None:
        """A multi-frame net's pose net (None for a single-frame net)."""
        return self.model.pose_net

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
        neighbours: Sequence[tuple[ImageLike | None, ImageLike | None] | None] | None = None,
    ) -> DepthResult | list[DepthResult]:
        """Depth of one image (a ``DepthResult``) or of several (a list), ``batch_size`` at a
        time; ``post_process`` averages with the prediction of the mirrored image.

        Multi-frame nets only: ``previous`` is the frame before the image (for several images,
        one per image, None where there is none), and ``intrinsics`` the camera's (as
        ``read_intrinsics`` returns them; KITTI's normalised ones by default). A net that
        matches n > 1 frames takes, per image, a list of up to n previous frames, latest first
        (fewer at a sequence's start: the missing ones are skipped, as in evaluation).

        Mono-ViFI nets only: ``neighbours`` is, per image, the pair (frame before, frame after)
        (for one image, a list of one pair); None, or None in a pair, where a frame is missing.
        """
        if batch_size < 1:
            raise ConfigError(f"batch_size {batch_size}: give 1 or more")
        single = not isinstance(images, (list, tuple)) and not (
            isinstance(images, torch.Tensor) and images.ndim == 4
        )
        batch = [images] if single else list(images)
        before = self._previous_frames(previous, len(batch), single)
        pairs = self._neighbour_pairs(neighbours, len(batch))
        if (self.multi_frame or self.neighbour_frames) and post_process:
            raise ConfigError(
                "post-processing (the flipped prediction) is not defined for a multi-frame net"
            )
        results = []
        for start in range(0, len(batch), batch_size):
            tensors = [to_tensor(image) for image in batch[start : start + batch_size]]
            window = (pairs if self.neighbour_frames else before)[start : start + batch_size]
            lookups = [[None if f is None else to_tensor(f) for f in frames] for frames in window]
            results.extend(self._infer_tensors(tensors, post_process, lookups, intrinsics))
        return results[0] if single else results

    def _neighbour_pairs(self, neighbours, count: int) -> list[list]:
        """``neighbours`` as one [before, after] per image (None where missing)."""
        if neighbours is None:
            return [[None, None] for _ in range(count)]
        if not self.neighbour_frames:
            raise ConfigError(f"{self.name} is not a Mono-ViFI net: it takes no neighbour frames")
        pairs = list(neighbours)
        if len(pairs) != count:
            raise ConfigError(f"give one (before, after) pair per image: {len(pairs)} for {count}")
        out = []
        for pair in pairs:
            pair = (None, None) if pair is None else tuple(pair)
            if len(pair) != 2:
                raise ConfigError(f"a neighbour pair is (before, after), got {len(pair)} frames")
            out.append(list(pair))
        return out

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

    def _matching_camera(
        self, intrinsics: dict[str, float | bool] | None, sizes: list[tuple[int, int]]
    ) -> PinholeCamera:
        """The camera of each image in pixels of the net's stride-4 grid."""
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
        return PinholeCamera.from_K(torch.from_numpy(np.stack(matrices))).to(
            self.device, torch.float32
        )

    @torch.inference_mode()
    def _infer_tensors(
        self,
        tensors: list[torch.Tensor],
        post_process: bool,
        lookups: list[list[torch.Tensor]] | None = None,
        intrinsics: dict[str, float | bool] | None = None,
    ) -> list[DepthResult]:
        dtype = _AUTOCAST.get(self.precision)
        with torch.autocast(self.device.type, dtype=dtype, enabled=dtype is not None):
            disp = self._disparity(tensors, post_process, lookups, intrinsics).float()
        results = []
        for t, d in zip(tensors, disp, strict=True):
            height, width = t.shape[-2:]
            d = F.interpolate(d[None], size=(height, width), mode="bilinear")[0, 0]
            depth = disp_to_depth(d, self.min_depth, self.max_depth)[1] * self.depth_factor
            results.append(
                DepthResult(
                    d.cpu().numpy(), depth.cpu().numpy(), self.scale, (int(height), int(width))
                )
            )
        return results

    def _disparity(
        self,
        tensors: list[torch.Tensor],
        post_process: bool,
        lookups: list[list[torch.Tensor]] | None,
        intrinsics: dict[str, float | bool] | None,
    ) -> torch.Tensor:
        """The net's scale-0 disparity (B, 1, h, w) of the batch at the net's size."""
        x = self._resize(tensors)
        if self.neighbour_frames:
            pairs = lookups or [[None, None] for _ in tensors]
            present = torch.tensor(
                [[f is not None for f in pair] for pair in pairs], device=self.device
            )
            frames = torch.stack(
                [
                    torch.cat([x[i : i + 1] if f is None else self._resize([f]) for f in pair])
                    for i, pair in enumerate(pairs)
                ]
            )
            disp = self.model.disparity_with_neighbours(x, frames, present)
        elif not self.multi_frame:
            disp = self.model.disparity(x, post_process=post_process)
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
            camera = self._matching_camera(intrinsics, sizes)
            disp = self.model.disparity(x, frames, camera, present)
        return disp
