"""The paper's SFT mixture on generated WOD-E2E data: 10 Hz pool, 1 Hz captions, default export.

Two training sequences of 20 s at 10 Hz, every 1 Hz annotation frame captioned (the paper's
setting), a validation sequence beside them. ``run`` without ``--split`` captions training only;
``export sft`` without options draws 20 % of the 10 Hz frames, which uses every caption once and
adds as many trajectory-only samples from the frames between them.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest
from export_fixtures import read_jsonl, run_scripted
from poutine_label_wod_e2e.synthetic import SequenceSpec, write_wod_e2e_dataset
from typer.testing import CliRunner

from poutine_label.cli.main import app
from poutine_label.images import smart_resize
from poutine_label.store import CaptionStore

SEQUENCES = (
    SequenceSpec("training", "straight", 0, 199),
    SequenceSpec("training", "left_turn", 0, 199),
    SequenceSpec("val", "decelerate", 0, 30, rated=(20,), cluster="Interections"),
)


@pytest.fixture(scope="module")
def captioned(tmp_path_factory):
    base = tmp_path_factory.mktemp("paper-mix")
    os.environ.setdefault("POUTINE_LABEL_CACHE", str(base / "cache"))
    truth = write_wod_e2e_dataset(base / "download", sequences=SEQUENCES)
    store = base / "store"
    return truth, store, run_scripted(truth.root, store)


def test_run_captions_the_training_split_by_default(captioned):
    truth, store, report = captioned
    keys = {r["frame_key"] for r in CaptionStore.open(store).iter_captions()}
    training = {f.key for f in truth.frames if f.split == "training"}
    assert keys == training and len(keys) == 2 * 19  # 1 Hz from t = 1 s (the image window needs 1 s)
    assert report["captions"] == len(keys)
    assert not any("/val/" in k for k in keys)


def test_default_export_uses_every_caption_once_and_as_many_trajectory_only_samples(captioned, tmp_path):
    truth, store, _ = captioned
    result = CliRunner().invoke(app, ["export", "sft", "--store", str(store), "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    d = summary["datasets"]["wod-e2e"]
    assert d["pool_frames"] == 400 and d["pool_stride_s"] == pytest.approx(0.1)
    assert d["captions_available"] == d["captions_used"] == d["cot"] == 38
    assert d["trajectory"] == 38 and d["trajectory_at_captioned"] == 0
    rows = read_jsonl(tmp_path / "sft.jsonl")
    captions = {f.key for f in truth.frames if f.split == "training"}
    cot = [r["frame_key"] for r in rows if len(r["messages"]) == 9]
    traj = [r["frame_key"] for r in rows if len(r["messages"]) == 3]
    assert sorted(cot) == sorted(captions)  # each caption once
    assert len(traj) == 38 and not set(traj) & captions  # none at a captioned timestamp
    assert all(int(k.rsplit("/", 1)[1]) % 10 for k in traj)
    # the human line on stderr says the same
    assert "400 frames in the pool" in result.stderr and "38 / 38 captions used" in result.stderr
    assert "38 trajectory-only" in result.stderr


def test_captions_at_another_stride_are_reported_not_hidden(captioned, tmp_path):
    _, store, _ = captioned
    result = CliRunner().invoke(
        app, ["export", "sft", "--store", str(store), "--out", str(tmp_path), "--fraction", "0.4"]
    )
    summary = json.loads(result.stdout)
    d = summary["datasets"]["wod-e2e"]
    # 40 % of 400 frames wants 80 chain-of-thought samples; 38 captions exist
    assert d["captions_short"] == 80 - 38 and d["cot"] == d["trajectory"] == 38
    assert any("could not fill their share" in w for w in summary["warnings"])
    assert "warning: captions could not fill their share" in result.stderr


def test_training_pool_frames_need_no_history_and_show_the_three_front_cameras(captioned):
    truth, _, _ = captioned
    from poutine_label.plugins import ReaderOptions, open_reader

    reader = open_reader("wod-e2e", truth.root, ReaderOptions(stride_s=0.1, purpose="training"))
    frames = list(reader.iter_frames("training"))
    assert len(frames) == 400 and {f.key.frame_index for f in frames} == set(range(200))
    assert all(len(f.views) == 3 and {v.t_s for v in f.views} == {0.0} for f in frames)
    assert reader.count_frames("training") == 400


def test_covla_default_fraction_is_the_papers(tmp_path):
    from poutine_label_covla.synthetic import write_covla_dataset

    root = write_covla_dataset(tmp_path / "covla", scenarios=("curve_left",)).root
    result = CliRunner().invoke(
        app, ["export", "sft", "-d", "covla", "--root", str(root), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    d = summary["datasets"]["covla"]
    assert summary["settings"]["fraction"] == 0.1 and d["pool_stride_s"] == pytest.approx(0.05)
    assert d["cot"] == 0 and d["trajectory"] == d["selected"] > 0
    assert abs(d["selected"] - 0.1 * d["pool_frames"]) <= 1


def _readme() -> str:
    return (Path(__file__).parent.parent / "README.md").read_text(encoding="utf-8")


def test_prompt_shows_each_image_w_x_h_under_the_budget(captioned, tmp_path):
    truth, _, _ = captioned
    result = CliRunner().invoke(app, ["prompt", "-d", "wod-e2e", "--root", str(truth.root)])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.stdout.splitlines() if " -> " in line and "tokens" in line]
    assert len(lines) == 24
    front = [line for line in lines if line.startswith("t=+0.0 s FRONT:")]
    assert front == ["t=+0.0 s FRONT: 972x1079 -> 476x532 px (W x H) -> 323 tokens"]
    others = [line for line in lines if line not in front]
    for line in others:  # within 256 x 256, aspect kept
        native, shown = re.search(r": (\d+x\d+) -> (\d+x\d+) px \(W x H\)", line).groups()
        (nw, nh), (w, h) = (tuple(map(int, v.split("x"))) for v in (native, shown))
        assert max(w, h) == 256 and abs(w / h - nw / nh) < 0.01, line

    from poutine_label_covla.synthetic import write_covla_dataset

    root = write_covla_dataset(tmp_path / "covla", scenarios=("curve_left",)).root
    result = CliRunner().invoke(app, ["prompt", "-d", "covla", "--root", str(root), "--format", "json"])
    assert result.exit_code == 0, result.output
    images = json.loads(result.stdout)["images"]
    assert [(i["width"], i["height"]) for i in images] == [(256, 160), (256, 160), (644, 392)]
    assert (images[-1]["native_width"], images[-1]["native_height"]) == (1928, 1208)
    # a smaller budget is a budget, not a size: aspect kept
    result = CliRunner().invoke(
        app,
        [
            "prompt",
            "-d",
            "covla",
            "--root",
            str(root),
            "--format",
            "json",
            "--current-front-pixels",
            "100000",
        ],
    )
    w, h = (json.loads(result.stdout)["images"][-1][k] for k in ("width", "height"))
    assert w * h <= 100000 and (h, w) == smart_resize(1208, 1928, max_pixels=100000)


def test_dry_run_lists_w_x_h_per_image(captioned):
    truth, _, _ = captioned
    args = [
        "run",
        "-d",
        "wod-e2e",
        "--root",
        str(truth.root),
        "--store",
        "unused",
        "--dry-run",
        "--limit",
        "1",
    ]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "images (W x H px)" in result.stdout and "476x532" in result.stdout
    result = CliRunner().invoke(app, [*args, "--format", "json"])
    sizes = json.loads(result.stdout)["per_frame"][0]["images_wxh"]
    assert len(sizes) == 24 and sizes[16] == "476x532" and sizes.count("476x532") == 1
