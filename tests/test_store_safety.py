"""Maintenance that cannot lose data, and a store that tells its own files from strangers.

``compact`` and ``--repair`` refuse (exit 3, naming the run) or wait while a run writes; parts of
another store and files reached through links are left out of the views and quarantined by
``--repair``; a broken ``poutine-store.json`` is rebuilt; a run record of the wrong types is a
broken record; a full disk is one line naming the store.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_store import caption
from test_store_integrity import one_line_store_error

from poutine_label.cli.main import app
from poutine_label.errors import StoreError
from poutine_label.store import CaptionStore, StoreWarning
from poutine_label.store import maintenance as maint
from poutine_label.store.layout import FORMAT_FILE
from poutine_label.store.locks import LockScope, acquire_run_locks, maintenance_lock
from poutine_label.store.tables import SCHEMAS

SCOPE = LockScope("c" * 24, {"dataset": "demo"})

# A run, in another process: its locks, its record `running`, a part written and one half written.
RUN = """
import os, sys, time
from poutine_label.store import CaptionStore
from poutine_label.store.locks import LockScope, acquire_run_locks
sys.path.insert(0, sys.argv[2])
from test_store import caption
store = CaptionStore.open(sys.argv[1])
locks = acquire_run_locks(store.root, [LockScope("c" * 24, {"dataset": "demo"})], 0, 1, {"run_id": "live-run"})
w = store.writer("live-run", flush_rows=1)
store.write_run({"run_id": "live-run", "status": "running", "pid": os.getpid(), "host": os.uname().nodename,
                 "locks": locks.paths})
