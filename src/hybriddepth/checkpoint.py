"""Our own weight files: safetensors with the architecture in the metadata, written atomically.

A network file holds the state dict plus ``{"format", "kind", "name", "kwargs", ...}`` metadata,
enough to rebuild the exact architecture by name. Nothing is ever unpickled: Lightning training
checkpoints are resumed with ``weights_only=True``.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file
from torch import nn

from hybriddepth.errors import ConfigError, DataError
from hybriddepth.models import create_depth_net, create_pose_net, without_weights
from hybriddepth.models.weights import shapes, state_mismatch

FORMAT = "hybriddepth/1"
STAGE1_FORMAT = "hybriddepth-stage1/1"
DEPTH_FILE, POSE_FILE = "depth_net.safetensors", "pose_net.safetensors"
TEACHER_FILE = "teacher_net.safetensors"  # a multi-frame run's single-frame teacher
STAGE1_FILE = "stage1.safetensors"  # beside it, stage1.json says what it holds


def parse_device(device: str | None) -> torch.device:
    """``--device``'s value (cpu, cuda, cuda:1, mps ...) as a torch device; None: CUDA if present."""
    try:
        return torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    except RuntimeError as err:
        raise ConfigError(
            f"--device {device!r}: not a device ({err}); try cpu, cuda or cuda:0"
        ) from err


def atomic_write(path: Path, write) -> None:
    """Calls ``write(temporary_path)`` then renames it onto ``path``: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(handle)
    try:
        write(temporary)
        os.chmod(temporary, 0o644)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def save_network(
    path: str | Path, net: nn.Module, kind: str, name: str, kwargs: dict[str, Any], **extra: Any
) -> Path:
    """Writes ``net``'s weights and how to rebuild it (``kind`` "depth" or "pose", registry ``name``,
    builder ``kwargs``; ``extra`` e.g. the training resolution and depth range)."""
    path = Path(path)
    metadata = encode_metadata(
        {"format": FORMAT, "kind": kind, "name": name, "kwargs": kwargs, **extra}
    )
    state = {k: v.detach().contiguous().cpu() for k, v in net.state_dict().items()}
    atomic_write(path, lambda tmp: save_file(state, tmp, metadata=metadata))
    return path


_PLAIN_KEYS = ("format", "kind", "name")  # stored as themselves; every other value as JSON


def encode_metadata(meta: dict[str, Any]) -> dict[str, str]:
    """A network's metadata as safetensors stores it (string values), for ``read_metadata``."""
    return {k: (v if k in _PLAIN_KEYS else json.dumps(v)) for k, v in meta.items()}


def _raw_metadata(path: Path) -> dict[str, str]:
    """A safetensors file's metadata as stored; a file that is not safetensors stops here."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as err:
        raise DataError(f"{path}: not a safetensors file ({err})") from err


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata of a network file, JSON values decoded."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: weights file not found")
    raw = _raw_metadata(path)
    if raw.get("format") == STAGE1_FORMAT:
        raise DataError(
            f"{path}: a stage-1 (coarse) checkpoint, which holds the towers but no depth decoder; "
            "train the fine stage from it (hybrid-depth train ... model.init_from=...) and use "
            f"that run's {DEPTH_FILE}"
        )
    if raw.get("format") != FORMAT:
        raise DataError(
            f"{path}: not a hybrid-depth network file (metadata format {raw.get('format')!r}, expected {FORMAT!r}); "
            "export one with hybrid-depth train (it writes depth_net.safetensors into the run directory)"
        )
    missing = [k for k in ("kind", "name", "kwargs") if k not in raw]
    if missing:
        raise DataError(
            f"{path}: incomplete hybrid-depth metadata, missing {missing}; re-export the network"
        )
    try:
        return {k: (v if k in _PLAIN_KEYS else json.loads(v)) for k, v in raw.items()}
    except json.JSONDecodeError as err:
        raise DataError(
            f"{path}: corrupt hybrid-depth metadata ({err}); re-export the network"
        ) from err


def _load_state(
    net: nn.Module, state: dict[str, torch.Tensor], source: str, description: str
) -> None:
    problem = state_mismatch(shapes(net.state_dict()), shapes(state))
    if problem:
        raise DataError(f"{source}: its weights do not fit {description}: {problem}")
    net.load_state_dict(state)


def load_network(path: str | Path, kind: str = "depth") -> tuple[nn.Module, dict[str, Any]]:
    """Rebuilds the network stored in ``path`` and loads its weights; returns ``(net, metadata)``."""
    path = Path(path)
    meta = read_metadata(path)
    if meta["kind"] != kind:
        raise DataError(f"{path}: holds a {meta['kind']} net, expected a {kind} net")
    return build_network(meta, load_file(str(path)), str(path)), meta


def load_network_into(net: nn.Module, path: str | Path, kind: str, name: str) -> dict[str, Any]:
    """Loads the weights of network file ``path`` into ``net``, built as the registry's ``name``;
    a file of another kind, net or shape stops with both named. Returns the file's metadata."""
    path = Path(path)
    meta = read_metadata(path)
    if meta["kind"] != kind or meta["name"] != name:
        raise DataError(
            f"{path}: holds the {meta['kind']} net {meta['name']!r}, not the {kind} net {name!r} "
            "it should start; configure that net (with its options) or give a file of this one"
        )
    _load_state(net, load_file(str(path)), str(path), f"this {name}")
    return meta


