"""``bench/bench_scale.py`` builds stores that the commands read like any store a run wrote."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from bench.bench_scale import SCENARIO_FRAMES, build_store, label
from poutine_label.cli.main import app
from poutine_label.store import CaptionStore


def test_a_scaled_store_exports_and_inspects_with_no_other_argument(tmp_path):
    n = 3 * SCENARIO_FRAMES
    data, root = build_store(tmp_path, n, shards=2)
    assert (data, root) == (tmp_path / f"data-{label(n)}", tmp_path / f"store-{label(n)}")
    assert len((data / "frames.jsonl").read_text(encoding="utf-8").splitlines()) == n
    assert len(list((data / "images").iterdir())) < n  # frames share their images
    con = CaptionStore.open(root).connect()
    assert con.execute("SELECT count(*), count(DISTINCT caption_id) FROM current_captions").fetchone() == (
        n,
        n,
    )
    flags = con.execute("SELECT count(*) FROM flags").fetchone()[0]
    assert flags > 0 and con.execute("SELECT count(*) FROM runs").fetchone()[0] == 2

    runner = CliRunner()
    exported = runner.invoke(app, ["export", "sft", "--store", str(root), "--out", str(tmp_path / "x")])
    assert exported.exit_code == 0, exported.output
    summary = json.loads(exported.stdout)
    assert summary["frames_captioned"] == n and summary["cot"] > 0 and summary["captions_stale"] == 0
    listed = runner.invoke(app, ["inspect", "flags", "--store", str(root), "--format", "json"])
    assert listed.exit_code == 0 and json.loads(listed.stdout)["total"] == flags
    for command in ("summary", "sample"):
        assert runner.invoke(app, ["inspect", command, "--store", str(root)]).exit_code == 0
    assert build_store(tmp_path, n, shards=2) == (data, root)  # built once
