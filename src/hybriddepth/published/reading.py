"""Reading published weight files without running pickled code.

Monodepth2-style ``.pth`` files (a state dict of tensors plus a few ints and bools) load with
``torch.load(weights_only=True)``. A Lightning ``.ckpt`` also pickles objects ``weights_only``
refuses (an omegaconf ``DictConfig`` of hyperparameters; from torch <= 2.3 a scheduler's bound
method): its tensors are read from the zip archive by an unpickler that rebuilds tensors from the
archive's storages and turns every other object into an inert placeholder, so no pickled
callable ever runs.
"""

from __future__ import annotations

import pickle
import re
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch

from hybriddepth.errors import CheckpointError

_HINT = "download it again (a .pth written by torch.save, or a Lightning .ckpt)"


def read_torch_file(path: Path) -> dict[str, Any]:
    """A ``torch.save``'d dict of tensors and plain values, loaded with ``weights_only=True``."""
    if not path.is_file():
        raise CheckpointError(f"{path}: not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:  # weights_only met an object it will not build
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(err))
        what = f"it pickles {found.group(1)}" if found else str(err).splitlines()[0]
        raise CheckpointError(
            f"{path}: cannot be read as a plain state dict ({what}); a file that needs code to "
            f"load is refused, nothing in it was run; {_HINT}"
        ) from err
    except Exception as err:  # zip and torch errors come in many types
        raise CheckpointError(
            f"{path}: cannot be read as a plain state dict ({type(err).__name__}: {err}); {_HINT}"
        ) from err
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: holds a {type(data).__name__}, not a dict of tensors")
    return dict(data)


class _Inert:
    """What any pickled object other than a tensor becomes: nothing is called, nothing kept."""

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        pass

    def __call__(self, *args, **kwargs):
        return _Inert()

    def __getattr__(self, name):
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
    return torch.as_strided(storage, tuple(size), tuple(stride), offset)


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
            dtype = storage_type if isinstance(storage_type, torch.dtype) else storage_type.dtype
            raw = self.archive.read(f"{self.prefix}/data/{key}")
            flat = (
                torch.frombuffer(bytearray(raw), dtype=dtype)
                if raw
                else torch.empty(0, dtype=dtype)
            )
            self.storages[key] = flat[:numel] if numel else flat
        return self.storages[key]


def read_archive_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """The ``state_dict`` of a Lightning (or any zip-format ``torch.save``) checkpoint, read from
    the archive without running pickled code."""
    if not path.is_file():
        raise CheckpointError(f"{path}: not found")
    try:
        with zipfile.ZipFile(path) as archive:
            pickles = [n for n in archive.namelist() if n.endswith("/data.pkl")]
            if len(pickles) != 1:
                raise CheckpointError(f"{path}: not a torch zip archive (no single data.pkl)")
            prefix = pickles[0][: -len("/data.pkl")]
            with archive.open(pickles[0]) as file:
                data = _TensorUnpickler(file, archive, prefix).load()
    except (zipfile.BadZipFile, pickle.UnpicklingError, EOFError, KeyError, ValueError) as err:
        raise CheckpointError(
            f"{path}: cannot be read as a checkpoint archive ({type(err).__name__}: {err}); {_HINT}"
        ) from err
    state = data.get("state_dict") if isinstance(data, dict) else None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: no state_dict of tensors in the checkpoint")
    return dict(state)
