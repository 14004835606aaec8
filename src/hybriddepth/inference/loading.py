"""One loader for every form a trained depth net comes in: ``load_model(source) -> LoadedModel``.

``source`` is a training run directory, a depth-net file (``depth_net.safetensors``), an export
bundle directory (``hybrid-depth export``); anything else (a stage-1 file, a Lightning
checkpoint, an ONNX graph, a pose net, an empty folder) stops with a ``CheckpointError`` saying
what it is and what to give instead. A multi-frame (ManyDepth) net comes with the pose net of its
run, found beside its file; ``teacher=True`` loads a multi-frame run's single-frame teacher. A
Mono-ViFI net comes with its run's interpolator (``vfi_net.safetensors``), which its multi-frame
depth needs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from hybriddepth.checkpoint import (
    DEPTH_FILE,
    POSE_FILE,
    STAGE1_FILE,
    TEACHER_FILE,
    VFI_FILE,
    NetworkCard,
    load_network,
    read_card,
    resolve_network_file,
)
from hybriddepth.errors import CheckpointError, ConfigError
from hybriddepth.geometry import PinholeCamera, post_process_disparity
from hybriddepth.inference.bundle import BUNDLE_CONFIG, read_bundle
from hybriddepth.models import uses_neighbour_frames
from hybriddepth.models.matching import infer_with_lookups, lookup_frame_ids

NEIGHBOUR_MODES = ("neighbours", "single_frame")  # a Mono-ViFI net's: fused, or its own path


@dataclass
class LoadedModel:
    """A depth net ready to run, with what it needs: a multi-frame net's pose net, a Mono-ViFI
    net's interpolator, and its card."""

    net: nn.Module
    card: NetworkCard
    source: Path  # the depth file, or the bundle directory
    pose_net: nn.Module | None = None  # multi-frame (ManyDepth) nets only
    vfi_net: nn.Module | None = None  # neighbour-frame (Mono-ViFI) nets only

    @property
    def multi_frame(self) -> bool:
        return self.pose_net is not None

    @property
    def neighbour_frames(self) -> bool:
        return self.vfi_net is not None

    @property
    def lookups(self) -> tuple[int, ...]:
        """The other frames it reads: a ManyDepth net's previous ones -1, ..., -n, a Mono-ViFI
        net's -1 and +1 (a single-frame net: none)."""
        if self.neighbour_frames:
            return (-1, 1)
        return lookup_frame_ids(self.card.matching_frames or 1) if self.multi_frame else ()

    def to(self, device: torch.device) -> LoadedModel:
        """Moved to ``device``, in eval mode."""
        self.net = self.net.to(device).eval()
        for name in ("pose_net", "vfi_net"):
            if getattr(self, name) is not None:
                setattr(self, name, getattr(self, name).to(device).eval())
        return self

    def disparity_with_neighbours(
        self, images: Tensor, neighbours: Tensor, present: Tensor | None, mode: str = "neighbours"
    ) -> Tensor:
        """A Mono-ViFI net's scale-0 disparity (B, 1, H, W): ``mode`` "neighbours" fuses frames
        -1 and +1 (``neighbours`` (B, 2, 3, H, W)) by the interpolator's flows; a frame missing
        either (``present`` (B, 2) False) takes itself as both, as Mono-ViFI's evaluation.
        "single_frame": the net's single-frame path."""
        if mode == "single_frame":
            return self.net(images)[0]
        before, after = neighbours[:, 0], neighbours[:, 1]
        if present is not None:
            alone = ~present.all(dim=1)
            before = torch.where(alone[:, None, None, None], images, before)
            after = torch.where(alone[:, None, None, None], images, after)
        flows = self.vfi_net.flows(before, after)
        levels = tuple(self.net.encode(x) for x in (before, images, after))
        return self.net.fused(levels, (flows.flow0, flows.flow1), flows.mask, images.shape[-2:])[0]

    def disparity(
        self,
        images: Tensor,
        lookups: Tensor | None = None,
        camera: PinholeCamera | None = None,
        present: Tensor | None = None,
        mode: str = "previous",
        post_process: bool = False,
    ) -> Tensor:
        """The scale-0 sigmoid disparity (B, 1, H, W) of (B, 3, H, W) images at the net's size.

        A multi-frame net also takes its ``lookups`` (B, L, 3, H, W), frames -1, ..., -L, with
        the ``camera`` of its matching grid (pixels of it), ``present`` (B, L) (False: the
        frame does not exist and is skipped) and the matching ``mode`` (``infer_with_lookups``).
        ``post_process`` averages with the prediction of the mirrored image (single-frame nets).
        """
        if post_process and self.multi_frame:
            raise ConfigError(
                "post-processing (the flipped prediction) is not defined for a multi-frame net"
            )
        if not self.multi_frame:
            disp = self.net(images)[0]
        else:
            disp = infer_with_lookups(
                self.net, self.pose_net, images, lookups, camera, present, mode
            )[0]
        if post_process:
            disp = post_process_disparity(disp, self.net(images.flip(-1))[0].flip(-1))
        return disp


def load_model(source: str | os.PathLike, teacher: bool = False) -> LoadedModel:
    """The depth net of a run directory, a depth-net file or an export bundle (see the module)."""
    path = _depth_file(Path(source))
    if path.is_dir():  # an export bundle
        if teacher:
            raise CheckpointError(
                f"{path}: an export bundle holds no teacher; pass a run directory"
            )
        net, card = read_bundle(path)
        return LoadedModel(net, card, path)
    card = read_card(path, trained=True)
    if card.kind != "depth":
        raise CheckpointError(
            f"{path}: holds a {card.kind} net ({card.name}), not a depth net; pass the "
            f"{DEPTH_FILE} beside it"
        )
    if teacher:
        if not card.multi_frame:  # an option that does not fit the file
            raise ConfigError(
                f"{path}: {card.name} is a single-frame net; the teacher mode is for multi-frame "
                "(ManyDepth) runs"
            )
        path = _beside(path, TEACHER_FILE, "its run's single-frame teacher")
        net, card = load_network(path, "depth")
        return LoadedModel(net, card, path)
    net, card = load_network(path, "depth")
    if uses_neighbour_frames(card.name):
        vfi_net, _ = load_network(_beside(path, VFI_FILE, "its run's interpolator"), "vfi")
        return LoadedModel(net, card, path, vfi_net=vfi_net)
    if not card.multi_frame:
        return LoadedModel(net, card, path)
    pose_net, _ = load_network(_beside(path, POSE_FILE, "its run's pose net"), "pose")
    return LoadedModel(net, card, path, pose_net)


def _depth_file(path: Path) -> Path:
    """The depth file a source names (a bundle: its directory), or why it names none."""
    if path.is_dir():
        if (path / DEPTH_FILE).is_file():  # a run directory, whatever else it holds
            return path / DEPTH_FILE
        if (path / BUNDLE_CONFIG).is_file():
            return path
        if (path / STAGE1_FILE).is_file():
            return path / STAGE1_FILE  # refused with what to do, once its card is read
        raise CheckpointError(
            f"{path}: neither an export bundle ({BUNDLE_CONFIG}) nor a training run "
            f"({DEPTH_FILE}); pass one of those, or a depth-net .safetensors file"
        )
    return resolve_network_file(path, "depth")


def _beside(depth_file: Path, name: str, what: str) -> Path:
    path = depth_file.parent / name
    if not path.is_file():
        raise CheckpointError(
            f"{path} not found: a multi-frame net runs with {what} beside its depth file; pass "
            "the run directory"
        )
    return path
