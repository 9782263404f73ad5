"""The store tells the truth about itself: bad parts and run records are refused (exit 3, one line),
``store check --repair`` quarantines them, temporaries of killed writers are cleaned, folders that
are not stores are not adopted, a caption's checks share its flush, and a row the store cannot
take is named instead of costing the others."""

from __future__ import annotations

import errno
import json
import math
import os
import time

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_audit_store import config
from test_store import caption

from poutine_label.audit.flags import audit_store, check_rows, unaudited_count
from poutine_label.audit.rules import RULES
from poutine_label.cli.main import app
from poutine_label.errors import StoreError
from poutine_label.pipeline import run
from poutine_label.store import CaptionStore
from poutine_label.store import maintenance as maint
from poutine_label.store.integrity import STALE_TMP_S
from poutine_label.store.layout import FORMAT_FILE
from poutine_label.store.tables import SCHEMAS
from poutine_label.store.writer import REASON_STORE_WRITE


@pytest.fixture
def store_dir(demo_dataset, tmp_path, scripted_engine):
    """A real store: 6 captions with their checks, frames and a run record."""
    root = tmp_path / "store"
    run(config(demo_dataset, root))
    return root


def one_line_store_error(result) -> str:
    """The stderr of a command that failed on the store: exit 3, one message line, one next step."""
    assert result.exit_code == 3, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 2, result.stderr
    assert lines[0].startswith("error (store): ") and lines[1].startswith("  next step: ")
    return result.stderr


def bad_caption_part(root, kind: str):
    """A part under captions/ whose schema differs from the table's."""
    row = caption("b2:intruder", "demo/train/x/0", run_id="bad")
    table = pa.Table.from_pylist([row], schema=SCHEMAS["captions"])
    if kind == "caption_id_int64":
        table = table.set_column(0, "caption_id", pa.array([7], pa.int64()))
    elif kind == "extra_column":
        table = table.append_column("surprise", pa.array(["x"]))
    elif kind == "explanation_int":
        i = table.schema.get_field_index("explanation")
        table = table.set_column(i, "explanation", pa.array([7], pa.int64()))
    path = root / "captions" / "bad" / "part-000000.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(table, path)
    return path


def corrupt(path, how: str) -> None:
    data = path.read_bytes()
    if how == "zero":
        path.write_bytes(b"")
    elif how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "pages":  # valid footer, garbage data pages
        footer = int.from_bytes(data[-8:-4], "little")
        body = len(data) - 8 - footer
        path.write_bytes(data[:4] + b"\xab" * (body - 4) + data[body:])


def test_a_part_of_the_table_schema_passes(store_dir):
    report = maint.check(store_dir)
    assert report["ok"] and report["rows"]["captions"] == 6 and not report["schema"]


@pytest.mark.parametrize("kind", ["caption_id_int64", "extra_column", "explanation_int"])
def test_a_part_with_another_schema_is_refused_everywhere(store_dir, runner, kind):
    bad = bad_caption_part(store_dir, kind)
    store = CaptionStore.open(store_dir)
    for read in (store.connect, store.caption_ids, lambda: list(store.iter_captions())):
        with pytest.raises(StoreError, match=r"captions/bad/part-000000\.parquet: schema") as info:
            read()
        assert "store check --repair" in info.value.hint
    report = maint.check(store_dir)
    assert not report["ok"] and report["schema"][0]["part"] == "captions/bad/part-000000.parquet"
    expected = {"caption_id_int64": "'caption_id' is int64", "extra_column": "extra column 'surprise'"}
    assert expected.get(kind, "'explanation' is int64, expected string") in report["schema"][0]["reason"]

    checked = runner.invoke(app, ["store", "check", "--store", str(store_dir)])
    assert "1 part(s) with another schema" in one_line_store_error(checked)
    assert json.loads(checked.stdout)["schema"][0]["part"].startswith("captions/bad/")
    for args in (
        ["inspect", "summary", "--store", str(store_dir)],
        ["inspect", "sql", "SELECT count(*) FROM captions", "--store", str(store_dir)],
        ["export", "sft", "--store", str(store_dir), "--out", str(store_dir.parent / "out")],
        ["store", "compact", "--store", str(store_dir)],
    ):
        assert "captions/bad/part-000000.parquet" in one_line_store_error(runner.invoke(app, args))

    repaired = runner.invoke(app, ["store", "check", "--repair", "--store", str(store_dir)])
    assert repaired.exit_code == 0, repaired.output
    data = json.loads(repaired.stdout)
    assert data["ok"] and data["repaired"]["quarantined"] == ["captions/bad/part-000000.parquet"]
    assert (store_dir / data["repaired"]["quarantine"] / "captions/bad/part-000000.parquet").is_file()
    assert not bad.exists() and not bad.parent.exists()
    summary = runner.invoke(app, ["inspect", "summary", "--store", str(store_dir), "--format", "json"])
    assert summary.exit_code == 0 and json.loads(summary.stdout)["captions"] == 6  # the intruder is out


