"""``poutine-label score``: RFS and ADE of predictions on the rated frames, per category and overall."""

from __future__ import annotations

import json

import numpy as np
import pytest
from export_fixtures import wod_dataset
from typer.testing import CliRunner

from poutine_label.cli.main import app
from poutine_label.export.sft import trajectory_text
from poutine_label.metrics import ade_at_horizons, aggregate_by_category, rater_feedback_score


@pytest.fixture(scope="module")
def rated(tmp_path_factory):
    truth = wod_dataset(tmp_path_factory)
    return truth, [f for f in truth.frames if f.preference]


def _score(root, path, *extra):
    result = CliRunner().invoke(app, ["score", str(path), "--root", str(root), *extra])
    assert result.exit_code == 0, result.output
    return result


def _write(path, records):
    path.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
    return path


def test_the_top_rated_trajectories_score_10_in_every_category(rated, tmp_path):
    truth, frames = rated
    records = []
    for i, f in enumerate(frames):
        top = f.preference[0][1][:20]  # scored 10, inside its own trust region
        if i % 3 == 0:
            records.append({"key": f.key, "trajectory": top.tolist()})
        elif i % 3 == 1:
            records.append(
                {
                    "frame_name": f"{f.seq_id}-{f.frame_index:03d}",
                    "text": "Future trajectory: " + trajectory_text(top, 2),
                }
            )
        else:
            records.append(
                {"scenario_id": f.seq_id, "frame_index": f.frame_index, "trajectory": top[3::4].tolist()}
            )
    data = json.loads(_score(truth.root, _write(tmp_path / "p.jsonl", records), "--format", "json").stdout)
    assert data["scored"] == len(frames) == 5 and data["missing"] == data["invalid"] == data["unmatched"] == 0
    assert data["overall"]["rfs"] == 10.0 and data["overall"]["rfs_frame_mean"] == 10.0
    assert data["within_trust_region"] == 1.0
    assert set(data["per_category"]) == {f.category for f in frames}
    assert all(c["rfs"] == 10.0 and c["frames"] == 1 for c in data["per_category"].values())
    assert data["overall"]["ade_5s"] < 0.05  # 1 Hz text and spline upsampling: centimetres
    table = _score(truth.root, tmp_path / "p.jsonl").stdout
    assert "overall (mean of categories)" in table and "Interections" in table and "10.000" in table


def test_scores_match_the_metrics_module_for_imperfect_predictions(rated, tmp_path):
    truth, frames = rated
    rng = np.random.default_rng(0)
    records, expected, ades, cats = [], [], [], []
    for f in frames:
        top = f.preference[0][1][:20]
        pred = top + np.array([0.0, 1.0]) * rng.uniform(0.2, 2.5) + np.array([1.0, 0.0]) * rng.uniform(-3, 3)
        records.append({"key": f.key, "trajectory": pred.tolist()})
        trajectories = [t for _, t in f.preference]
        scores = [s for s, _ in f.preference]
        expected.append(rater_feedback_score(pred, trajectories, scores, f.speed_mps).score)
        ades.append(ade_at_horizons(pred, trajectories, scores))
        cats.append(f.category)
    data = json.loads(_score(truth.root, _write(tmp_path / "p.jsonl", records), "--format", "json").stdout)
    rfs = aggregate_by_category(expected, cats)
    assert data["overall"]["rfs"] == pytest.approx(rfs.overall, abs=1e-12)
    assert data["overall"]["rfs_frame_mean"] == pytest.approx(rfs.frame_mean, abs=1e-12)
    assert data["overall"]["ade_3s"] == pytest.approx(np.mean([a.ade_3s for a in ades]), abs=1e-12)
    assert data["overall"]["ade_5s"] == pytest.approx(np.mean([a.ade_5s for a in ades]), abs=1e-12)
    for name, value in rfs.per_category.items():
        assert data["per_category"][name]["rfs"] == pytest.approx(value, abs=1e-12)
    assert len(set(np.round(expected, 6))) > 1 and min(expected) < 10.0


def test_bad_predictions_are_counted_and_named(rated, tmp_path):
    truth, frames = rated
    top = frames[0].preference[0][1][:20].tolist()
    records = [
        {"key": frames[0].key, "trajectory": top},
        {"key": frames[0].key, "trajectory": top},  # duplicate
        {"key": frames[1].key, "text": "go left, then stop"},  # does not parse
        {"key": frames[2].key, "trajectory": [[1.0, 2.0]] * 7},  # neither 20 nor 5 points
        {"key": "wod_e2e/val/nope/10", "trajectory": top},  # no such rated frame
    ]
    result = _score(truth.root, _write(tmp_path / "p.jsonl", records), "--format", "json")
    data = json.loads(result.stdout)
    counts = (data["scored"], data["duplicates"], data["invalid"], data["unmatched"], data["missing"])
    assert counts == (1, 1, 2, 1, 2)  # missing: rated frames no line names
    assert frames[1].key in data["problems"]["invalid"] and "2 invalid" in result.stderr
    bad = CliRunner().invoke(
        app, ["score", str(_write(tmp_path / "x.jsonl", [{"key": "a/b/c/1"}])), "--root", str(truth.root)]
    )
    assert bad.exit_code == 1 and "no prediction names a rated frame" in bad.stderr
    (tmp_path / "y.jsonl").write_text("not json\n")
    bad = CliRunner().invoke(app, ["score", str(tmp_path / "y.jsonl"), "--root", str(truth.root)])
    assert bad.exit_code == 1 and "line 1" in bad.stderr


def test_without_dataset_the_only_reader_with_rated_trajectories_is_inferred(rated, tmp_path, monkeypatch):
    from poutine_label.plugins import READERS_GROUP, plugins
    from poutine_label.testing.distributions import install_distribution, uninstall

    truth, frames = rated
    path = _write(
        tmp_path / "p.jsonl", [{"key": frames[0].key, "trajectory": frames[0].preference[0][1][:20].tolist()}]
    )
    named = json.loads(_score(truth.root, path, "--dataset", "wod-e2e", "--format", "json").stdout)
    inferred = json.loads(_score(truth.root, path, "--format", "json").stdout)  # wod-e2e: the only one
    assert inferred == named and inferred["scored"] == 1

    def fails(expected: str) -> None:
        result = CliRunner().invoke(app, ["score", str(path), "--root", str(truth.root)])
        assert result.exit_code == 1 and expected in result.stderr and "Traceback" not in result.output
        assert "--dataset" in result.stderr

    # a second reader with rated trajectories: which one is for the user to say
    site = tmp_path / "site"
    source = "from poutine_label_wod_e2e import WodE2EReader\nclass Rated(WodE2EReader):\n    pass\n"
    install_distribution(
        site, "acme-rated", {READERS_GROUP: {"acme-rated": "acme_rated:Rated"}}, {"acme_rated": source}
    )
    try:
        fails("score: readers acme-rated, wod-e2e all have rated trajectories; name the dataset")
    finally:
        uninstall(site)
    # none: the core names no dataset of its own to fall back on
    monkeypatch.setenv("POUTINE_LABEL_PLUGINS", "poutine-label-covla")
    try:
        plugins(READERS_GROUP, refresh=True)
        fails("score: no installed reader has rated trajectories; name the dataset")
    finally:
        monkeypatch.delenv("POUTINE_LABEL_PLUGINS")
        plugins(READERS_GROUP, refresh=True)
