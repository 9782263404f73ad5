"""One writer per frame set (store/locks.py): shard locks, other counts, dead runs, `store check`."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from poutine_label.cli.main import app
from poutine_label.errors import StoreError
from poutine_label.pipeline import RunConfig
from poutine_label.pipeline.runner import CaptionRun
from poutine_label.store import CaptionStore
from poutine_label.store.locks import CRASHED_ERROR, LockScope, acquire_run_locks, dead_runs, mark_crashed

TRAIN = LockScope("a" * 24, {"dataset": "demo", "split": "train", "model": "m"})
VAL = LockScope("b" * 24, {"dataset": "demo", "split": "val", "model": "m"})


def take(root: Path, run_id: str, index: int = 0, count: int = 1, scopes=(TRAIN,)):
    return acquire_run_locks(root, scopes, index, count, {"run_id": run_id})


def write_record(root: Path, run_id: str, **fields) -> None:
    record = {"run_id": run_id, "status": "running", "host": socket.gethostname(), **fields}
    CaptionStore.create(root).write_run(record)


def status(root: Path, run_id: str) -> dict:
    return json.loads((root / "runs" / f"{run_id}.json").read_text())


def test_the_same_shard_of_the_same_frames_is_refused_naming_the_holder(tmp_path):
    with take(tmp_path, "run-a"):
        with pytest.raises(StoreError, match=r"run run-a .* already writing the same frames") as err:
            take(tmp_path, "run-b")
        assert "split train" in str(err.value) and "--shard I/N" in (err.value.hint or "")
    with take(tmp_path, "run-b") as again:  # released: the next run takes it
        assert again.paths == [f"locks/{TRAIN.key}/shard-0of1.lock"]


def test_shards_of_one_count_and_other_splits_run_side_by_side(tmp_path):
    with take(tmp_path, "s0", 0, 2), take(tmp_path, "s1", 1, 2), take(tmp_path, "v", scopes=(VAL,)):
        pass


def test_a_shard_of_another_count_is_refused(tmp_path):
    with take(tmp_path, "s0", 0, 2):
        for index in (0, 2):
            with pytest.raises(StoreError, match="another shard count than") as err:
                take(tmp_path, "t", index, 3)
            assert "it runs 0/2" in (err.value.hint or "")
        with pytest.raises(StoreError, match="another shard count"):
            take(tmp_path, "whole")  # 0/1 overlaps every shard
    with take(tmp_path, "t", 2, 3):  # once 0/2 is done, count 3 may start
        pass


def test_a_refused_run_keeps_none_of_its_locks(tmp_path):
    with take(tmp_path, "v", scopes=(VAL,)), pytest.raises(StoreError):
        take(tmp_path, "both", scopes=(TRAIN, VAL))  # TRAIN sorts first and was taken
    with take(tmp_path, "t"):  # ... and released again
        pass


def test_dead_runs_are_the_running_records_whose_lock_is_free(tmp_path):
    root = tmp_path
    CaptionStore.create(root)  # before the lock files: a folder with files is not adopted
    with take(root, "alive") as locks:
        write_record(root, "alive", locks=locks.paths)
        write_record(root, "killed", locks=[f"locks/{VAL.key}/shard-0of1.lock"])  # never held now
        write_record(root, "replaced", locks=locks.paths)  # its lock is held by another run now
        write_record(root, "legacy-dead-pid", pid=2**22 + 7)  # no lock files: judged by host and pid
        write_record(root, "legacy-live-pid", pid=os.getpid())
        write_record(root, "legacy-other-host", host="elsewhere")
        write_record(root, "done", status="completed", locks=[])
        assert sorted(dead_runs(root)) == ["killed", "legacy-dead-pid", "replaced"]
        assert dead_runs(root, host="elsewhere") == []
        assert mark_crashed(root, ["killed", "done"]) == ["killed"]  # only records still running
    record = status(root, "killed")
    assert record["status"] == "crashed" and record["error"] == CRASHED_ERROR
    assert record.get("finished_at") is None and record["crash_noticed_at"]
    assert status(root, "done")["status"] == "completed" and status(root, "alive")["status"] == "running"
    assert "alive" in dead_runs(root)  # its process let go of the lock


def test_run_marks_dead_runs_of_its_host_crashed_and_records_its_lock(
    demo_dataset, tmp_path, scripted_engine
):
    store = tmp_path / "s"
    write_record(store, "killed-earlier", locks=[f"locks/{TRAIN.key}/shard-0of1.lock"])
    write_record(store, "on-another-node", host="elsewhere", locks=[f"locks/{TRAIN.key}/shard-0of1.lock"])
    cfg = RunConfig(dataset="frames-jsonl", root=demo_dataset.root, store=store, engine="scripted", model="m")
    report = CaptionRun(cfg).execute()
    assert status(store, "killed-earlier")["status"] == "crashed"
    assert status(store, "on-another-node")["status"] == "running"  # left to `store check --repair`
    record = status(store, report.run_id)
    assert record["status"] == "completed" and record["pid"] and len(record["locks"]) == 2  # train, test


def test_the_lock_key_is_of_the_resolved_splits_and_the_caption_config(demo_dataset, tmp_path):
    base = dict(dataset="frames-jsonl", root=demo_dataset.root, store=tmp_path, model="m")
    default = CaptionRun(RunConfig(**base)).lock_scopes()
    assert sorted(s.about["split"] for s in default) == ["test", "train"]  # every split, each locked
    train = CaptionRun(RunConfig(**base, split="train")).lock_scopes()
    assert train[0].key in {s.key for s in default}
    other_model = CaptionRun(RunConfig(**{**base, "model": "n"}, split="train")).lock_scopes()
    assert other_model[0].key != train[0].key
    # what does not change a caption id does not change the key (another engine is the same labeller)
    same = CaptionRun(RunConfig(**base, split="train", engine="openai", limit=3, workers=4)).lock_scopes()
    assert same[0].key == train[0].key


def test_store_check_lists_dead_runs_and_repair_marks_them(tmp_path, runner):
    write_record(tmp_path, "killed", locks=[f"locks/{TRAIN.key}/shard-0of1.lock"])
    listed = runner.invoke(app, ["store", "check", "--store", str(tmp_path)])
    assert listed.exit_code == 0, listed.output
    assert json.loads(listed.stdout)["dead_runs"] == ["killed"]
    assert status(tmp_path, "killed")["status"] == "running"  # check alone changes nothing
    repaired = runner.invoke(app, ["store", "check", "--store", str(tmp_path), "--repair"])
    assert json.loads(repaired.stdout)["repaired"]["marked_crashed"] == ["killed"]
    assert status(tmp_path, "killed")["status"] == "crashed"
    assert (
        json.loads(runner.invoke(app, ["store", "check", "--store", str(tmp_path)]).stdout)["dead_runs"] == []
    )


def test_a_lock_held_by_another_process_is_seen_and_dies_with_it(tmp_path):
    code = (
        "import sys, time\n"
        "from poutine_label.store.locks import LockScope, acquire_run_locks\n"
        f"locks = acquire_run_locks(sys.argv[1], [LockScope({TRAIN.key!r})], 0, 1, {{'run_id': 'other'}})\n"
        "print('held', flush=True)\n"
        "time.sleep(600)\n"
    )
    other = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert other.stdout.readline().strip() == "held"
        with pytest.raises(StoreError, match=rf"run other \(host .*, pid {other.pid}, shard 0/1\)"):
            take(tmp_path, "mine")
    finally:
        other.kill()
        other.wait()
    with take(tmp_path, "mine"):  # the kernel released it with the process
        pass


def test_without_flock_a_run_warns_goes_on_and_is_judged_by_host_and_pid(tmp_path, monkeypatch):
    import errno
    import fcntl

    def no_flock(fd, op):
        raise OSError(errno.ENOSYS, "Function not implemented")

    monkeypatch.setattr(fcntl, "flock", no_flock)  # Lustre mounted without -o flock
    CaptionStore.create(tmp_path)
    with pytest.warns(RuntimeWarning, match="does not support flock"):
        locks = take(tmp_path, "unlocked")
    assert not locks.supported and locks.paths == []
    write_record(tmp_path, "gone", pid=2**22 + 7, locks=[f"locks/{TRAIN.key}/shard-0of1.lock"])
    write_record(tmp_path, "here", pid=os.getpid(), locks=[f"locks/{TRAIN.key}/shard-0of1.lock"])
    (tmp_path / "locks" / TRAIN.key).mkdir(parents=True, exist_ok=True)
    (tmp_path / "locks" / TRAIN.key / "shard-0of1.lock").write_text("{}")
    assert dead_runs(tmp_path) == ["gone"]
