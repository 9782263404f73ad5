"""Synthetic camera images whose content can be checked after a lossy round trip.

``render_scene`` draws a plausible road picture (sky, road, lane marks, a few vehicles) and stamps a
number into a strip of large black and white blocks along the top edge. ``read_number`` recovers
the number from a decoded (JPEG or video) copy at any resolution, so tests can check that the
image a reader returns is the right camera at the right time.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

STRIP_BITS = 20
_STRIP_FRACTION = 0.06  # strip height as a share of the image height


def render_scene(width: int, height: int, number: int, *, seed: int = 0, tint: int = 0) -> Image.Image:
    """An RGB scene with ``number`` (0 .. 2**20 - 1) encoded in its top strip."""
    if not 0 <= number < 2**STRIP_BITS:
        raise ValueError(f"number must fit in {STRIP_BITS} bits")
    rng = np.random.default_rng(seed)
    img = Image.new("RGB", (width, height), (110 + tint % 60, 150, 200))
    draw = ImageDraw.Draw(img)
    horizon = int(height * 0.45)
    draw.rectangle([0, horizon, width, height], fill=(70, 110, 60))
    cx = width // 2 + int(rng.integers(-width // 10, width // 10 + 1))
    draw.polygon(
        [(cx - width // 20, horizon), (cx + width // 20, horizon), (width, height), (0, height)],
        fill=(60, 60, 65),
    )
    for k in range(6):
        y0 = horizon + (height - horizon) * k / 6
        y1 = y0 + (height - horizon) / 14
        draw.line([(cx, y0), (cx + (k - 3) * 0.0, y1)], fill=(230, 230, 230), width=max(1, width // 160))
    for _ in range(int(rng.integers(1, 4))):
        w = int(rng.integers(width // 14, width // 6))
        h = int(w * 0.6)
        x = int(rng.integers(0, max(1, width - w)))
        y = int(rng.integers(horizon, max(horizon + 1, height - h)))
        color = tuple(int(c) for c in rng.integers(30, 230, size=3))
        draw.rectangle([x, y, x + w, y + h], fill=color, outline=(0, 0, 0))
    stamp_into(img, number)
    return img


def strip_geometry(width: int, height: int) -> tuple[int, float]:
    return max(4, int(height * _STRIP_FRACTION)), width / STRIP_BITS


def stamp_into(img: Image.Image, number: int) -> None:
    draw = ImageDraw.Draw(img)
    strip_h, block_w = strip_geometry(*img.size)
    for bit in range(STRIP_BITS):
        on = (number >> (STRIP_BITS - 1 - bit)) & 1
        x0 = round(bit * block_w)
        x1 = round((bit + 1) * block_w) - 1
        draw.rectangle([x0, 0, x1, strip_h - 1], fill=(255, 255, 255) if on else (0, 0, 0))


def read_number(img: Image.Image) -> int:
    """The number stamped by :func:`render_scene`, read from the centre of each block."""
    gray = np.asarray(img.convert("L"), dtype=np.float64)
    height, width = gray.shape
    strip_h, block_w = strip_geometry(width, height)
    y0, y1 = max(0, strip_h // 4), max(1, (3 * strip_h) // 4)
    value = 0
    for bit in range(STRIP_BITS):
        xa = int(bit * block_w + block_w * 0.3)
        xb = max(xa + 1, int(bit * block_w + block_w * 0.7))
        value = (value << 1) | int(gray[y0:y1, xa:xb].mean() > 127)
    return value


def stamp_number(img: Image.Image, number: int) -> Image.Image:
    """A copy of a :func:`render_scene` image with ``number`` in its strip instead.

    Cheap (no redraw), for generators that need many numbered frames of one scene.
    """
    if not 0 <= number < 2**STRIP_BITS:
        raise ValueError(f"number must fit in {STRIP_BITS} bits")
    out = img.copy()
    stamp_into(out, number)
    return out