@pytest.mark.parametrize("how", ["zero", "truncated"])
def test_an_unreadable_part_is_exit_3_with_one_line(store_dir, runner, how):
    part = CaptionStore.open(store_dir).parts("captions")[0]
    corrupt(part, how)
    report = maint.check(store_dir)
    assert not report["ok"] and len(report["unreadable"]) == 1
    assert ("0 bytes" in report["unreadable"][0]["reason"]) == (how == "zero")
    for args in (
        ["store", "check", "--store", str(store_dir)],
        ["inspect", "summary", "--store", str(store_dir)],
        ["inspect", "audit", "--store", str(store_dir)],
        ["export", "sft", "--store", str(store_dir), "--out", str(store_dir.parent / "out")],
    ):
        assert "unreadable" in one_line_store_error(runner.invoke(app, args))
    assert runner.invoke(app, ["store", "check", "--repair", "--store", str(store_dir)]).exit_code == 0
    assert CaptionStore.open(store_dir).count("captions") == 0  # the one part held all 6


def test_garbage_data_pages_behind_a_valid_footer_are_a_store_error(store_dir, runner):
    part = CaptionStore.open(store_dir).parts("captions")[0]
    corrupt(part, "pages")
    assert maint.check(store_dir)["ok"]  # footers only: this needs a read to show
    for args in (
        ["inspect", "summary", "--store", str(store_dir)],
        ["inspect", "sql", "SELECT explanation FROM captions", "--store", str(store_dir)],
    ):
        assert "store check --deep" in one_line_store_error(runner.invoke(app, args))
    deep = runner.invoke(app, ["store", "check", "--deep", "--store", str(store_dir)])
    assert "1 unreadable part(s)" in one_line_store_error(deep)
    assert json.loads(deep.stdout)["unreadable"][0]["part"] == str(part.relative_to(store_dir))
    fixed = runner.invoke(app, ["store", "check", "--deep", "--repair", "--store", str(store_dir)])
    assert fixed.exit_code == 0 and json.loads(fixed.stdout)["repaired"]["quarantined"]
    assert runner.invoke(app, ["inspect", "summary", "--store", str(store_dir)]).exit_code == 0


@pytest.mark.parametrize("text", ["{not json", "[1, 2]"])
def test_a_broken_run_record_is_refused_and_quarantined(store_dir, runner, text):
    (store_dir / "runs" / "zz-broken.json").write_text(text)
    with pytest.raises(StoreError, match=r"runs/zz-broken\.json: broken run record"):
        CaptionStore.open(store_dir).connect()
    checked = runner.invoke(app, ["store", "check", "--store", str(store_dir)])
    assert "1 broken run record(s)" in one_line_store_error(checked)
    for args in (
        ["inspect", "summary", "--store", str(store_dir)],
        ["export", "sft", "--store", str(store_dir), "--out", str(store_dir.parent / "out")],
    ):
        assert "zz-broken.json" in one_line_store_error(runner.invoke(app, args))
    repaired = runner.invoke(app, ["store", "check", "--repair", "--store", str(store_dir)])
    data = json.loads(repaired.stdout)
    assert repaired.exit_code == 0 and data["repaired"]["quarantined"] == ["runs/zz-broken.json"]
    assert CaptionStore.open(store_dir).count("runs") == 1