def build_network(meta: dict[str, Any], state: dict[str, torch.Tensor], source: str) -> nn.Module:
    """The net that ``meta`` describes (registry name and options; ``"folded": true`` for the
    inference form of a Hybrid-depth net) with ``state`` loaded, in eval mode. Options that would
    fetch published weights are switched off: the weights are the file's."""
    create = create_depth_net if meta["kind"] == "depth" else create_pose_net
    net = create(meta["name"], **without_weights(meta["kwargs"]))
    if meta.get("folded"):
        net = net.for_inference()
    _load_state(net, state, source, f"a {meta['name']} {meta['kwargs']}")
    return net.eval()


def resolve_network_file(checkpoint: str | Path, kind: str = "depth") -> Path:
    """A network file from a path that is one, or a run directory holding one."""
    checkpoint = Path(checkpoint)
    if checkpoint.is_dir():
        candidate = checkpoint / (DEPTH_FILE if kind == "depth" else POSE_FILE)
        if not candidate.is_file():
            raise DataError(
                f"{checkpoint}: run directory without {candidate.name}; has training finished?"
            )
        return candidate
    if checkpoint.suffix == ".ckpt":
        raise ConfigError(
            f"{checkpoint}: a Lightning training checkpoint; pass the run directory or its "
            f"{DEPTH_FILE} (exported from the checkpoint at every epoch end)"
        )
    return checkpoint


def save_stage1(path: str | Path, modules: dict[str, nn.Module], contents: dict[str, Any]) -> Path:
    """Writes a stage-1 checkpoint: each module's tensors under ``"<group>."`` (the groups of
    ``HybridDepthNet.stage1_modules``), with ``contents`` (what was trained, how, its metrics)
    in the metadata and in a ``.json`` beside the file."""
    path = Path(path)
    state = {
        f"{group}.{key}": value.detach().contiguous().cpu()
        for group, module in modules.items()
        for key, value in module.state_dict().items()
    }
    contents = {**contents, "groups": {g: len(m.state_dict()) for g, m in modules.items()}}
    metadata = {"format": STAGE1_FORMAT, "contents": json.dumps(contents)}
    atomic_write(path, lambda tmp: save_file(state, tmp, metadata=metadata))
    text = json.dumps(contents, indent=2) + "\n"
    atomic_write(path.with_suffix(".json"), lambda tmp: Path(tmp).write_text(text))
    return path


def load_stage1(net: nn.Module, path: str | Path, key: str = "model.init_from") -> dict[str, Any]:
    """Loads a stage-1 checkpoint into a Hybrid-depth net's encoder and text tower; returns its
    contents. Every tensor must fit: a mismatch stops with the keys at fault, before anything is
    loaded. ``key`` is the config key that named the file, for the messages."""
    path = Path(path)
    if path.is_dir():
        path = path / STAGE1_FILE
    if not path.is_file():
        raise DataError(
            f"{path}: stage-1 checkpoint not found; run hybrid-depth coarse first (it writes "
            f"{STAGE1_FILE} into its run directory), or set {key}=null to train "
            "without the coarse stage (the 'w/o co' row)"
        )
    raw = _raw_metadata(path)
    if raw.get("format") != STAGE1_FORMAT:
        raise DataError(
            f"{path}: not a stage-1 checkpoint (metadata format {raw.get('format')!r}, expected "
            f"{STAGE1_FORMAT!r}); {key} takes the {STAGE1_FILE} of a coarse run"
        )
    contents = json.loads(raw.get("contents", "{}"))
    state = load_file(str(path))
    if not hasattr(net, "stage1_modules"):
        raise ConfigError(
            f"{key}={path}: {type(net).__name__} has no Hybrid-depth encoder to load "
            "a stage-1 checkpoint into; use a hybrid_* depth net"
        )
    modules = net.stage1_modules()
    by_group: dict[str, dict[str, torch.Tensor]] = {}
    for key, value in state.items():
        group, _, name = key.partition(".")
        by_group.setdefault(group, {})[name] = value
    problems = []
    for group in sorted(set(modules) | set(by_group)):
        expected = shapes(modules[group].state_dict()) if group in modules else {}
        problem = state_mismatch(expected, shapes(by_group.get(group, {})))
        if problem:
            problems.append(f"{group}: {problem}")
    if problems:
        built = f"{contents.get('depth_net')} {contents.get('depth_args')}"
        raise DataError(
            f"{path}: the stage-1 checkpoint (built for {built}) does not fit this "
            f"{type(net).__name__}: " + "; ".join(problems) + ". Give the fine stage the "
            "model.depth_net and depth_args the coarse stage used."
        )
    for group, module in modules.items():
        module.load_state_dict(by_group[group])
    return contents
