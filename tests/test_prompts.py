"""The rendered prompts against the paper's appendix text, and the user turn's structure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from poutine_label.frames import Frame, FrameKey, View
from poutine_label.images import DecodedImage, ImagePolicy
from poutine_label.prompts import format_xy, load_prompt, render_annotation_prompt

DATA = Path(__file__).parent / "data"


def paper_listing(name: str) -> str:
    """The paper's lstlisting as printed: math-escaped symbols rendered, trailing blanks invisible."""
    text = (DATA / f"paper_{name}.lst").read_text(encoding="utf-8").replace("$\\in$", "∈")
    return "\n".join(line.rstrip() for line in text.splitlines())


def test_annotation_system_prompt_is_the_papers_text():
    rendered = load_prompt("annotation", "default").render_system()
    assert rendered.rstrip("\n") == paper_listing("annotation_system")


def test_covla_variant_changes_exactly_the_two_phrases_of_the_caption():
    paper = paper_listing("annotation_system")
    expected = paper.replace(
        "labeller of driving scenarios", "labeller of left-hand-side driving scenarios"
    ).replace("frames of multi-view images", "frames of front-view images")
    rendered = load_prompt("annotation", "covla").render_system().rstrip("\n")
    assert rendered == expected
    assert rendered != paper
    assert rendered.startswith("You are an expert labeller of left-hand-side driving scenarios.")


def test_prompt_hash_differs_between_variants():
    assert load_prompt("annotation", "default").hash != load_prompt("annotation", "covla").hash
    assert load_prompt("annotation", "default").hash.startswith("b2:")


def _frame(tmp_cameras=("FRONT_LEFT", "FRONT", "FRONT_RIGHT")) -> Frame:
    from PIL import Image

    views = []
    for t in (-1.0, -0.5, 0.0):
        for cam in tmp_cameras:
            img = Image.new("RGB", (972, 1079), (10, 20, 30))
            views.append(View(cam, t, 972, 1079, DecodedImage(img, f"{cam}@{t}")))
    past = np.stack([np.linspace(-15, 0, 16), np.zeros(16)], axis=1)
    future = np.stack([np.linspace(1, 20, 20), np.linspace(0, -0.123456, 20)], axis=1)
    return Frame(FrameKey("wod_e2e", "val", "abc", 10), tuple(views), past, future, "GO_LEFT", 4.0, "FRONT")


def test_user_turn_interleaves_labelled_images_and_fixed_decimal_trajectories():
    prepared = render_annotation_prompt(_frame())
    system, user = prepared.messages
    assert system["role"] == "system" and user["role"] == "user"
    parts = user["content"]
    kinds = [p["type"] for p in parts]
    assert kinds.count("image") == 9
    # every image is preceded by its label, oldest first, cameras in the reader's order
    labels = [parts[i - 1]["text"].splitlines()[-1] for i, p in enumerate(parts) if p["type"] == "image"]
    assert labels[0].endswith("(t = -1.0 s, camera FRONT_LEFT): ")
    assert labels[7].endswith("(t = +0.0 s, camera FRONT): ")
    text = "".join(p["text"] for p in parts if p["type"] == "text")
    assert "Current high-level intent: go left" in text
    assert "[-15.00, 0.00], [-14.00, 0.00]" in text
    assert "[20.00, -0.12]" in text
    # the paper's "532 x 476 px" is H x W: the 972 x 1079 (W x H) current front view under a
    # 512 x 512 pixel budget is 476 x 532 (W x H), aspect kept; every other image within 256 x 256
    sizes = {(img.camera, img.t_s): img.size for img in prepared.images}
    assert sizes[("FRONT", 0.0)] == (476, 532)
    assert sizes[("FRONT", -1.0)] == (231, 256)
    images = [p["image"] for p in parts if p["type"] == "image"]
    assert images[7].size == (476, 532)


def test_image_policy_is_configurable():
    prepared = render_annotation_prompt(_frame(), ImagePolicy(448 * 448, (128, 128)), decode_images=False)
    assert {img.size for img in prepared.images} == {(420, 448), (115, 128)}
    assert all(p.get("image") is None for p in prepared.messages[1]["content"] if p["type"] == "image")


