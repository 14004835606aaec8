"""Small, strict file readers shared by the data layers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from hybriddepth.errors import DataError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")


def read_rgb(path: str | Path) -> Image.Image:
    """Reads an image file fully and returns it as an RGB PIL image.

    Raises:
        DataError: the file is missing, or is corrupt or truncated (decoding is forced here, so a
            bad file fails at this call and names itself, not later inside a transform).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image file not found")
    try:
        with Image.open(path) as image:
            image.load()
            return image.convert("RGB")
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise DataError(
            f"{path}: cannot decode image ({err}); the file is corrupt or truncated: "
            "re-extract or re-download it"
        ) from err


def read_uint16_png(path: str | Path) -> np.ndarray:
    """Reads a 16-bit single-channel PNG (e.g. KITTI depth, value = depth * 256) as uint16 (H, W)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: depth PNG not found")
    try:
        with Image.open(path) as image:
            image.load()
            array = np.asarray(image)
    except (OSError, SyntaxError, ValueError) as err:
        raise DataError(f"{path}: cannot decode depth PNG ({err}); the file is corrupt") from err
    if array.ndim != 2 or array.dtype not in (np.uint16, np.int32, np.uint8):
        raise DataError(
            f"{path}: expected a single-channel 16-bit PNG, got shape {array.shape} dtype {array.dtype}"
        )
    return array.astype(np.uint16)


def write_uint16_png(path: str | Path, array: np.ndarray) -> None:
    """Writes a uint16 (H, W) array as a 16-bit grayscale PNG."""
    if array.dtype != np.uint16 or array.ndim != 2:
        raise ValueError(f"expected uint16 (H, W), got {array.dtype} {array.shape}")
    Image.fromarray(array).save(path)


def read_text(path: Path, what: str) -> str:
    """A UTF-8 text file's contents; a missing or unreadable file stops with ``what`` it is."""
    if not path.is_file():
        raise DataError(f"{path}: {what} not found")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: cannot read {what} ({err})") from err
