"""The export bundle, written and read here: ``hybrid-depth export`` and what loads its output.

A bundle directory holds ``model.safetensors`` (the weights, with their network card, so the file
alone loads too), ``config.json`` (``{"format", "card", "files"[, "onnx"]}``: the card is the
network file's, see ``NetworkCard``) and, with ``onnx=True``, ``model.onnx``: [0, 1] RGB
(B, 3, H, W) at the training size -> ``disparity`` (B, 1, H, W), batch size dynamic. A
Hybrid-depth net is exported in its inference form: the learned prompt embeddings are folded into
ALIGN as a constant 1x1 convolution, so neither file holds the text encoder.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from torch import nn

from hybriddepth.checkpoint import FORMAT, NetworkCard, save_network, stamped
from hybriddepth.errors import CheckpointError, ConfigError
from hybriddepth.files import out_folder, write_folder

BUNDLE_CONFIG, BUNDLE_WEIGHTS, BUNDLE_ONNX = "config.json", "model.safetensors", "model.onnx"
BUNDLE_FILES = (BUNDLE_CONFIG, BUNDLE_WEIGHTS, BUNDLE_ONNX)
ONNX_OPSET = 18


class _Disparity(nn.Module):
    """The scale-0 disparity of a depth net: the single output an exported graph has."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images)[0]


def export_bundle(
    checkpoint: str | os.PathLike, out: str | os.PathLike, onnx: bool = False
) -> dict[str, Any]:
    """Writes the bundle of ``checkpoint`` (a depth-net file, run directory or bundle) into
    ``out``, a new or empty folder or an earlier bundle, which is replaced whole; returns its
    config."""
    from hybriddepth.inference.loading import load_model

    out = Path(out)
    _check_bundle_out(out)
    model = load_model(checkpoint)
    net, card = model.net, model.card
    if card.multi_frame:
        raise ConfigError(
            f"{checkpoint}: {card.name} is a multi-frame (ManyDepth) net, which needs its "
            "run's pose net at inference; bundles hold single-frame nets. Use the run directory "
            "with DepthPredictor or hybrid-depth predict, or export the run's teacher_net"
            ".safetensors"
        )
    if hasattr(net, "for_inference"):
        net, card = net.for_inference().eval(), dataclasses.replace(card, folded=True)
    card = stamped(card)
    config: dict[str, Any] = {
        "format": FORMAT,
        "card": card.to_dict(),
        "files": {"weights": BUNDLE_WEIGHTS},
    }
    if onnx:
        config["files"]["onnx"] = BUNDLE_ONNX
        config["onnx"] = {"input": "images", "output": "disparity", "opset": ONNX_OPSET}

    def write(folder: Path) -> None:
        save_network(folder / BUNDLE_WEIGHTS, net, card)  # the card inside: the file alone loads
        if onnx:
            export_onnx(net, card.height, card.width, folder / BUNDLE_ONNX)
        (folder / BUNDLE_CONFIG).write_text(json.dumps(config, indent=2) + "\n")

    write_folder(out, write)
    return config


def _check_bundle_out(out: Path) -> None:
    """``out`` may be new, empty or an earlier bundle (a hybrid-depth bundle config and only a
    bundle's files): anything else would be deleted when the new bundle takes its place."""
    out_folder(out)
    others = (
        sorted(p.name for p in out.iterdir() if p.name not in BUNDLE_FILES) if out.exists() else []
    )
    if others:
        raise ConfigError(
            f"--out {out}: holds files that are not a bundle's ({', '.join(others[:5])}); an export "
            "replaces its folder whole: give a new folder or an earlier bundle's"
        )
    config = out / BUNDLE_CONFIG
    if config.exists():
        try:
            found = json.loads(config.read_text(encoding="utf-8")).get("format")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
            found = None
        if found != FORMAT:
            raise ConfigError(
                f"--out {out}: its {BUNDLE_CONFIG} is not a hybrid-depth bundle's; an export "
                "replaces its folder whole: give a new folder or an earlier bundle's"
            )


def export_onnx(net: nn.Module, height: int, width: int, path: str | os.PathLike) -> None:
    """``net``'s scale-0 disparity as an ONNX graph for (height, width), batch dynamic (through
    ``torch.export``; the example has batch 2, since an example of batch 1 would fix it)."""
    example = torch.rand(2, 3, height, width)
    torch.onnx.export(
        _Disparity(net).eval(),
        (example,),
        str(path),
        input_names=["images"],
        output_names=["disparity"],
        dynamic_shapes={"images": {0: torch.export.Dim("batch")}},
        opset_version=ONNX_OPSET,
        dynamo=True,
        external_data=False,  # one file (the weights stay far below ONNX's 2 GB limit)
        verbose=False,
    )


def read_bundle(directory: Path) -> tuple[nn.Module, NetworkCard]:
    """The depth net of a bundle directory and its card, validated."""
    config_path, weights = directory / BUNDLE_CONFIG, directory / BUNDLE_WEIGHTS
    try:
        config = json.loads(config_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(
            f"{config_path}: unreadable bundle config ({err}); export again"
        ) from err
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        found = config.get("format") if isinstance(config, dict) else type(config).__name__
        raise CheckpointError(
            f"{config_path}: not a hybrid-depth bundle config (format {found!r}, expected "
            f"{FORMAT!r}); export one with hybrid-depth export"
        )
    card = NetworkCard.from_dict(config.get("card"), str(config_path))
    if card.kind != "depth" or card.multi_frame:
        what = f"a {card.kind} net" if card.kind != "depth" else f"the multi-frame {card.name}"
        raise CheckpointError(
            f"{config_path}: a bundle of {what}; bundles hold single-frame depth nets"
        )
    if not weights.is_file():
        raise CheckpointError(f"{weights}: missing from the bundle; export it again")
    return card.build(load_file(str(weights)), str(weights)), card
