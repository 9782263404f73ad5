"""A run end to end with a scripted engine: captions, failures, retries, resume, engine errors."""

from __future__ import annotations

import json
import shutil

import pytest

from poutine_label.answers import RetryPolicy
from poutine_label.errors import DatasetError, EngineError
from poutine_label.pipeline import RunConfig, run
from poutine_label.plugins import SamplingParams
from poutine_label.store import CaptionStore


def config(dataset, store, **over):
    base = dict(
        dataset="frames-jsonl", root=dataset.root, store=store, engine="scripted", model="scripted-model"
    )
    base.update(over)
    return RunConfig(**base)


def test_run_stores_valid_captions_and_a_second_run_adds_nothing(demo_dataset, tmp_path, scripted_engine):
    store_dir = tmp_path / "store"
    report = run(config(demo_dataset, store_dir))
    assert report.status == "completed"
    assert (report.captions, report.failures, report.skipped) == (6, 0, 2)
    store = CaptionStore.open(store_dir)
    con = store.connect()
    assert con.execute("SELECT count(DISTINCT frame_key) FROM captions").fetchone()[0] == 6
    skipped = con.execute("SELECT reason FROM frames WHERE status = 'skipped'").fetchall()
    assert len(skipped) == 2 and "no ground-truth future" in skipped[0][0]
    row = next(store.iter_captions())
    assert row["engine"] == "scripted" and row["prompt_hash"].startswith("b2:") and row["attempts"] == 1
    assert len(row["images"]) == 9 and row["past"] and row["future"]
    calls = len(scripted_engine.CALLS)
    again = run(config(demo_dataset, store_dir))
    assert (again.captions, again.already_done) == (0, 6)
    assert len(scripted_engine.CALLS) == calls, "a finished run must not call the engine again"
    assert store.count("captions") == 6
    runs = con = CaptionStore.open(store_dir).connect().execute("SELECT status FROM runs").fetchall()
    assert sorted(r[0] for r in runs) == ["completed", "completed"]


def test_bad_answers_are_retried_then_kept_as_failures_with_raw_text(demo_dataset, tmp_path, scripted_engine):
    store_dir = tmp_path / "store"
    report = run(
        config(demo_dataset, store_dir, engine_options={"mode": "garbage"}, retry=RetryPolicy(3, 0.3))
    )
    assert (report.captions, report.failures) == (0, 6)
    temps = sorted({t for _, t in scripted_engine.CALLS})
    assert temps == pytest.approx([0.0, 0.3, 0.6])
    con = CaptionStore.open(store_dir).connect()
    rows = con.execute("SELECT reason, raw_text, attempts, history FROM failures").fetchall()
    assert len(rows) == 6
    assert all(r[0] == "invalid_json" and r[1] == "not json at all" and r[2] == 3 for r in rows)
    assert rows[0][3] == ["invalid_json"] * 3
    assert con.execute("SELECT count(*) FROM captions").fetchone()[0] == 0
    # a second identical run adds nothing; --redo failed asks again
    assert run(config(demo_dataset, store_dir, engine_options={"mode": "garbage"})).failures == 0
    redo = run(config(demo_dataset, store_dir, redo=frozenset({"failed"})))
    assert redo.captions == 6
    con = CaptionStore.open(store_dir).connect()
    assert con.execute("SELECT count(*) FROM failures").fetchone()[0] == 0  # resolved
    assert con.execute("SELECT count(*) FROM failure_log").fetchone()[0] == 6  # history kept


def test_a_retry_that_succeeds_is_a_caption_with_its_attempt_count(demo_dataset, tmp_path, scripted_engine):
    report = run(config(demo_dataset, tmp_path / "s", engine_options={"mode": "flaky"}))
    assert (report.captions, report.failures) == (6, 0)
    rows = (
        CaptionStore.open(tmp_path / "s")
        .connect()
        .execute("SELECT DISTINCT attempts FROM captions")
        .fetchall()
    )
    assert rows == [(2,)]


