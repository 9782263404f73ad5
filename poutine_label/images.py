"""Image preparation: the paper's resize policy, decode-to-size, and Qwen2.5-VL token arithmetic.

The paper (section 4) writes image sizes as H x W: "a maximum resolution of H x W = 512 x 512" from
"1208 x 1928 (CoVLA) and 1079 x 972 pixels (WOD-E2E)", and for the labeller "front-view images from
the current frame were resized to 532 x 476 px, while all other images were limited to at most
256 x 256 px". 532 x 476 (H x W) is exactly what Qwen2.5-VL's ``smart_resize`` gives a 1079 x 972
WOD-E2E front camera under a 512 x 512 = 262,144-pixel budget (19 x 17 patches of 28 px, aspect
kept). So :class:`ImagePolicy` holds a *pixel budget* for the current front view (aspect kept,
sides multiples of 28, never upscaled: a CoVLA 1928 x 1208 (W x H) frame becomes 644 x 392) and a
bounding box for every other view (longer side at most 256, aspect kept). Sizes in code are
(width, height), as Pillow's are.

Image sources decode straight to the target size where the codec allows it (JPEG DCT scaling:
libjpeg-turbo's M/8 steps through simplejpeg, else Pillow's draft mode), so a 972 x 1079 camera
never exists at full size in memory when a 256 px thumbnail is wanted.

``image_tokens`` follows the ``smart_resize`` rule of the Qwen2-VL image processor: sides rounded
to multiples of 28 within [min_pixels, max_pixels], one token per 28 x 28 patch group.
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from PIL import Image

from poutine_label.columns import DEFAULT_MAX_IMAGE_PIXELS, InvalidValue, check_pixels

try:  # libjpeg-turbo scaled decoding; Pillow's draft mode is the fallback
    import simplejpeg
except ImportError:  # pragma: no cover - simplejpeg is a declared dependency
    simplejpeg = None

QWEN_FACTOR = 28
QWEN_MIN_PIXELS = 56 * 56
QWEN_MAX_PIXELS = 28 * 28 * 1280  # the Qwen2.5-VL image processor's default cap


DEFAULT_CURRENT_FRONT_PIXELS = 512 * 512
DEFAULT_OTHER_MAX = (256, 256)


def open_image(data: bytes | Path, *, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> Image.Image:
    """Open an image (header only) and refuse it when it is over ``max_pixels`` pixels.

    The limit is the caller's (a reader's ``max_image_pixels``, ``--max-image-pixels``): nothing in
    the process holds one, so two readers with different limits each keep theirs. Pillow's own
    ``DecompressionBombError`` (its process-wide guard, past twice ``Image.MAX_IMAGE_PIXELS``)
    becomes ``InvalidValue`` too, so a caller catches one ``ValueError`` for every image that must
    not be decoded.
    """
    try:
        with warnings.catch_warnings():  # past the limit is refused below; Pillow's warning adds nothing
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data) if isinstance(data, bytes) else data)
    except Image.DecompressionBombError as exc:
        raise InvalidValue(f"image over the pixel limit of {max_pixels:,} px ({exc})") from None
    try:
        check_pixels(*img.size, max_pixels)
    except InvalidValue:
        img.close()
        raise
    return img


@dataclass(frozen=True, slots=True)
class Resize:
    """How one view is sized; every mode keeps the image at or below its native size.

    * ``exact``: (width, height) as given (used once the output size is known);
    * ``fit``: shrink to fit inside (width, height), aspect kept;
    * ``pixels``: Qwen2.5-VL's ``smart_resize`` under a budget of ``max_pixels`` (aspect kept,
      both sides multiples of ``factor``), never upscaled.
    """

    mode: Literal["exact", "fit", "pixels"]
    width: int = 0
    height: int = 0
    max_pixels: int = 0
    factor: int = QWEN_FACTOR

    @classmethod
    def pixels(cls, max_pixels: int, factor: int = QWEN_FACTOR) -> Resize:
        return cls("pixels", max_pixels=max_pixels, factor=factor)

    def output_size(self, native_w: int, native_h: int) -> tuple[int, int]:
        if self.mode == "exact":
            return self.width, self.height
        if self.mode == "pixels":
            return budget_size(native_w, native_h, self.max_pixels, self.factor)
        scale = min(self.width / native_w, self.height / native_h, 1.0)
        return max(1, round(native_w * scale)), max(1, round(native_h * scale))


def budget_size(width: int, height: int, max_pixels: int, factor: int = QWEN_FACTOR) -> tuple[int, int]:
    """(width, height) of a ``width x height`` image under a pixel budget, as Qwen2.5-VL sizes it.

    ``smart_resize`` with ``max_pixels`` (and no minimum), except that a side it would round *up*
    past the native size is rounded down to a multiple of ``factor`` instead (a side shorter than
    one patch stays as it is): the labeller never sees interpolated pixels that were not recorded.
    972 x 1079 -> 476 x 532; 1928 x 1208 -> 644 x 392 (both at 512 x 512 pixels).
    """
    h, w = smart_resize(height, width, factor=factor, min_pixels=factor * factor, max_pixels=max_pixels)

    def cap(side: int, native: int) -> int:
        if side <= native:
            return side
        return native if native < factor else (native // factor) * factor

    return cap(w, width), cap(h, height)


@dataclass(frozen=True, slots=True)
class ImagePolicy:
    """The labeller's image sizes: a pixel budget for the current front view, a box for the others.

    ``current_front_pixels``: the current frame's front view goes through :func:`budget_size`
    (the paper: 512 x 512 = 262,144 pixels, which makes WOD-E2E's 972 x 1079 front camera 476 x 532
    (W x H), the paper's "532 x 476 px" read as H x W). ``other_max``: every other view is shrunk to
    fit inside (width, height), aspect kept (the paper: 256 x 256).
    """

    current_front_pixels: int = DEFAULT_CURRENT_FRONT_PIXELS
    other_max: tuple[int, int] = DEFAULT_OTHER_MAX

    def __post_init__(self) -> None:
        if self.current_front_pixels < QWEN_FACTOR * QWEN_FACTOR:
            raise ValueError(
                f"the current front view's pixel budget must be at least {QWEN_FACTOR}x{QWEN_FACTOR}, "
                f"got {self.current_front_pixels}"
            )
        if min(self.other_max) <= 0:
            raise ValueError(f"sizes must be positive, got {self.other_max}")

    def resize_for(self, *, is_current_front: bool) -> Resize:
        if is_current_front:
            return Resize.pixels(self.current_front_pixels)
        return Resize("fit", *self.other_max)

    def to_json(self) -> dict[str, object]:
        """Part of the caption id: a new policy gives new ids, never a mix under one id.

        (Stores written before the budget policy hold ``{"current_front": [532, 476], ...}``, the
        exact-size policy that squashed the front view; those captions keep their ids.)
        """
        return {
            "current_front": {
                "resize": "smart_resize",
                "max_pixels": self.current_front_pixels,
                "factor": QWEN_FACTOR,
                "upscale": False,
            },
            "other_max": list(self.other_max),
        }


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` (for CLI options)."""
    try:
        w, h = text.lower().split("x")
        size = int(w), int(h)
    except ValueError:
        raise ValueError(f"expected a size as WIDTHxHEIGHT, got {text!r}") from None
    if min(size) <= 0:
        raise ValueError(f"sizes must be positive, got {text!r}")
    return size


def parse_pixels(text: str) -> int:
    """Parse a pixel budget: ``262144`` or ``512x512`` (a product; the order does not matter)."""
    raw = text.strip().lower()
    try:
        if "x" in raw:
            a, b = raw.split("x")
            pixels = int(a) * int(b)
        else:
            pixels = int(raw)
    except ValueError:
        raise ValueError(f"expected a pixel budget such as 512x512 or 262144, got {text!r}") from None
    if pixels < QWEN_FACTOR * QWEN_FACTOR:
        raise ValueError(f"a pixel budget must be at least {QWEN_FACTOR}x{QWEN_FACTOR}, got {text!r}")
    return pixels


def apply_resize(img: Image.Image, resize: Resize | None) -> Image.Image:
    img = img.convert("RGB") if img.mode != "RGB" else img
    if resize is None:
        return img
    size = resize.output_size(*img.size)
    if size == img.size:
        return img
    return img.resize(size, Image.Resampling.BICUBIC, reducing_gap=None)


def _decode_jpeg_scaled(data: bytes, native: tuple[int, int], target: tuple[int, int]) -> Image.Image | None:
    """libjpeg-turbo's scaled decoding (M/8 for M = 1..8) to the smallest size covering ``target``.

    Finer steps than Pillow's draft mode (1/2, 1/4, 1/8): a 972 x 1079 camera wanted at 476 x 532
    decodes at 1/2 (486 x 540) instead of full size. Returns None when the image is not a plain JPEG that
    simplejpeg accepts (CMYK, arithmetic coding...), so the caller falls back to Pillow.
    """
    if simplejpeg is None:
        return None
    try:
        arr = simplejpeg.decode_jpeg(data, colorspace="RGB", min_width=target[0], min_height=target[1])
    except ValueError:
        return None
    return Image.fromarray(arr, "RGB")


def decode_image_bytes(
    data: bytes, resize: Resize | None = None, *, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
) -> Image.Image:
    """Decode encoded image bytes; JPEGs are DCT-scaled to the smallest size >= the target first.

    The output size is computed from the native size, before DCT scaling shrinks the image, so it
    is the same with or without scaling (and equals ``resize.output_size(native)``). An image over
    ``max_pixels`` is refused before any pixel is decoded (:func:`open_image`).
    """
    img = open_image(data, max_pixels=max_pixels)
    if resize is None:
        img.load()
        return apply_resize(img, None)
    target = resize.output_size(*img.size)
    if img.format == "JPEG":
        scaled = _decode_jpeg_scaled(data, img.size, target)
        if scaled is not None:
            return apply_resize(scaled, Resize("exact", *target))
        # draft() picks a scale of 1/2, 1/4 or 1/8 whose result still covers the requested size.
        img.draft("RGB", target)
    img.load()
    return apply_resize(img, Resize("exact", *target))


def decode_image_file(
    path: Path, resize: Resize | None = None, *, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
) -> Image.Image:
    return decode_image_bytes(Path(path).read_bytes(), resize, max_pixels=max_pixels)


@dataclass(frozen=True, slots=True)
class FileImage:
    """An image file on disk; ``ref`` is the path relative to the dataset root; ``max_pixels`` is
    the owning reader's pixel limit (``Reader.max_image_pixels``)."""

    path: Path
    ref: str
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS

    def load(self, resize: Resize | None = None) -> Image.Image:
        return decode_image_file(self.path, resize, max_pixels=self.max_pixels)


@dataclass(frozen=True, slots=True)
class DecodedImage:
    """An image that is already decoded (for example a video frame kept at its target size)."""

    image: Image.Image
    ref: str

    def load(self, resize: Resize | None = None) -> Image.Image:
        return apply_resize(self.image, resize)


def smart_resize(
    height: int,
    width: int,
    factor: int = QWEN_FACTOR,
    min_pixels: int = QWEN_MIN_PIXELS,
    max_pixels: int = QWEN_MAX_PIXELS,
) -> tuple[int, int]:
    """Qwen2-VL's resize rule: returns (height, width), both multiples of ``factor``."""
    if max(height, width) / min(height, width) > 200:
        raise ValueError(f"absolute aspect ratio must be smaller than 200, got {width}x{height}")
    h_bar = round(height / factor) * factor
    w_bar = round(width / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt((height * width) / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


def image_tokens(
    width: int, height: int, *, min_pixels: int = QWEN_MIN_PIXELS, max_pixels: int = QWEN_MAX_PIXELS
) -> int:
    """``<|image_pad|>`` tokens Qwen2.5-VL spends on a width x height image (without the 2 delimiters)."""
    h, w = smart_resize(height, width, min_pixels=min_pixels, max_pixels=max_pixels)
    return (h // QWEN_FACTOR) * (w // QWEN_FACTOR)
