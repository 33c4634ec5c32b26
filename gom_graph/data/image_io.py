"""Image reading shared by the dataset loaders, with InputError on missing or corrupt files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from gom_graph.errors import InputError

MIN_PLAUSIBLE_MEDIAN_DEPTH_M = 0.05
MAX_PLAUSIBLE_MEDIAN_DEPTH_M = 20.0


def _open(path: Path) -> Image.Image:
    if not path.is_file():
        raise InputError(f"missing image file {path}")
    try:
        image = Image.open(path)
        image.load()
    except (OSError, SyntaxError, ValueError) as err:
        raise InputError(f"corrupt or unreadable image {path}: {err}") from None
    return image


def read_colour(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """H x W x 3 uint8 RGB, resized (bilinear) to ``size = (width, height)`` if given."""
    image = _open(path).convert("RGB")
    if size is not None and image.size != tuple(size):
        image = image.resize(tuple(size), Image.BILINEAR)
    return np.asarray(image, dtype=np.uint8).copy()


def read_label_png(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """H x W int32 label image, resized (nearest) to ``size = (width, height)`` if given."""
    image = _open(path)
    if size is not None and image.size != tuple(size):
        image = image.resize(tuple(size), Image.NEAREST)
    return np.asarray(image).astype(np.int32)


def check_depth_scale_value(depth_scale: float, where: str) -> float:
    """``depth_scale`` (raw depth units per metre) as a float, InputError unless finite and > 0."""
    try:
        scale = float(depth_scale)
    except (TypeError, ValueError):
        raise InputError(f"{where}: depth_scale must be a number, got {depth_scale!r}") from None
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"{where}: depth_scale must be a positive number of raw depth units "
                         f"per metre (e.g. 1000 for millimetres), got {depth_scale!r}")
    return scale


def read_depth_png(path: Path, depth_scale: float) -> np.ndarray:
    """H x W float32 metres from a 16-bit PNG holding ``metres * depth_scale`` (0 = missing).

    8-bit depth is refused: it cannot hold millimetres (or TUM's 1/5000 m) beyond 0.25 m, and
    nearly always means the depth was saved with the wrong bit depth."""
    depth_scale = check_depth_scale_value(depth_scale, str(path))
    image = _open(path)
    raw = np.asarray(image)
    expected = f"a 16-bit single-channel PNG (uint16, metres x {depth_scale:g})"
    if raw.ndim != 2 or raw.dtype.kind not in "ui":
        raise InputError(f"depth image {path} must be {expected}, got mode {image.mode} "
                         f"(shape {raw.shape}, dtype {raw.dtype})")
    if raw.dtype.itemsize < 2:
        raise InputError(f"depth image {path} is 8-bit (mode {image.mode}); expected {expected}")
    return (raw.astype(np.float32) / np.float32(depth_scale)).astype(np.float32)


def check_depth_scale(depth_m: np.ndarray, depth_scale: float, path: Path) -> None:
    """Raise InputError when the median valid depth is implausible for an indoor RGB-D sensor,
    which nearly always means the depth scale (raw units per metre) is wrong."""
    valid = depth_m[np.isfinite(depth_m) & (depth_m > 0)]
    if valid.size == 0:
        return
    median = float(np.median(valid))
    if not MIN_PLAUSIBLE_MEDIAN_DEPTH_M <= median <= MAX_PLAUSIBLE_MEDIAN_DEPTH_M:
        raise InputError(
            f"{path}: median depth {median:.3g} m with depth scale {depth_scale:g} units/m is "
            f"outside [{MIN_PLAUSIBLE_MEDIAN_DEPTH_M}, {MAX_PLAUSIBLE_MEDIAN_DEPTH_M}] m; "
            "the depth scale is probably wrong")


def read_text_rows(path: Path, min_columns: int) -> list[list[str]]:
    """Whitespace-separated rows of a text file, skipping blank lines and '#' comments."""
    if not path.is_file():
        raise InputError(f"missing file {path}")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) < min_columns:
            raise InputError(f"{path}:{number}: expected {min_columns} columns, got {len(fields)}")
        rows.append(fields)
    return rows