def test_truncated_answers_are_failures(demo_dataset, tmp_path, scripted_engine):
    report = run(
        config(demo_dataset, tmp_path / "s", engine_options={"mode": "length"}, retry=RetryPolicy(1))
    )
    assert report.failures == 6
    reasons = (
        CaptionStore.open(tmp_path / "s").connect().execute("SELECT DISTINCT reason FROM failures").fetchall()
    )
    assert reasons == [("length",)]


def test_an_engine_error_mid_run_keeps_finished_captions_and_resumes(demo_dataset, tmp_path, scripted_engine):
    store_dir = tmp_path / "store"
    with pytest.raises(EngineError):
        run(config(demo_dataset, store_dir, max_in_flight=2, engine_options={"fail_after": "4"}))
    store = CaptionStore.open(store_dir)
    assert store.count("captions") == 4
    status = store.connect().execute("SELECT status, error FROM runs").fetchall()
    assert status[0][0] == "failed" and "scripted engine failure" in status[0][1]
    report = run(config(demo_dataset, store_dir, max_in_flight=2))
    assert (report.captions, report.already_done) == (2, 4)
    assert CaptionStore.open(store_dir).count("captions") == 6


def test_changed_sampling_gives_new_ids_that_live_beside_the_old(demo_dataset, tmp_path, scripted_engine):
    store_dir = tmp_path / "store"
    run(config(demo_dataset, store_dir))
    report = run(config(demo_dataset, store_dir, sampling=SamplingParams(temperature=0.5)))
    assert report.captions == 6
    con = CaptionStore.open(store_dir).connect()
    assert con.execute("SELECT count(*), count(DISTINCT frame_key) FROM captions").fetchone() == (12, 6)
    assert con.execute("SELECT count(DISTINCT sampling_json) FROM captions").fetchone()[0] == 2


def test_bad_input_is_reported_and_skipped_or_fatal_under_strict(demo_dataset, tmp_path, scripted_engine):
    root = tmp_path / "ds"
    shutil.copytree(demo_dataset.root, root)
    lines = (root / "frames.jsonl").read_text().splitlines()
    lines[0] = lines[0][:20]
    (root / "frames.jsonl").write_text("\n".join(lines) + "\n")
    ds = type(demo_dataset)(root, demo_dataset.records)
    report = run(config(ds, tmp_path / "s"))
    assert (report.bad_input, report.captions) == (1, 5)
    row = (
        CaptionStore.open(tmp_path / "s")
        .connect()
        .execute("SELECT source, reason FROM frames WHERE status = 'bad_input'")
        .fetchone()
    )
    assert row[0].endswith("frames.jsonl [line 1]") and "invalid JSON" in row[1]
    with pytest.raises(DatasetError, match=r"frames.jsonl \[line 1\]"):
        run(config(ds, tmp_path / "s2", strict=True))


def test_run_record_has_provenance(demo_dataset, tmp_path, scripted_engine):
    report = run(config(demo_dataset, tmp_path / "s"))
    record = json.loads((tmp_path / "s" / "runs" / f"{report.run_id}.json").read_text())
    assert record["config"]["engine"] == "scripted" and record["versions"]["poutine-label"]
    assert record["count_captions"] == 6 and record["status"] == "completed" and record["host"]


def test_a_full_disk_at_the_last_flush_fails_the_run_with_its_record_and_a_rerun_completes(
    demo_dataset, tmp_path, scripted_engine, monkeypatch
):
    """The store refuses the final flush (ENOSPC): the run still closes its engine and writes its
    record (`failed`, naming the full disk), raises the one-line store error, and the rows it could
    not write are to do again."""
    import errno

    from poutine_label.errors import StoreError

    store_dir = tmp_path / "store"

    def full(table, where, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr("poutine_label.store.writer.pq.write_table", full)
        with pytest.raises(StoreError, match="disk full writing"):
            run(config(demo_dataset, store_dir))
    store = CaptionStore.open(store_dir)
    assert store.count("captions") == 0
    status, error = store.connect().execute("SELECT status, error FROM runs").fetchone()
    assert status == "failed" and "disk full writing" in error
    report = run(config(demo_dataset, store_dir))
    assert (report.status, report.captions, report.already_done) == ("completed", 6, 0)
