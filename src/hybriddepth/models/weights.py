"""Weights files of published towers, trunks and checkpoints: reading them without running
pickled code, and comparing them with the model they are meant for before loading them.

Plain ``.pth`` files (a state dict of tensors plus a few ints and bools, as Monodepth2 saves)
load with ``torch.load(weights_only=True)``. A Lightning ``.ckpt`` also pickles objects
``weights_only`` refuses (an omegaconf ``DictConfig``; from torch <= 2.3 a scheduler's bound
method), and a TorchScript archive (OpenAI's ``RN50.pt``) pickles its module objects: their
tensors are read from the zip archive by an unpickler that rebuilds tensors from the archive's
storages and turns every other object into an inert placeholder, so no pickled callable runs.
"""

from __future__ import annotations

import math
import os
import pickle
import re
import zipfile
from collections import OrderedDict
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import safetensors.torch
import torch
from torch import nn

from hybriddepth.errors import CheckpointError, ConfigError


def state_mismatch(
    expected: Mapping[str, tuple[int, ...]],
    found: Mapping[str, tuple[int, ...]],
    allow_unexpected: bool = False,
    any_shape: Collection[str] = (),
) -> str | None:
    """Why tensors of shapes ``found`` would not fill a model of shapes ``expected`` (key ->
    shape), or None when they fit. ``any_shape`` keys may differ in shape (e.g. a first
    convolution a loader adapts); ``allow_unexpected`` tolerates extra keys (e.g. a classifier)."""
    missing = [k for k in expected if k not in found]
    unexpected = [] if allow_unexpected else [k for k in found if k not in expected]
    misshaped = [
        k
        for k in expected
        if k in found and k not in any_shape and tuple(found[k]) != tuple(expected[k])
    ]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys: {listing(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys: {listing(unexpected)}")
    if misshaped:
        shown = [
            f"{k!r} {tuple(found[k])} in the file, {tuple(expected[k])} in the model"
            for k in misshaped[:MAX_LISTED]
        ]
        problems.append(f"{len(misshaped)} mis-shaped keys: {listing(misshaped, shown)}")
    return "; ".join(problems) or None


MAX_LISTED = 5  # keys named per kind of problem


def listing(keys: list[str], shown: list[str] | None = None) -> str:
    shown = shown or [repr(k) for k in keys[:MAX_LISTED]]
    more = f" (and {len(keys) - len(shown)} more)" if len(keys) > len(shown) else ""
    return ", ".join(shown) + more


def shapes(state: Mapping) -> dict[str, tuple[int, ...]]:
    """Key -> shape of a state dict's tensors."""
    return {k: tuple(v.shape) for k, v in state.items() if hasattr(v, "shape")}


WeightsPath = str | os.PathLike[str]

_WEIGHTS_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin")


def is_weights_path(weights: WeightsPath) -> bool:
    """Whether a weights value names a file rather than a library tag."""
    if isinstance(weights, os.PathLike):
        return True
    return weights.endswith(_WEIGHTS_SUFFIXES) or "/" in weights or os.sep in weights


def read_state_dict(path: Path, hint: str) -> dict[str, torch.Tensor]:
    """A flat {name: tensor} dict from a safetensors file, a plain torch state dict or a
    TorchScript archive, read without running pickled code."""
    if not path.is_file():
        raise ConfigError(f"weights file {path} does not exist; {hint}")
    try:
        if path.suffix == ".safetensors":
            try:
                state = safetensors.torch.load_file(str(path))
            except Exception as err:  # safetensors' errors come in several types
                raise CheckpointError(f"{path}: {type(err).__name__}: {err}") from err
        elif is_torchscript(path):
            state = torchscript_state_dict(path)
        else:
            state = _torch_load(path)
    except CheckpointError as err:
        reason = str(err).removeprefix(f"{path}: ")
        raise ConfigError(
            f"cannot read weights file {path} ({reason}): it must be a safetensors file, a plain "
            f"torch state dict or a TorchScript archive, read without running pickled code; {hint}"
        ) from err
    if not isinstance(state, Mapping) or not all(
        isinstance(value, torch.Tensor) for value in state.values()
    ):
        raise ConfigError(f"weights file {path} does not hold a flat state dict of tensors; {hint}")
    return dict(state)


def check_finite(state: Mapping[str, torch.Tensor], source: str, advice: str) -> None:
    """Stops when a floating-point tensor of ``state`` holds NaN or infinity (such weights predict
    NaN everywhere), naming ``source``, the first tensors at fault and ``advice``."""
    bad = [
        name for name, value in state.items() if value.is_floating_point() and not _finite(value)
    ]
    if bad:
        shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise CheckpointError(
            f"{source}: {len(bad)} of {len(state)} tensors hold NaN or infinite values "
            f"({shown}); {advice}"
        )


def _finite(value: torch.Tensor) -> bool:
    """Whether every element of ``value`` is finite. NaN and infinity survive addition, so a
    finite sum decides in one pass without an element-wise mask (on one CPU core 0.73-0.82 s ->
    0.045 s for ``hybrid_rn50_vitb14``'s 184M weights); only a sum that overflowed is checked
    element by element."""
    return bool(torch.isfinite(value.sum())) or bool(torch.isfinite(value).all())


def load_weights_file(model: nn.Module, path: Path, hint: str, convert=None) -> None:
    """Strict load of a weights file (``convert``: a published layout's state to the model's),
    refused with the first key that does not fit."""
    state = read_state_dict(path, hint)
    if convert is not None:
        state = convert(state)
    problem = state_mismatch(shapes(model.state_dict()), shapes(state))
    if problem:
        raise ConfigError(
            f"weights file {path} does not fit {type(model).__name__} ({problem}): "
            f"it holds another architecture; {hint}"
        )
    check_finite(state, str(path), hint)
    model.load_state_dict(state, strict=True)


_HINT = "download it again (a .pth written by torch.save, or a Lightning .ckpt)"


def _torch_load(path: Path) -> Any:
    """``torch.load(weights_only=True)``; a refusal stops with the path and, for an object
    ``weights_only`` will not build, what it is."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:  # weights_only met an object it will not build
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(err))
        core = f"it pickles {found.group(1)}" if found else str(err).splitlines()[0]
        raise CheckpointError(f"{path}: {core}, which needs code to load") from err
    except Exception as err:  # zip and torch errors come in many types
        raise CheckpointError(f"{path}: {type(err).__name__}: {err}") from err


def read_torch_file(path: Path) -> dict[str, Any]:
    """A ``torch.save``'d dict of tensors and plain values, loaded with ``weights_only=True``."""
    if not path.is_file():
        raise CheckpointError(f"{path}: not found")
    try:
        data = _torch_load(path)
    except CheckpointError as err:
        raise CheckpointError(
            f"{path}: cannot be read as a plain state dict ({str(err).removeprefix(f'{path}: ')}); "
            f"nothing in it was run; {_HINT}"
        ) from err
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: holds a {type(data).__name__}, not a dict of tensors")
    return dict(data)


class _Inert:
    """What any pickled object other than a tensor becomes: nothing of it is called or imported;
    the state pickled with it is kept (a TorchScript module's attributes, say) and nothing else."""

    def __init__(self, *args, **kwargs):
        self.state = None

    def __setstate__(self, state):
        self.state = state

    def __call__(self, *args, **kwargs):
        return _Inert()


_DTYPES = {
    name: getattr(torch, dtype)
    for name, dtype in {
        "FloatStorage": "float32",
        "DoubleStorage": "float64",
        "HalfStorage": "float16",
        "BFloat16Storage": "bfloat16",
        "LongStorage": "int64",
        "IntStorage": "int32",
        "ShortStorage": "int16",
        "CharStorage": "int8",
        "ByteStorage": "uint8",
        "BoolStorage": "bool",
    }.items()
}


def _rebuild_tensor(storage, offset, size, stride, *_):
    """The tensor a pickle describes, only if it lies inside its storage and holds no more
    elements than the storage (no stride-0 blow-up of a few bytes into terabytes)."""
    size, stride = tuple(size), tuple(stride)
    ok = (
        isinstance(storage, torch.Tensor)
        and storage.ndim == 1
        and all(isinstance(v, int) and v >= 0 for v in (offset, *size, *stride))
        and len(size) == len(stride)
    )
    if ok:
        count = math.prod(size)
        last = offset + sum((n - 1) * st for n, st in zip(size, stride, strict=True))
        ok = count <= storage.numel() and (count == 0 or last < storage.numel())
    if not ok:
        raise pickle.UnpicklingError(f"a tensor of size {size} outside its storage")
    return torch.as_strided(storage, size, stride, offset)


class _TensorUnpickler(pickle.Unpickler):
    """Resolves only the names that rebuild tensors (to functions of this module), OrderedDict and
    the storage types; anything else is an inert placeholder."""

    def __init__(self, file, archive: zipfile.ZipFile, prefix: str):
        super().__init__(file)
        self.archive, self.prefix, self.storages = archive, prefix, {}

    def find_class(self, module: str, name: str):
        if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_tensor"):
            return _rebuild_tensor
        if module == "torch._utils" and name in (
            "_rebuild_parameter",
            "_rebuild_parameter_with_state",
        ):
            return lambda data, *_: data
        if module == "collections" and name == "OrderedDict":
            return OrderedDict
        if module == "torch" and name in _DTYPES:
            return _DTYPES[name]
        return _Inert

    def persistent_load(self, saved):
        kind, storage_type, key, _location, numel = saved[:5]
        if kind != "storage":
            raise pickle.UnpicklingError(f"unknown persistent id {kind!r}")
        if key not in self.storages:
            if not isinstance(storage_type, torch.dtype):
                raise pickle.UnpicklingError(f"storage {key!r} of an unsupported type")
            dtype = storage_type
            raw = self.archive.read(f"{self.prefix}/data/{key}")
            flat = (
                torch.frombuffer(bytearray(raw), dtype=dtype)
                if raw
                else torch.empty(0, dtype=dtype)
            )
            self.storages[key] = flat[:numel] if numel else flat
        return self.storages[key]


def _read_archive(path: Path) -> Any:
    """The object a zip-format ``torch.save`` or TorchScript archive pickles, tensors rebuilt,
    every other object an ``_Inert`` holding its pickled state."""
    if not path.is_file():
        raise CheckpointError(f"{path}: not found")
    try:
        with zipfile.ZipFile(path) as archive:
            pickles = [n for n in archive.namelist() if n.endswith("/data.pkl")]
            if len(pickles) != 1:
                raise pickle.UnpicklingError("not a torch zip archive (no single data.pkl)")
            prefix = pickles[0][: -len("/data.pkl")]
            with archive.open(pickles[0]) as file:
                return _TensorUnpickler(file, archive, prefix).load()
    except Exception as err:  # a damaged or crafted archive fails in many ways, all refused
        raise CheckpointError(
            f"{path}: cannot be read as a torch archive ({type(err).__name__}: {err})"
        ) from err


def is_torchscript(path: Path) -> bool:
    """Whether ``path`` is a TorchScript archive (``torch.jit.save``: its code beside the data)."""
    try:
        with zipfile.ZipFile(path) as archive:
            return any("/code/" in n for n in archive.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def torchscript_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """The parameters and buffers of a TorchScript archive (OpenAI's ``RN50.pt``), named as its
    module's ``state_dict`` would name them, read from the archive: nothing of its code runs."""

    seen: set[int] = set()

    def walk(obj: Any, prefix: str) -> dict[str, torch.Tensor]:
        found = {}
        if isinstance(obj, _Inert) and isinstance(obj.state, dict) and id(obj) not in seen:
            seen.add(id(obj))  # a crafted archive may nest an object in itself
            for name, value in obj.state.items():
                if isinstance(value, torch.Tensor):
                    found[f"{prefix}{name}"] = value
                elif isinstance(value, _Inert):
                    found.update(walk(value, f"{prefix}{name}."))
        return found

    state = walk(_read_archive(path), "")
    if not state:
        raise CheckpointError(f"{path}: a TorchScript archive without parameters")
    return state


def archive_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """The ``state_dict`` of a Lightning (or any zip-format ``torch.save``) checkpoint, read from
    the archive without running pickled code."""
    data = _read_archive(path)
    state = data.get("state_dict") if isinstance(data, dict) else None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: no state_dict of tensors in the checkpoint")
    return dict(state)
