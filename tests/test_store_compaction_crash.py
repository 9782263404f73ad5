"""A compaction killed at any of its steps loses no row and shows none twice: before repair (readers
use one side of the pending journal), after ``store check --repair``, and after compacting again.

Each case kills a real process (``os._exit``, no clean-up) at one named step of
``poutine_label.store.compaction`` (:func:`compaction._step`), on a store of 200 captions with
failures, frames and audit checks in many small parts.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from review_fixtures import review
from test_store import caption
from typer.testing import CliRunner

from poutine_label.audit.flags import check_rows
from poutine_label.cli.main import app
from poutine_label.review.records import review_row
from poutine_label.store import CaptionStore, compaction
from poutine_label.store import maintenance as maint
from poutine_label.store.layout import TABLES

STEPS = (
    "tmp_written",
    "tmp_synced",
    "journal_written",
    "renamed",
    "verified",
    "committed",
    "old_deleted",
    "journal_removed",
)
TARGET_ROWS = 70
CRASHED = 77

CHILD = f"""
import os, sys
from collections import Counter
from poutine_label.store import compaction, maintenance
target, nth = sys.argv[2], int(sys.argv[3])
seen = Counter()
def crash(name):
    seen[name] += 1
    if name == target and seen[name] == nth:
        os._exit({CRASHED})
compaction._step = crash
maintenance.compact(sys.argv[1], target_rows={TARGET_ROWS})
"""


def build_store(root: Path) -> CaptionStore:
    store = CaptionStore.create(root)
    for run in ("r1", "r2"):
        w = store.writer(run, flush_rows=30)
        for i in range(100):
            row = caption(f"b2:{run}-{i}", f"demo/train/{run}/{i}", run_id=run)
            with w.group():
                w.add("captions", row)
                if i % 4 == 0:
                    w.add_many("checks", check_rows(row, f"a-{run}"))
            if i % 10 == 0:
                failed = {k: row[k] for k in ("caption_id", "frame_key", "dataset", "split", "run_id")}
                w.add(
                    "failures",
                    {**failed, "caption_id": f"b2:{run}-f{i}", "reason": "schema", "raw_text": "{"},
                )
            w.add("frames", {"frame_key": row["frame_key"], "status": "queued", "run_id": run})
            if i % 20 == 0:  # a reviewer's verdict, one part each (as `poutine-label review` writes them)
                w.add("reviews", review_row(review(row["caption_id"], "alice", i, session_id=run)))
                w.flush()
        w.close()
        store.write_run({"run_id": run, "status": "completed"})
    return store


def snapshot(root: Path) -> dict:
    """What readers see, and how many rows the parts they read hold (a row read twice shows here)."""
    store = CaptionStore.open(root)
    con = store.connect()
    seen = {
        view: con.execute(f"SELECT count(*) FROM {view}").fetchone()[0]
        for view in ("captions", "failure_log", "failures", "frames", "checks", "flags", "review_log")
    }
    seen["caption_ids"] = sorted(r[0] for r in con.execute("SELECT caption_id FROM captions").fetchall())
    seen["rows"] = {t: sum(pq.read_metadata(p).num_rows for p in store.good_parts(t)) for t in TABLES}
    return seen


def summary(root: Path) -> dict:
    """``inspect summary --format json`` (counts, rates, the audit's judged checks per rule)."""
    out = CliRunner().invoke(app, ["inspect", "summary", "--store", str(root), "--format", "json"])
    assert out.exit_code == 0, out.output
    return json.loads(out.stdout)


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    root = tmp_path_factory.mktemp("compaction") / "store"
    build_store(root)
    return root


@pytest.fixture(scope="module")
def step_counts(template, tmp_path_factory):
    """How often each step happens in a whole compaction of the template (a dry run)."""
    root = tmp_path_factory.mktemp("dry") / "store"
    shutil.copytree(template, root)
    seen: Counter[str] = Counter()
    original = compaction._step
    compaction._step = lambda name: seen.update([name])
    try:
        maint.compact(root, target_rows=TARGET_ROWS)
    finally:
        compaction._step = original
    return seen


def test_the_steps_are_all_taken(step_counts):
    assert set(step_counts) == set(STEPS)
    assert step_counts["journal_written"] == len(TABLES) and step_counts["renamed"] > len(TABLES)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["first", "last"])
@pytest.mark.parametrize("step", STEPS)
def test_a_compaction_killed_at_any_step_loses_nothing_and_counts_nothing_twice(
    template, step_counts, tmp_path, monkeypatch, step, which
):
    monkeypatch.setenv("NO_COLOR", "1")
    root = tmp_path / "store"
    shutil.copytree(template, root)
    before = snapshot(root)
    assert before["captions"] == 200 and before["failure_log"] == 20 and before["checks"] == 300
    summary_before = summary(root)
    assert summary_before["captions"] == 200 and summary_before["audit"]["audited"] == 50
    nth = 1 if which == "first" else step_counts[step]
    child = subprocess.run(
        [sys.executable, "-c", CHILD, str(root), step, str(nth)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
        timeout=120,
    )
    assert child.returncode == CRASHED, child.stderr

    assert snapshot(root) == before  # a plain read, the compaction still pending
    assert summary(root) == summary_before

    repaired = CliRunner().invoke(app, ["store", "check", "--repair", "--store", str(root)])
    assert repaired.exit_code == 0, repaired.output
    report = json.loads(repaired.stdout)
    assert report["ok"] and not report["repaired"]["journals_unresolved"]
    assert snapshot(root) == before and summary(root) == summary_before
    quarantined = [p for p in (root / "quarantine").rglob("*.parquet*") if p.is_file()]
    for path in quarantined:  # only copies of rows the store still has
        assert "compact-" in str(path)
        ids = set(pq.read_table(path, columns=["caption_id"]).column(0).to_pylist())
        assert ids <= set(before["caption_ids"]) | {
            f"b2:{r}-f{i}" for r in ("r1", "r2") for i in range(0, 100, 10)
        }

    maint.compact(root, target_rows=TARGET_ROWS)  # and it compacts as if nothing had happened
    assert snapshot(root) == before and maint.check(root)["ok"]
    assert len(CaptionStore.open(root).parts("captions")) == 3
