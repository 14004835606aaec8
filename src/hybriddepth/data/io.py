"""Small, strict file readers shared by the data layers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from hybriddepth.errors import DataError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")


def read_rgb(path: str | Path) -> Image.Image:
    """Reads an image file fully and returns it as an 8-bit RGB PIL image, upright (``to_rgb``).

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
            return to_rgb(image, str(path))
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise DataError(
            f"{path}: cannot decode image ({err}); the file is corrupt or truncated: "
            "re-extract or re-download it"
        ) from err


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image file as ``read_rgb`` returns it (EXIF orientation applied),
    from its header alone.

    Raises:
        DataError: the file is missing or not an image.
    """
    path = Path(path)
    try:
        with Image.open(path) as image:
            width, height = image.size
            # orientations 5 to 8 turn the image by a quarter
            turned = image.getexif().get(0x0112, 1) in (5, 6, 7, 8)
    except FileNotFoundError as err:
        raise DataError(f"{path}: image file not found") from err
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise DataError(
            f"{path}: cannot decode image ({err}); the file is corrupt or truncated: "
            "re-extract or re-download it"
        ) from err
    return (height, width) if turned else (width, height)


_INTEGER_MODES = {"I;16": 65535, "I;16L": 65535, "I;16B": 65535, "I;16N": 65535}


def to_rgb(image: Image.Image, what: str = "the image") -> Image.Image:
    """An image as a camera saw it, in 8-bit RGB: turned upright by its EXIF orientation (a phone
    photo is stored sideways with a tag saying so), 16-bit grey scaled to 8 bits (not clipped at
    255), 32-bit integer grey by its 16-bit range when it fits one, float grey in [0, 1] scaled;
    palette, grey+alpha, CMYK and the other modes converted by Pillow."""
    image = ImageOps.exif_transpose(image)
    mode = image.mode
    if mode in _INTEGER_MODES or mode in ("I", "F"):
        values = np.asarray(image, dtype=np.float64)
        if mode == "F":
            if not np.isfinite(values).all() or values.min() < 0 or values.max() > 1:
                raise DataError(
                    f"{what}: a floating-point grey image must hold values in [0, 1], got "
                    f"[{np.nanmin(values):.3g}, {np.nanmax(values):.3g}]"
                )
            top = 1.0
        elif mode == "I":
            if values.min() < 0 or values.max() > 65535:
                raise DataError(
                    f"{what}: a 32-bit integer image with values outside 0..65535; save it as "
                    "8- or 16-bit"
                )
            top = 65535.0
        else:
            top = float(_INTEGER_MODES[mode])
        grey = np.round(values / top * 255.0).astype(np.uint8)
        return Image.fromarray(grey).convert("RGB")
    return image.convert("RGB")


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
    """A UTF-8 text file's contents (a leading byte-order mark dropped); a missing or unreadable
    file stops with ``what`` it is."""
    if not path.is_file():
        raise DataError(f"{path}: {what} not found")
    try:
        return path.read_text(encoding="utf-8-sig")  # a byte-order mark is not text
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: cannot read {what} ({err})") from err