def test_temporaries_of_a_killed_writer_are_reported_and_cleaned(tmp_path, runner):
    store = CaptionStore.create(tmp_path / "s")
    w = store.writer("r1")
    w.add("captions", caption("b2:1"))
    w.close()
    stale = store.root / "captions" / "r1" / "part-000001.parquet.tmp"
    fresh = store.root / "captions" / "r9" / "part-000000.parquet.tmp"
    for path in (stale, fresh):
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(b"half a part")
    old = time.time() - STALE_TMP_S - 60
    os.utime(stale, (old, old))
    report = maint.check(store.root)
    assert not report["ok"] and report["stale_temporaries"] == ["captions/r1/part-000001.parquet.tmp"]
    assert len(report["temporaries"]) == 2  # a fresh one may belong to a live writer: listed only
    assert "temporaries left by a killed writer" in one_line_store_error(
        runner.invoke(app, ["store", "check", "--store", str(store.root)])
    )
    store.writer("r2").close()  # the next run deletes the stale one
    assert not stale.exists() and fresh.exists() and maint.check(store.root)["ok"]
    fresh.write_bytes(b"again")
    assert maint.compact(store.root).removed_temporaries == 0  # a fresh one may be an old version's writer's
    assert fresh.exists()
    os.utime(fresh, (old, old))
    repaired = maint.repair(store.root)  # quarantined, not deleted: it might hold the only copy of rows
    assert repaired["quarantined_temporaries"] == ["captions/r9/part-000000.parquet.tmp"]
    assert (
        store.root / repaired["quarantine"] / "captions/r9/part-000000.parquet.tmp"
    ).read_bytes() == b"again"
    assert not maint.temporaries(store.root) and store.count("captions") == 1


def test_run_refuses_a_folder_that_is_not_a_store(demo_dataset, tmp_path, runner, scripted_engine):
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "holiday.jpg").write_bytes(b"jpeg")
    args = ["run", "-d", "frames-jsonl", "--root", str(demo_dataset.root), "--engine", "scripted"]
    args += ["--model", "scripted-model", "--workers", "0", "--store", str(folder)]
    out = runner.invoke(app, args)
    assert "holds files but no poutine-store.json: not a caption store" in one_line_store_error(out)
    assert sorted(p.name for p in folder.iterdir()) == ["holiday.jpg"]
    assert not scripted_engine.CALLS
    empty = tmp_path / "empty"
    empty.mkdir()
    assert CaptionStore.open(empty, create=True).root == empty  # an empty folder is fine


def test_a_store_that_lost_its_format_file_is_refused_then_adopted(store_dir, runner):
    (store_dir / FORMAT_FILE).unlink()
    with pytest.raises(StoreError, match="not a caption store") as info:
        CaptionStore.open(store_dir, create=True)
    assert "store init --adopt" in info.value.hint
    refused = runner.invoke(app, ["store", "init", "--store", str(store_dir)])
    assert "not a caption store" in one_line_store_error(refused)
    adopted = runner.invoke(app, ["store", "init", "--adopt", "--store", str(store_dir)])
    assert adopted.exit_code == 0, adopted.output
    assert json.loads(adopted.stdout)["check"]["ok"]
    assert CaptionStore.open(store_dir).count("captions") == 6


def test_adopt_refuses_a_folder_with_other_files(store_dir, runner):
    (store_dir / FORMAT_FILE).unlink()
    (store_dir / "captions" / "notes.txt").write_text("mine")
    out = runner.invoke(app, ["store", "init", "--adopt", "--store", str(store_dir)])
    assert "captions/notes.txt" in one_line_store_error(out)
    assert not (store_dir / FORMAT_FILE).exists()


def test_store_init_creates_an_empty_store(tmp_path, runner):
    out = runner.invoke(app, ["store", "init", "--store", str(tmp_path / "new")])
    assert out.exit_code == 0, out.output
    assert CaptionStore.open(tmp_path / "new").count("captions") == 0


def test_a_captions_checks_land_in_its_flush(tmp_path):
    store = CaptionStore.create(tmp_path / "s")
    w = store.writer("r1", flush_rows=4)  # 6 checks per caption: without groups, they would split
    for i in range(3):
        row = caption(f"b2:{i}", f"demo/train/s0/{i}")
        with w.group():
            assert w.add("captions", row)
            w.add_many("checks", check_rows(row, "r1"))
        assert w.pending() == 0  # the group ended with a flush
    w.close()
    parts = store.parts("checks")
    assert len(parts) == 3
    for i, part in enumerate(parts):
        table = pq.read_table(part)
        assert table.column("caption_id").to_pylist() == [f"b2:{i}"] * len(RULES)


