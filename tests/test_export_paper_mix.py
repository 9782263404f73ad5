"""The paper's SFT mixture on generated WOD-E2E data: 10 Hz pool, 1 Hz captions, default export.

Two training sequences of 20 s at 10 Hz, every 1 Hz annotation frame captioned (the paper's
setting), a validation sequence beside them. ``run`` without ``--split`` captions training only;
``export sft`` without options draws 20 % of the 10 Hz frames, which uses every caption once and
adds as many trajectory-only samples from the frames between them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from export_fixtures import read_jsonl
from typer.testing import CliRunner

from poutine_label.cli.main import app
from poutine_label.store import CaptionStore
from poutine_label.synthetic.wod_e2e import SequenceSpec, write_wod_e2e_dataset

SEQUENCES = (
    SequenceSpec("training", "straight", 0, 199),
    SequenceSpec("training", "left_turn", 0, 199),
    SequenceSpec("val", "decelerate", 0, 30, rated=(20,), cluster="Interections"),
)


@pytest.fixture(scope="module")
def captioned(tmp_path_factory):
    from plugin_fixtures import FAKE_ENGINE_SOURCE, install_distribution, uninstall

    base = tmp_path_factory.mktemp("paper-mix")
    os.environ.setdefault("POUTINE_LABEL_CACHE", str(base / "cache"))
    truth = write_wod_e2e_dataset(base / "download", sequences=SEQUENCES)
    store = base / "store"
    site = base / "site"
    install_distribution(
        site,
        "poutine-label-papermix",
        {"poutine_label.engines": {"scripted": "scripted_mix_engine:ScriptedEngine"}},
        {"scripted_mix_engine": FAKE_ENGINE_SOURCE},
    )
    try:
        args = ["run", "-d", "wod-e2e", "--root", str(truth.root), "--store", str(store), "-e", "scripted"]
        result = CliRunner().invoke(
            app, [*args, "-m", "scripted-model", "--workers", "0", "--format", "json"]
        )
        assert result.exit_code == 0, result.output
        report = json.loads(result.stdout)
    finally:
        uninstall(site)
    return truth, store, report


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
    from poutine_label.synthetic.covla import write_covla_dataset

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