w.add("captions", caption("b2:live-0", run_id="live-run"))
(store.root / "captions" / "live-run" / "part-000001.parquet.tmp").write_bytes(b"being written")
print("ready", flush=True)
sys.stdin.read()
"""


def two_part_store(root, run="r1"):
    store = CaptionStore.create(root)
    w = store.writer(run, flush_rows=1)
    for i in range(2):
        w.add("captions", caption(f"b2:{run}-{i}", f"demo/train/s0/{i}", run_id=run))
    w.close()
    store.write_run({"run_id": run, "status": "completed"})
    return store


@pytest.fixture
def live_run(tmp_path):
    store = two_part_store(tmp_path / "s")
    child = subprocess.Popen(
        [sys.executable, "-c", RUN, str(store.root), os.path.dirname(__file__)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    assert child.stdout is not None and child.stdout.readline().strip() == "ready"
    yield store, child
    if child.poll() is None:
        child.stdin.close()
        child.wait(timeout=30)


def test_compact_and_repair_refuse_while_a_run_writes_naming_it(live_run, runner):
    store, child = live_run
    temporary = store.root / "captions" / "live-run" / "part-000001.parquet.tmp"
    for args in (["store", "compact"], ["store", "check", "--repair"]):
        out = runner.invoke(app, [*args, "--store", str(store.root)])
        assert "run live-run" in one_line_store_error(out), out.stderr
        assert f"pid {child.pid}" in out.stderr and "--wait" in out.stderr
    assert temporary.read_bytes() == b"being written"  # the run's half-written part is untouched
    assert len(store.parts("captions")) == 3
    waited: dict = {}
    waiting = threading.Thread(
        target=lambda: waited.update(
            out=runner.invoke(app, ["store", "compact", "--wait", "--store", str(store.root)])
        )
    )
    waiting.start()
    time.sleep(1.5)
    assert waiting.is_alive()  # --wait: it waits for the run
    child.stdin.close()
    assert child.wait(timeout=30) == 0  # the run ends (its record says running: it died, for the store)
    waiting.join(timeout=60)
    assert waited["out"].exit_code == 0, waited["out"].output
    assert json.loads(waited["out"].stdout)["tables"]["captions"]["parts_after"] == 1
    assert CaptionStore.open(store.root).count("captions") == 3


def test_compact_waits_for_a_writer_with_wait(tmp_path):
    store = two_part_store(tmp_path / "s")
    writer = store.writer("audit-1")  # any writer holds the store lock shared (inspect audit, say)
    with pytest.raises(StoreError, match=r"a writer .* holds this store's lock"):
        maint.compact(store.root)
    threading.Timer(0.5, writer.close).start()
    started = time.monotonic()
    report = maint.compact(store.root, wait_s=30)
    assert time.monotonic() - started >= 0.4 and report.tables["captions"]["parts_after"] == 1


def test_a_writer_does_not_start_while_compaction_holds_the_store(tmp_path):
    store = two_part_store(tmp_path / "s")
    with maintenance_lock(store.root, "compact"):
        with pytest.raises(StoreError, match=r"`store compact` \(host .*, pid \d+\) is rewriting") as info:
            store.writer("late")
        assert "re-run" in (info.value.hint or "")
    store.writer("late").close()


def test_a_run_refuses_to_start_while_the_store_is_compacted(demo_dataset, tmp_path, runner, scripted_engine):
    store = CaptionStore.create(tmp_path / "s")
    args = ["run", "-d", "frames-jsonl", "--root", str(demo_dataset.root), "--engine", "scripted"]
    args += ["--model", "scripted-model", "--workers", "0", "--store", str(store.root)]
    with maintenance_lock(store.root, "compact"):
        out = runner.invoke(app, args)
    assert "`store compact`" in one_line_store_error(out) and not scripted_engine.CALLS
    assert not list((store.root / "runs").iterdir())  # refused before it wrote anything
    assert runner.invoke(app, args).exit_code == 0


def test_a_live_run_lock_alone_blocks_compaction(tmp_path):
    store = two_part_store(tmp_path / "s")
    with acquire_run_locks(store.root, [SCOPE], 0, 1, {"run_id": "r9"}) as locks:
        store.write_run({"run_id": "r9", "status": "running", "locks": locks.paths, "pid": os.getpid()})
        with pytest.raises(StoreError, match="run r9"):
            maint.compact(store.root)
    store.write_run({"run_id": "r9", "status": "completed"})
    assert maint.compact(store.root).tables["captions"]["parts_after"] == 1


def copy_part_from_another_store(tmp_path, into: CaptionStore):
    other = two_part_store(tmp_path / "other", run="r1")  # same run id and caption ids, older captions
    part = other.parts("captions")[0]
    target = into.root / "captions" / "r1" / "part-000100.parquet"
    shutil.copy(part, target)
    return target


def test_a_part_of_another_store_is_reported_left_out_and_quarantined(tmp_path, runner):
    store = two_part_store(tmp_path / "s")
    ids = sorted(r["caption_id"] for r in store.iter_captions())
    foreign = copy_part_from_another_store(tmp_path, store)
    legacy = store.root / "captions" / "old" / "part-000000.parquet"  # unstamped, a run this store never had
    legacy.parent.mkdir()
    pq.write_table(
        pa.Table.from_pylist([caption("b2:x", run_id="elsewhere")], schema=SCHEMAS["captions"]), legacy
    )
    opened = CaptionStore.open(store.root)
    with pytest.warns(StoreWarning, match="2 captions part.s. left out of the views"):
        assert sorted(r["caption_id"] for r in opened.iter_captions()) == ids
    kinds = {item["path"]: item["reason"] for item in opened.left_out["captions"]}
    assert "written by another store" in kinds["captions/r1/part-000100.parquet"]
    assert "run elsewhere, which has no record" in kinds["captions/old/part-000000.parquet"]
    checked = runner.invoke(app, ["store", "check", "--store", str(store.root)])
    assert "2 part(s) of another store" in one_line_store_error(checked)
    with pytest.raises(StoreError, match="not this store's"):
        maint.compact(store.root)  # it would launder them into this store's parts
    repaired = runner.invoke(app, ["store", "check", "--repair", "--store", str(store.root)])
    data = json.loads(repaired.stdout)
    assert repaired.exit_code == 0 and sorted(data["repaired"]["quarantined"]) == [
        "captions/old/part-000000.parquet",
        "captions/r1/part-000100.parquet",
    ]
    assert (
        not foreign.exists()
        and (store.root / data["repaired"]["quarantine"] / "captions/r1/part-000100.parquet").is_file()
    )
    assert CaptionStore.open(store.root).count("captions") == 2


def test_an_unstamped_part_of_a_known_run_is_this_stores(tmp_path):
    store = two_part_store(tmp_path / "s")
    old = store.root / "captions" / "r1" / "part-000050.parquet"
    pq.write_table(pa.Table.from_pylist([caption("b2:old", run_id="r1")], schema=SCHEMAS["captions"]), old)
    assert CaptionStore.open(store.root).count("captions") == 3 and maint.check(store.root)["ok"]


def test_links_in_the_store_are_left_out_and_their_targets_untouched(tmp_path, runner):
    store = two_part_store(tmp_path / "s")
    outside = two_part_store(tmp_path / "outside", run="x")
    (store.root / "captions" / "evil").symlink_to(outside.root / "captions" / "x", target_is_directory=True)
    (store.root / "captions" / "r1" / "part-000009.parquet").symlink_to(store.parts("captions")[0])
    stale = outside.root / "captions" / "x" / "part-000007.parquet.tmp"  # not the store's to clean
    stale.write_bytes(b"theirs")
    os.utime(stale, (time.time() - 3600, time.time() - 3600))
    opened = CaptionStore.open(store.root)
    with pytest.warns(StoreWarning, match="symbolic link"):
        assert opened.count("captions") == 2
    query = runner.invoke(  # the CLI says so too, one line per warning on stderr
        app,
        [
            "inspect",
            "sql",
            "SELECT count(*) AS n FROM captions",
            "--store",
            str(store.root),
            "--format",
            "json",
        ],
    )
    assert query.exit_code == 0, query.output
    assert json.loads(query.stdout) == [{"n": 2}]
    warned = [line for line in query.stderr.splitlines() if "left out of the views" in line]
    assert warned and all(line.startswith("warning: ") and "symbolic link" in line for line in warned)
    report = maint.check(store.root)
    assert not report["ok"] and sorted(item["path"] for item in report["linked"]) == [
        "captions/evil",
        "captions/r1/part-000009.parquet",
    ]
    assert maint.repair(store.root)["quarantined"] == ["captions/evil", "captions/r1/part-000009.parquet"]
    assert CaptionStore.open(outside.root).count("captions") == 2  # the link moved, not what it named
    assert stale.read_bytes() == b"theirs"
    assert maint.check(store.root)["ok"] and CaptionStore.open(store.root).count("captions") == 2


@pytest.mark.parametrize("damage", ["truncated", "garbage", "wrong_types"])
def test_a_broken_format_file_is_rebuilt_keeping_the_store_id(tmp_path, runner, damage):
    store = two_part_store(tmp_path / "s")
    meta_path = store.root / FORMAT_FILE
    text = meta_path.read_text()
    store_id = json.loads(text)["store_id"]
    broken = {
        "truncated": text[: text.index("created_by")],  # the id is still in the text
        "garbage": "\x00\xffnot json at all",  # the id comes from the parts' stamps
        "wrong_types": json.dumps({"format": "poutine-label caption store", "format_version": "1"}),
    }[damage]
    meta_path.write_text(broken)
    with pytest.raises(StoreError, match="unreadable store metadata") as info:
        CaptionStore.open(store.root)
    assert "store init --adopt" in (info.value.hint or "")
    assert "store init --adopt" in one_line_store_error(
        runner.invoke(app, ["store", "check", "--store", str(store.root)])
    )
    command = ["store", "init", "--adopt"] if damage != "garbage" else ["store", "check", "--repair"]
    fixed = runner.invoke(app, [*command, "--store", str(store.root)])
    assert fixed.exit_code == 0, fixed.output
    meta = json.loads(meta_path.read_text())
    assert meta["store_id"] == store_id and meta["format_version"] == 1
    reopened = CaptionStore.open(store.root)
    assert reopened.count("captions") == 2 and not reopened.left_out["captions"]  # its parts are its own
    (kept,) = (store.root / "quarantine").rglob(FORMAT_FILE)
    assert kept.read_text() == broken


@pytest.mark.parametrize(
    "fields",
    [
        {"count_captions": "6"},
        {"status": "done"},
        {"pid": True},
        {"config": "frames-jsonl"},
        {"run_id": "another"},
    ],
)
def test_a_run_record_of_the_wrong_types_is_broken(demo_dataset, tmp_path, runner, scripted_engine, fields):
    from test_audit_store import config

    from poutine_label.pipeline import run

    root = tmp_path / "store"
    run(config(demo_dataset, root))
    path = next((root / "runs").glob("*.json"))
    path.write_text(json.dumps({**json.loads(path.read_text()), **fields}))
    checked = runner.invoke(app, ["store", "check", "--store", str(root)])
    assert "1 broken run record(s)" in one_line_store_error(checked)
    assert 'frames-jsonl"' not in checked.stderr  # the reason names fields, not their values
    out = runner.invoke(app, ["inspect", "report", "--store", str(root), "--out", str(tmp_path / "report")])
    assert f"runs/{path.name}: broken run record" in one_line_store_error(out)
    repaired = runner.invoke(app, ["store", "check", "--repair", "--store", str(root)])
    assert repaired.exit_code == 0 and json.loads(repaired.stdout)["repaired"]["quarantined"] == [
        f"runs/{path.name}"
    ]
    assert (
        runner.invoke(
            app, ["inspect", "report", "--store", str(root), "--out", str(tmp_path / "r")]
        ).exit_code
        == 0
    )


def no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_full_disk_while_writing_a_run_record_keeps_the_old_one(tmp_path, monkeypatch):
    store = two_part_store(tmp_path / "s")
    path = store.root / "runs" / "r1.json"
    before = path.read_text()
    monkeypatch.setattr("poutine_label.store.diskio.os.fsync", no_space)
    with pytest.raises(
        StoreError, match=rf"^disk full writing {path}: free space on the file system holding"
    ):
        store.write_run({"run_id": "r1", "status": "failed"})
    monkeypatch.undo()
    assert path.read_text() == before and not list(store.root.rglob("*.tmp"))


def test_a_full_disk_during_compaction_changes_nothing(tmp_path, monkeypatch, runner):
    store = two_part_store(tmp_path / "s")
    parts = store.parts("captions")
    monkeypatch.setattr("poutine_label.store.compaction.os.fsync", no_space)
    out = runner.invoke(app, ["store", "compact", "--store", str(store.root)])
    assert "disk full writing" in one_line_store_error(out) and str(store.root) in out.stderr
    monkeypatch.undo()
    assert store.parts("captions") == parts and not list(store.root.rglob("*.tmp"))
    assert not list(store.root.glob("compaction-*.json")) and maint.check(store.root)["ok"]
    assert CaptionStore.open(store.root).count("captions") == 2


def _create_at_once(root: str, barrier: Any, out: Any) -> None:
    barrier.wait()
    try:
        out.put(("ok", CaptionStore.open(root, create=True).store_id))
    except Exception as exc:  # reported to the test, which names it
        out.put(("error", f"{type(exc).__name__}: {exc}"))


def test_processes_creating_one_store_at_once_make_one_store_with_one_id(tmp_path):
    """Shards of an array job start together on a new --store: every one opens the same store
    (none sees another's half-written format file as "files but no poutine-store.json"), and all
    stamp their parts with one id (two ids would make one shard's parts foreign)."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    n = 6
    for attempt in range(3):
        root = tmp_path / f"new-{attempt}" / "store"
        barrier, out = ctx.Barrier(n), ctx.Queue()
        procs = [ctx.Process(target=_create_at_once, args=(str(root), barrier, out)) for _ in range(n)]
        for proc in procs:
            proc.start()
        results = [out.get(timeout=120) for _ in procs]
        for proc in procs:
            proc.join(timeout=60)
        assert all(kind == "ok" for kind, _ in results), results
        assert len({store_id for _, store_id in results}) == 1 and results[0][1]
        assert CaptionStore.open(root).store_id == results[0][1]


def test_a_folder_of_other_files_is_no_store_and_gets_no_locks_folder(tmp_path):
    folder = tmp_path / "home"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(StoreError, match=r"holds files but no poutine-store\.json"):
        CaptionStore.open(folder, create=True)
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"]