def test_a_run_writes_each_captions_checks_with_it(demo_dataset, tmp_path, scripted_engine):
    root = tmp_path / "s"
    run(config(demo_dataset, root, flush_rows=1))
    store = CaptionStore.open(root)
    for part in store.parts("checks"):
        ids = pq.read_table(part).column("caption_id").to_pylist()
        assert len(ids) % len(RULES) == 0
        assert all(ids.count(cid) == len(RULES) for cid in set(ids))


def test_an_incomplete_audit_is_repaired_by_inspect_audit(tmp_path, runner):
    store = CaptionStore.create(tmp_path / "s")
    w = store.writer("r1")
    rows = [caption("b2:whole"), caption("b2:half", "demo/train/s0/1")]
    w.add_many("captions", rows)
    w.add_many("checks", check_rows(rows[0], "r1"))
    w.add_many("checks", check_rows(rows[1], "r1")[:2])  # a crash kept 2 of its 6 checks
    w.close()
    assert unaudited_count(store) == 1
    summary = runner.invoke(app, ["inspect", "summary", "--store", str(store.root), "--format", "json"])
    assert json.loads(summary.stdout)["audit"]["stale"] == 1
    report = audit_store(store)
    assert report.audited == 1 and report.already_current == 1
    con = store.connect()
    counts = dict(con.execute("SELECT caption_id, count(*) FROM checks GROUP BY 1").fetchall())
    assert counts == {"b2:whole": len(RULES), "b2:half": len(RULES)}
    assert unaudited_count(store) == 0


def test_rows_the_store_cannot_take_are_named_and_the_rest_stored(tmp_path):
    store = CaptionStore.create(tmp_path / "s")
    w = store.writer("r1", flush_rows=100)
    w.add("captions", caption("b2:good"))
    w.add("captions", caption("b2:huge-index", "demo/train/s0/1", frame_index=2**40))
    w.add("captions", caption("b2:list-text", "demo/train/s0/2", explanation=["not", "text"]))
    w.add("captions", caption("b2:nan", "demo/train/s0/3", speed_mps=math.nan))
    w.add("frames", {"frame_key": "demo/train/s0/9", "frame_index": 2**40, "status": "queued"})
    w.add("frames", {"frame_key": "demo/train/s0/8", "frame_index": 8, "status": "queued"})
    w.close()
    rejected = {(r.table, r.key): r.reason for r in w.rejected}
    assert set(rejected) == {
        ("captions", "b2:huge-index"),
        ("captions", "b2:list-text"),
        ("frames", "demo/train/s0/9"),
    }
    assert rejected[("captions", "b2:huge-index")].startswith("column 'frame_index': ")
    assert rejected[("captions", "b2:list-text")].startswith("column 'explanation': ")
    con = store.connect()
    assert sorted(r[0] for r in con.execute("SELECT caption_id FROM captions").fetchall()) == [
        "b2:good",
        "b2:nan",
    ]
    failures = con.execute("SELECT caption_id, reason, detail, raw_text FROM failures ORDER BY 1").fetchall()
    assert [(f[0], f[1], f[3]) for f in failures] == [
        ("b2:huge-index", REASON_STORE_WRITE, "{}"),
        ("b2:list-text", REASON_STORE_WRITE, "{}"),
    ]
    assert "frame_index" in failures[0][2]
    assert con.execute("SELECT frame_key FROM frames").fetchall() == [("demo/train/s0/8",)]
    assert store.done_ids() == {"b2:good", "b2:nan", "b2:huge-index", "b2:list-text"}


def test_a_full_disk_is_one_store_error_that_keeps_the_rows_and_leaves_no_partial_file(tmp_path, monkeypatch):
    store = CaptionStore.create(tmp_path / "s")
    w = store.writer("r1")
    w.add("captions", caption("b2:1"))

    def full(table, where, **kwargs):
        where.write(b"PAR1 half a part")
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr("poutine_label.store.writer.pq.write_table", full)
        with pytest.raises(StoreError) as info:
            w.flush()
    message = str(info.value)
    assert message.startswith(f"disk full writing {store.root}/captions/r1/part-000000.parquet: ")
    assert f"free space on the file system holding {store.root}" in message
    assert "kept in memory" in message and "df -h" in (info.value.hint or "")
    assert w.pending() == 1 and not w.rejected  # kept for the next flush
    assert not list(store.root.rglob("*.tmp")) and not store.parts("captions")
    w.close()  # the disk has room again
    assert store.count("captions") == 1
