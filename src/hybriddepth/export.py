"""``hybrid-depth export``: a self-contained inference bundle of a trained depth net.

A bundle directory holds ``model.safetensors`` (the weights), ``config.json`` (the registry name
and options, input size, depth range and scale: what ``DepthPredictor`` needs) and, with
``onnx=True``, ``model.onnx``: [0, 1] RGB (B, 3, H, W) at the training size -> ``disparity``
(B, 1, H, W), batch size dynamic. A Hybrid-depth net is exported in its inference form: the
learned prompt embeddings are folded into ALIGN as a constant 1x1 convolution, so neither file
holds the text encoder.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from hybriddepth.checkpoint import atomic_write, encode_metadata
from hybriddepth.errors import ConfigError
from hybriddepth.models import is_multi_frame
from hybriddepth.predict import BUNDLE_CONFIG, BUNDLE_ONNX, BUNDLE_WEIGHTS, load_depth_model

ONNX_OPSET = 18


class _Disparity(torch.nn.Module):
    """The scale-0 disparity of a depth net: the single output an exported graph has."""

    def __init__(self, net: torch.nn.Module):
        super().__init__()
        self.net = net

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images)[0]


def export_bundle(
    checkpoint: str | os.PathLike, out: str | os.PathLike, onnx: bool = False
) -> dict[str, Any]:
    """Writes the bundle of ``checkpoint`` (a depth-net file, run directory or bundle) into
    ``out``; returns its config."""
    net, meta = load_depth_model(checkpoint)
    if is_multi_frame(meta["name"]):
        raise ConfigError(
            f"{checkpoint}: {meta['name']} is a multi-frame (ManyDepth) net, which needs its "
            "run's pose net at inference; bundles hold single-frame nets. Use the run directory "
            "with DepthPredictor or hybrid-depth predict, or export the run's teacher_net"
            ".safetensors"
        )
    if hasattr(net, "for_inference"):
        net, meta = net.for_inference().eval(), {**meta, "folded": True}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in net.state_dict().items()}
    config = {**meta, "files": {"weights": BUNDLE_WEIGHTS}}
    metadata = encode_metadata(meta)  # the weights file alone loads too
    atomic_write(out / BUNDLE_WEIGHTS, lambda tmp: save_file(state, tmp, metadata=metadata))
    if onnx:
        atomic_write(out / BUNDLE_ONNX, lambda tmp: export_onnx(net, meta, tmp))
        config["files"]["onnx"] = BUNDLE_ONNX
        config["onnx"] = {"input": "images", "output": "disparity", "opset": ONNX_OPSET}
    text = json.dumps(config, indent=2) + "\n"
    atomic_write(out / BUNDLE_CONFIG, lambda tmp: Path(tmp).write_text(text))
    return config


def export_onnx(net: torch.nn.Module, meta: dict[str, Any], path: str | os.PathLike) -> None:
    """``net``'s scale-0 disparity as an ONNX graph at the training size, batch dynamic (through
    ``torch.export``; the example has batch 2, since an example of batch 1 would fix it)."""
    example = torch.rand(2, 3, int(meta["height"]), int(meta["width"]))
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