def test_format_xy_prints_negative_zero_as_zero():
    assert format_xy(np.array([[-0.0, -0.001]]), 2) == "[0.00, 0.00]"


def test_unknown_variant_is_a_clear_error():
    from poutine_label.errors import ConfigError

    with pytest.raises(ConfigError, match="no variant 'nope'"):
        load_prompt("annotation", "nope")


NIGHT_READER = '''
from poutine_label.plugins.readers.frames_jsonl import FramesJsonlReader


class NightReader(FramesJsonlReader):
    """frames-jsonl with its own prompt variant, shipped by the reader (no edit of prompts/)."""

    prompt_variants = {
        "annotation": {"night": {"scenario_kind": "night-time driving scenarios", "image_kind": "infrared images"}},
        "sft": {"night": {"image_input": "3 infrared frames from the last second"}},
    }
'''


def _forget_variants():
    """Drop the prompts and reader-shipped variants found so far (readers were just (un)installed)."""
    from poutine_label.prompts import shipped_variant, shipped_variants

    shipped_variants.cache_clear()
    shipped_variant.cache_clear()
    load_prompt.cache_clear()


def _ship_reader(site, name, module, cls, source):
    """Install reader ``name`` (``module:cls``, written from ``source``) under ``site``; forget the variants."""
    from poutine_label.testing.distributions import install_distribution

    install_distribution(site, name, {"poutine_label.readers": {name: f"{module}:{cls}"}}, {module: source})
    _forget_variants()


@pytest.fixture
def night_reader(tmp_path):
    from poutine_label.testing.distributions import uninstall

    site = tmp_path / "site"
    _ship_reader(site, "night-fleet", "night_reader", "NightReader", NIGHT_READER)
    yield site
    uninstall(site)
    _forget_variants()


def test_a_reader_ships_its_own_prompt_variant(night_reader):
    from poutine_label.export.sft import load_sft_prompts

    night = load_prompt("annotation", "night")
    system = night.render_system()
    assert "night-time driving scenarios" in system and "infrared images" in system
    # the paper's text around the two phrases is the default variant's
    default = load_prompt("annotation", "default").render_system()
    assert (
        system.replace("night-time driving scenarios", "driving scenarios").replace(
            "infrared images", "multi-view images"
        )
        == default
    )
    assert night.hash not in {load_prompt("annotation", v).hash for v in ("default", "covla")}
    load_sft_prompts.cache_clear()
    try:
        assert "3 infrared frames from the last second" in load_sft_prompts("night").cot_system
    finally:
        load_sft_prompts.cache_clear()


def test_a_run_captions_frames_of_a_shipped_variant(
    night_reader, demo_dataset, tmp_path, runner, scripted_engine
):
    import json
    import shutil

    from poutine_label.cli.main import app
    from poutine_label.store import CaptionStore

    root = tmp_path / "night"
    shutil.copytree(demo_dataset.root, root)
    lines = (root / "frames.jsonl").read_text(encoding="utf-8").splitlines()
    (root / "frames.jsonl").write_text(
        "\n".join(json.dumps({**json.loads(line), "prompt_variant": "night"}) for line in lines) + "\n",
        encoding="utf-8",
    )
    args = ["run", "-d", "night-fleet", "--root", str(root), "--store", str(tmp_path / "store")]
    result = runner.invoke(app, [*args, "-e", "scripted", "-m", "m", "--workers", "0", "--format", "json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["captions"] > 0 and report["bad_input"] == 0, report
    variants = (
        CaptionStore.open(tmp_path / "store")
        .connect()
        .sql("SELECT DISTINCT prompt_variant FROM captions")
        .fetchall()
    )
    assert variants == [("night",)]


def test_two_readers_shipping_one_variant_differently_is_an_error(night_reader, tmp_path):
    from poutine_label.errors import ConfigError
    from poutine_label.testing.distributions import uninstall

    other = NIGHT_READER.replace("infrared images", "thermal images").replace("NightReader", "OtherReader")
    site = tmp_path / "site2"
    _ship_reader(site, "other-fleet", "other_reader", "OtherReader", other)
    try:
        with pytest.raises(ConfigError, match=r"night-fleet.*other-fleet|other-fleet.*night-fleet"):
            load_prompt("annotation", "night")
    finally:
        uninstall(site)
