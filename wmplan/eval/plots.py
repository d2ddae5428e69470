"""Pictures for datasets and evaluations: image grids written as PNG with PIL."""

from __future__ import annotations

import os
import tempfile

import numpy as np
from PIL import Image, ImageDraw, ImageFont

_GAP = 2  # pixels between tiles
_LABEL_HEIGHT = 12  # label band above a row of tiles, fits PIL's default bitmap font
_BACKGROUND = (255, 255, 255)
_TEXT = (0, 0, 0)


def _fit(draw: ImageDraw.ImageDraw, text: str, font, width: int) -> str:
    """`text`, shortened from the right until it fits in `width` pixels."""
    while text and draw.textlength(text, font=font) > width:
        text = text[:-1]
    return text


def _free_tiles(row: list[str], c: int) -> int:
    """How many tiles right of column `c` have an empty label (a long label may use them)."""
    n = 0
    for text in row[c + 1 :]:
        if text:
            break
        n += 1
    return n


def save_image_grid(
    images: np.ndarray,
    path: str | os.PathLike,
    *,
    scale: int = 1,
    labels: list[str] | None = None,
) -> str:
    """Writes images as one PNG grid, atomically (temp file + `os.replace`).

    Args:
      images: u8 [N, H, W, 3] (one row of N tiles) or u8 [R, C, H, W, 3] (R rows, C columns).
      path: output file; its folder is created if missing.
      scale: integer nearest-neighbour upscaling of every tile, >= 1.
      labels: optional captions drawn small above the tiles: N of them for [N, ...], and for
        [R, C, ...] either C (one above each column) or R * C (one above each tile, row-major).
        A caption is cut to its tile's width, or runs on over the next tiles whose captions
        are empty.

    Returns:
      The path written, as a string.

    Raises:
      ValueError: for a wrong dtype or shape, `scale` < 1, or a wrong number of labels.
    """
    images = np.asarray(images)
    if images.dtype != np.uint8:
        raise ValueError(f"images must be uint8, got {images.dtype}")
    if images.ndim == 4:
        images = images[None]
    if images.ndim != 5 or images.shape[-1] != 3:
        raise ValueError(
            f"images must have shape [N, H, W, 3] or [R, C, H, W, 3], got {images.shape}"
        )
    if not isinstance(scale, int | np.integer) or scale < 1:
        raise ValueError(f"scale must be an integer >= 1, got {scale!r}")
    rows, cols, h, w, _ = images.shape
    per_tile = False
    if labels is not None:
        labels = [str(label) for label in labels]
        per_tile = len(labels) == rows * cols and len(labels) != cols
        if len(labels) not in (cols, rows * cols):
            raise ValueError(
                f"labels must have {cols} (per column) or {rows * cols} (per tile) entries, "
                f"got {len(labels)}"
            )
    h, w = h * scale, w * scale
    # Per-column labels take one band above the first row; per-tile labels one per row.
    band = _LABEL_HEIGHT if labels is not None else 0
    banded_rows = 0 if labels is None else (rows if per_tile else 1)
    height = rows * h + (rows + 1) * _GAP + banded_rows * band
    width = cols * w + (cols + 1) * _GAP
    canvas = Image.new("RGB", (width, height), _BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    font = ImageFont.load_default()
    y = _GAP
    for r in range(rows):
        has_band = labels is not None and (per_tile or r == 0)
        for c in range(cols):
            x = _GAP + c * (w + _GAP)
            if has_band:
                row = labels[r * cols : (r + 1) * cols] if per_tile else labels
                room = w + _free_tiles(row, c) * (w + _GAP)  # spills over empty neighbours
                draw.text((x, y), _fit(draw, row[c], font, room), fill=_TEXT, font=font)
            tile = images[r, c].repeat(scale, axis=0).repeat(scale, axis=1)
            canvas.paste(Image.fromarray(tile), (x, y + (band if has_band else 0)))
        y += h + _GAP + (band if has_band else 0)

    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_", suffix=".png")
    try:
        with os.fdopen(fd, "wb") as f:
            canvas.save(f, format="PNG")
        os.replace(tmp, path)  # readers never see a half-written file
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path
