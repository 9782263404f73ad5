"""Runs at scale: worker processes, kill -9 and resume, Ctrl-C drain, concurrent shards, progress."""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from poutine_label.cli.main import app
from poutine_label.pipeline import RunConfig, Shard, resolve_shard, run
from poutine_label.store import CaptionStore

pytestmark = pytest.mark.slow
FRAMES = 30


def cli(store: Path, dataset, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "poutine_label",
        "run",
        "-d",
        "frames-jsonl",
        "--root",
        str(dataset.root),
        "--store",
        str(store),
        "-e",
        "scripted",
        "-m",
        "scripted-model",
        "--format",
        "json",
        *extra,
    ]


def env_with(site: Path) -> dict[str, str]:
    return {
        **os.environ,
        "PYTHONPATH": f"{site}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "NO_COLOR": "1",
    }


def start_run(args: list[str], site: Path) -> subprocess.Popen:
    """A run in its own process group (``os.killpg`` ends it and its helpers), output discarded."""
    return subprocess.Popen(
        args,
        env=env_with(site),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def run_to_end(args: list[str], site: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """A run waited for, its output captured as text."""
    return subprocess.run(args, env=env_with(site), capture_output=True, text=True, timeout=timeout)


def caption_rows(store: Path) -> list[dict]:
    rows = []
    for part in sorted(store.glob("captions/*/part-*.parquet")):
        rows += pq.read_table(part, columns=["caption_id", "frame_key"]).to_pylist()
    return rows


def assert_complete(store: Path) -> None:
    rows = caption_rows(store)
    assert len(rows) == FRAMES, f"{len(rows)} caption rows on disk"
    assert len({r["caption_id"] for r in rows}) == FRAMES
    assert len({r["frame_key"] for r in rows}) == FRAMES
    assert CaptionStore.open(store).count("captions") == FRAMES


def test_worker_processes_produce_the_same_captions(larger_dataset, tmp_path, scripted_engine):
    cfg = dict(dataset="frames-jsonl", root=larger_dataset.root, engine="scripted", model="scripted-model")
    a = run(RunConfig(**cfg, store=tmp_path / "a", workers=0))
    b = run(RunConfig(**cfg, store=tmp_path / "b", workers=2, queue_size=4, max_in_flight=3))
    assert a.captions == b.captions == FRAMES
    ids = [{r["caption_id"] for r in caption_rows(tmp_path / s)} for s in ("a", "b")]
    assert ids[0] == ids[1]


def test_kill_9_at_random_points_then_resume(larger_dataset, tmp_path, scripted_site):
    store = tmp_path / "store"
    rng = random.Random(7)
    args = cli(
        store,
        larger_dataset,
        "--engine-opt",
        "delay_s=0.08",
        "--chunk-size",
        "2",
        "--flush-rows",
        "2",
        "--workers",
        "1",
    )
    for _trial in range(4):
        proc = start_run(args, scripted_site)
        time.sleep(rng.uniform(1.5, 4.0))
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        for part in store.glob("*/*/part-*.parquet"):
            pq.read_metadata(part)  # every part on disk is complete
    done = run_to_end(args, scripted_site)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["already_done"] + report["captions"] == FRAMES
    assert_complete(store)


def test_ctrl_c_drains_flushes_and_exits_130(larger_dataset, tmp_path, scripted_site):
    store = tmp_path / "store"
    args = cli(
        store, larger_dataset, "--engine-opt", "delay_s=0.25", "--max-in-flight", "3", "--workers", "1"
    )
    proc = subprocess.Popen(
        args,
        env=env_with(scripted_site),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    while not list(store.glob("runs/*.json")) and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(3.0)  # inside some engine chunk
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    report = json.loads(out)
    assert report["status"] == "interrupted"
    assert "re-run the same command to resume" in err
    # what was answered is on disk, and exactly that
    assert len(caption_rows(store)) == report["captions"] > 0
    record = json.loads(next(store.glob("runs/*.json")).read_text())
    assert record["status"] == "interrupted" and record["finished_at"]
    resumed = run_to_end(cli(store, larger_dataset), scripted_site)
    assert resumed.returncode == 0, resumed.stderr
    assert_complete(store)


def test_two_shards_write_into_one_store_at_the_same_time(larger_dataset, tmp_path, scripted_site):
    store = tmp_path / "store"
    procs = [
        subprocess.Popen(
            cli(
                store,
                larger_dataset,
                "--shard",
                f"{i}/2",
                "--engine-opt",
                "delay_s=0.02",
                "--flush-rows",
                "2",
            ),
            env=env_with(scripted_site),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    reports = [json.loads(o[0]) for o in outs]
    assert sum(r["captions"] for r in reports) == FRAMES and all(r["captions"] > 0 for r in reports)
    assert_complete(store)
    runs = (
        CaptionStore.open(store)
        .connect()
        .execute("SELECT shard.index, shard.count FROM runs ORDER BY 1")
        .fetchall()
    )
    assert runs == [(0, 2), (1, 2)]
    by_run = {}
    for part in store.glob("captions/*/part-*.parquet"):
        by_run.setdefault(part.parent.name, set()).update(
            pq.read_table(part, columns=["frame_key"]).column(0).to_pylist()
        )
    first, second = by_run.values()
    assert not first & second


def test_shards_partition_frames_deterministically():
    keys = [f"wod_e2e/val/seq{i}/{j}" for i in range(50) for j in range(0, 200, 10)]
    owners = [[k for k in keys if Shard(i, 4).owns(k)] for i in range(4)]
    assert sorted(k for o in owners for k in o) == sorted(keys)
    assert all(150 < len(o) < 350 for o in owners)
    assert owners[1] == [k for k in keys if Shard(1, 4).owns(k)]


def test_slurm_array_sets_the_shard():
    assert resolve_shard(None, {"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_COUNT": "8"}) == Shard(3, 8)
    assert resolve_shard(
        None, {"SLURM_ARRAY_TASK_ID": "8", "SLURM_ARRAY_TASK_COUNT": "8", "SLURM_ARRAY_TASK_MIN": "1"}
    ) == Shard(7, 8)
    assert resolve_shard("2/5", {"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_COUNT": "8"}) == Shard(2, 5)
    assert resolve_shard(None, {}) == Shard(0, 1)
    from poutine_label.errors import ConfigError

    with pytest.raises(ConfigError):
        Shard.parse("5/4")


def test_batch_jobs_get_json_progress_lines(larger_dataset, tmp_path, scripted_engine, monkeypatch):
    monkeypatch.setenv("NO_COLOR", "1")
    result = CliRunner().invoke(
        app,
        [
            "run",
            "-d",
            "frames-jsonl",
            "--root",
            str(larger_dataset.root),
            "--store",
            str(tmp_path / "s"),
            "-e",
            "scripted",
            "-m",
            "m",
            "--log-format",
            "json",
            "--workers",
            "0",
            "--limit",
            "4",
        ],
    )
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.stderr.splitlines() if line.startswith("{")]
    assert lines, result.stderr
    last = lines[-1]
    assert last["event"] == "end" and last["captions"] == 4
    assert {"frames_per_s", "captions_per_s", "failure_rate", "tokens_per_s", "eta_s"} <= set(last)


@pytest.mark.parametrize("workers", [0, 2, 3])
def test_each_bad_input_is_reported_once_whatever_the_worker_count(
    larger_dataset, tmp_path, scripted_engine, workers
):
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(larger_dataset.root, root)
    lines = (root / "frames.jsonl").read_text().splitlines()
    for i in (4, 17, 25):  # broken records of three scenarios, whichever workers own them
        rec = json.loads(lines[i])
        rec["past"] = rec["past"][:2]
        lines[i] = json.dumps(rec)
    rec = json.loads(lines[10])
    del rec["frame_index"]  # no frame key: the issue belongs to its scenario only
    lines[10] = json.dumps(rec)
    lines.insert(0, "{broken json")  # a dataset-wide issue: every worker sees it
    (root / "frames.jsonl").write_text("\n".join(lines) + "\n")
    ds = type(larger_dataset)(root, larger_dataset.records)
    report = run(
        RunConfig(
            dataset="frames-jsonl",
            root=ds.root,
            store=tmp_path / "s",
            engine="scripted",
            model="m",
            workers=workers,
            queue_size=4,
        )
    )
    assert (report.bad_input, report.captions) == (5, FRAMES - 4)
    con = CaptionStore.open(tmp_path / "s").connect()
    sources = sorted(
        r[0] for r in con.execute("SELECT source FROM frames WHERE status = 'bad_input'").fetchall()
    )
    expected = sorted(["line 1]"] + [f"line {i + 2}]" for i in (4, 10, 17, 25)])  # +1 inserted line, 1-based
    assert [s.rsplit("[", 1)[1] for s in sources] == expected


# ---------------------------------------------------------------------- processes and locks
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def group_processes(pgid: int) -> dict[int, str]:
    """Live processes (zombies are dead) of process group ``pgid``: pid -> command line, from /proc."""
    found = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
            cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue  # gone meanwhile
        state, _ppid, group = text.rsplit(")", 1)[1].split()[:3]
        if int(group) == pgid and state != "Z":
            found[int(stat.parent.name)] = cmdline
    return found


def wait_until(condition, timeout_s: float = 60.0, what: str = "the condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def run_records(store: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in store.glob("runs/*.json")}


@linux_only
def test_kill_9_of_the_run_leaves_no_worker_and_no_resource_tracker(larger_dataset, tmp_path, scripted_site):
    store, release = tmp_path / "store", tmp_path / "never-released"
    # a queue of one keeps both workers busy (blocked on it) while the engine waits
    args = cli(
        store, larger_dataset, "--workers", "2", "--queue-size", "1", "--engine-opt", f"wait_for={release}"
    )
    proc = start_run(args, scripted_site)
    try:

        def helpers() -> dict[int, str]:
            others = {pid: cmd for pid, cmd in group_processes(proc.pid).items() if pid != proc.pid}
            workers = [c for c in others.values() if "spawn_main" in c]
            return others if len(workers) == 2 else {}  # and multiprocessing's resource tracker

        wait_until(helpers, what="the two feeder workers")
        os.kill(proc.pid, signal.SIGKILL)  # the run only: its helpers must notice by themselves
        proc.wait()
        try:
            wait_until(lambda: not group_processes(proc.pid), timeout_s=15, what="the helpers to exit")
        except AssertionError:
            raise AssertionError(
                f"still running after kill -9 of the run: {group_processes(proc.pid)}"
            ) from None
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)


def test_a_worker_whose_parent_dies_exits_by_the_watchdog_alone(tmp_path):
    """The portable path (macOS, no prctl): a grandchild watching its parent exits when it dies."""
    child = (
        "import subprocess, sys\n"
        "code = ('import os, time\\n'\n"
        "        'from poutine_label.pipeline import feeder\\n'\n"
        "        'feeder._request_parent_death_signal = lambda: False\\n'\n"
        "        'feeder.die_with_parent(os.getppid(), period_s=0.2)\\n'\n"
        "        'print(os.getpid(), flush=True)\\n'\n"
        "        'time.sleep(600)\\n')\n"
        "grandchild = subprocess.Popen([sys.executable, '-c', code], stdout=sys.stdout)\n"
        "grandchild.wait()\n"
    )
    middle = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    grandchild = int(middle.stdout.readline())
    try:
        assert _alive(grandchild)
        middle.kill()
        middle.wait()
        wait_until(lambda: not _alive(grandchild), timeout_s=15, what="the orphan to exit")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(grandchild, signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state != "Z"
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: ask the kernel
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True


def test_a_second_run_of_the_same_frames_is_refused_until_the_first_is_killed(
    larger_dataset, tmp_path, scripted_site
):
    store, release = tmp_path / "store", tmp_path / "never-released"
    first = start_run(
        cli(store, larger_dataset, "--workers", "1", "--engine-opt", f"wait_for={release}"), scripted_site
    )
    try:
        (first_id,) = wait_until(lambda: run_records(store), what="the first run's record")
        # the default splits of frames-jsonl resolve to `train`: the same frames
        second = run_to_end(cli(store, larger_dataset, "--split", "train"), scripted_site, timeout=120)
        assert second.returncode == 3, second.stderr
        assert f"run {first_id}" in second.stderr and "already writing the same frames" in second.stderr
        assert "--shard I/N" in second.stderr
        assert len(run_records(store)) == 1  # the refused run wrote nothing
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()
    assert run_records(store)[first_id]["status"] == "running"
    resumed = run_to_end(cli(store, larger_dataset), scripted_site)
    assert resumed.returncode == 0, resumed.stderr  # the kernel released the killed run's lock
    assert_complete(store)
    records = run_records(store)
    assert records[first_id]["status"] == "crashed"
    assert "stopped without closing the run" in records[first_id]["error"]
    assert [r["status"] for k, r in records.items() if k != first_id] == ["completed"]


def test_shards_of_one_count_run_side_by_side_and_other_counts_wait(larger_dataset, tmp_path, scripted_site):
    store, release = tmp_path / "store", tmp_path / "release"
    held = subprocess.Popen(
        cli(store, larger_dataset, "--shard", "0/2", "--engine-opt", f"wait_for={release}"),
        env=env_with(scripted_site),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_until(lambda: run_records(store), what="shard 0/2's record")

        def shard(label: str) -> subprocess.CompletedProcess:
            return run_to_end(cli(store, larger_dataset, "--shard", label), scripted_site)

        beside = shard("1/2")
        assert beside.returncode == 0, beside.stderr
        beside_captions = json.loads(beside.stdout)["captions"]
        assert beside_captions > 0
        for label, words in (("0/3", "another shard count"), ("0/2", "already writing")):
            refused = shard(label)
            assert refused.returncode == 3 and words in refused.stderr, (label, refused.stderr)
        assert held.poll() is None  # shard 0/2 held its lock all along
    finally:
        release.touch()
    out, err = held.communicate(timeout=300)
    assert held.returncode == 0, err
    assert json.loads(out)["captions"] + beside_captions == FRAMES
    assert_complete(store)  # together the two shards asked every frame exactly once
