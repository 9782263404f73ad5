"""Option parsing shared by commands (``k=v`` lists, sizes)."""

from __future__ import annotations

from poutine_label.errors import ConfigError
from poutine_label.images import ImagePolicy, parse_pixels, parse_size
from poutine_label.plugins import ReaderOptions


def parse_kv(items: list[str] | None, option: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(
                f"{option} expects KEY=VALUE, got {item!r}", hint=f"for example {option} batch_size=8"
            )
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def size_option(text: str, option: str) -> tuple[int, int]:
    try:
        return parse_size(text)
    except ValueError as exc:
        raise ConfigError(f"{option}: {exc}", hint=f"for example {option} 256x256") from exc


def pixels_option(text: str, option: str) -> int:
    try:
        return parse_pixels(text)
    except ValueError as exc:
        raise ConfigError(f"{option}: {exc}", hint=f"for example {option} 512x512") from exc


CURRENT_FRONT_PIXELS_HELP = (
    "pixel budget of the current front view: 512x512 or 262144 (Qwen2.5-VL's smart_resize: aspect "
    "kept, sides multiples of 28, never upscaled)"
)
OTHER_MAX_SIZE_HELP = "WxH box every other view is shrunk to fit in (aspect kept)"


def image_policy_options(current_front_pixels: str, other_max_size: str) -> ImagePolicy:
    """The labeller's :class:`ImagePolicy` from ``--current-front-pixels`` and ``--other-max-size``."""
    return ImagePolicy(
        pixels_option(current_front_pixels, "--current-front-pixels"),
        size_option(other_max_size, "--other-max-size"),
    )


MAX_IMAGE_PIXELS_HELP = (
    "refuse (and name) an image over this many pixels instead of decoding it: 50000000 or 8000x6250 "
    "(a decompression bomb or a wrong header)"
)


def reader_options(stride_s: float, reader_opt: list[str] | None, max_image_pixels: str) -> ReaderOptions:
    """The :class:`ReaderOptions` of ``--stride-s``, ``--reader-opt`` and ``--max-image-pixels``."""
    return ReaderOptions(
        stride_s=stride_s,
        extra=parse_kv(reader_opt, "--reader-opt"),
        max_image_pixels=pixels_option(max_image_pixels, "--max-image-pixels"),
    )
