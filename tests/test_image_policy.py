"""The labeller's image policy: the paper's sizes read as H x W, a pixel budget, nothing upscaled."""

from __future__ import annotations

import json

import pytest
from PIL import Image

from poutine_label.images import (
    ImagePolicy,
    Resize,
    apply_resize,
    budget_size,
    image_tokens,
    parse_pixels,
    smart_resize,
)


@pytest.mark.parametrize(
    ("native", "expected"),
    [
        ((972, 1079), (476, 532)),  # WOD-E2E front camera (W x H): the paper's "532 x 476 px", H x W
        ((1928, 1208), (644, 392)),  # CoVLA
        ((1920, 1080), (672, 364)),
    ],
)
def test_current_front_view_is_smart_resized_under_the_budget(native, expected):
    size = ImagePolicy().resize_for(is_current_front=True).output_size(*native)
    assert size == expected
    w, h = size
    assert w % 28 == 0 and h % 28 == 0 and w * h <= 512 * 512
    # aspect kept within one patch of rounding, and it is exactly what Qwen2.5-VL's processor would do
    assert abs(w / h - native[0] / native[1]) < 28 / min(w, h)
    assert smart_resize(native[1], native[0], max_pixels=512 * 512) == (h, w)
    # the processor leaves it as it is: the model sees these pixels and no others
    assert smart_resize(h, w) == (h, w)


def test_wod_e2e_front_view_is_19_by_17_patches():
    assert image_tokens(476, 532) == 19 * 17


def test_never_upscaled():
    # smart_resize alone would round 300 x 290 up to 308 x 280; the budget caps it at the native side
    assert smart_resize(290, 300, max_pixels=512 * 512) == (280, 308)
    assert budget_size(300, 290, 512 * 512) == (280, 280)
    for native in [(300, 290), (100, 60), (27, 500), (511, 513)]:
        w, h = budget_size(*native, 512 * 512)
        assert w <= native[0] and h <= native[1]
    img = apply_resize(Image.new("RGB", (300, 290)), Resize.pixels(512 * 512))
    assert img.size == (280, 280)


def test_other_views_fit_in_the_box_with_aspect_kept():
    resize = ImagePolicy().resize_for(is_current_front=False)
    assert resize.output_size(972, 1079) == (231, 256)
    assert resize.output_size(1928, 1208) == (256, 160)
    assert resize.output_size(200, 100) == (200, 100)  # smaller images stay as they are


def test_pixel_budgets_parse_as_products_or_counts():
    assert parse_pixels("512x512") == parse_pixels("262144") == 262144
    for bad in ("0", "abc", "10x10", "x512"):
        with pytest.raises(ValueError):
            parse_pixels(bad)


def test_policy_json_differs_from_the_exact_size_policy():
    # stores written before the budget policy recorded this; the new policy must hash differently
    old = {"current_front": [532, 476], "other_max": [256, 256]}
    new = ImagePolicy().to_json()
    assert new != old
    assert json.loads(json.dumps(new))["current_front"]["max_pixels"] == 262144
    assert ImagePolicy(448 * 448).to_json() != new
