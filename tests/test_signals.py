"""Stop signals on a real run process: SIGTERM and SIGHUP drain like Ctrl-C, a second signal (or the
end of ``--grace-s``) stops at once, and a resume completes without duplicates.

Each run is ``python -m poutine_label run`` in its own process group, with one feeder worker,
signalled as SLURM and Kubernetes signal a job (``killpg``: the worker gets the signal too). The
engine is the testing kit's ``scripted`` engine, or ``held`` (below), which marks when a chunk is in
it and holds it until a file appears, so that the signal comes while requests are in flight.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from poutine_label.cli.errors import EXIT_HANGUP, EXIT_TERMINATED
from poutine_label.pipeline.stopping import StopNow, StopSignals
from poutine_label.testing.distributions import FAKE_ENGINE_SOURCE, install_distribution, uninstall

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="POSIX signals"),
]
FRAMES = 30
GUARD_S = 120.0  # a hang guard only: no assertion depends on how long anything takes

HELD_SOURCE = """
import os
import time
from signal_scripted_mod import ScriptedEngine, ScriptedOptions


class HeldOptions(ScriptedOptions):
    marks: str


class HeldEngine(ScriptedEngine):
    '''Writes marks/chunk-N (the N-th chunk) when a chunk comes in, then waits for marks/release.'''

    Options = HeldOptions
    chunks = 0

    def generate(self, requests):
        marks = self.options.marks
        self.chunks += 1
        with open(os.path.join(marks, f"chunk-{self.chunks}"), "w") as fh:
            fh.write(str(len(requests)))
        while not os.path.exists(os.path.join(marks, "release")):
            time.sleep(0.02)
        return super().generate(requests)
"""


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("signal-site")
    install_distribution(
        folder,
        "poutine-label-signaltestplugins",
        {
            "poutine_label.engines": {
                "scripted": "signal_scripted_mod:ScriptedEngine",
                "held": "signal_held_mod:HeldEngine",
            }
        },
        {"signal_scripted_mod": FAKE_ENGINE_SOURCE, "signal_held_mod": HELD_SOURCE},
    )
    yield folder
    uninstall(folder)


def args(store: Path, dataset, engine: str, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "poutine_label", "run", "-d", "frames-jsonl", "--root", str(dataset.root),
        "--store", str(store), "-e", engine, "-m", "scripted-model", "--format", "json",
        "--workers", "1", *extra,
    ]  # fmt: skip


_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_run_left_behind():
    """A test that fails before :func:`finish` still leaves no run (nor its worker) running."""
    yield
    while _STARTED:
        proc = _STARTED.pop()
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=30)


def start(cmd: list[str], site: Path) -> subprocess.Popen:
    env = {
        **os.environ,
        "NO_COLOR": "1",
        "PYTHONPATH": f"{site}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
    }
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    _STARTED.append(proc)
    return proc


def wait_for(condition, what: str, timeout_s: float = 120.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def finish(proc: subprocess.Popen, timeout_s: float = GUARD_S) -> tuple[dict, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # nothing of the run stays behind
    return (json.loads(out) if out.strip() else {}), err


def caption_ids(store: Path) -> list[str]:
    ids: list[str] = []
    for part in sorted(store.glob("captions/*/part-*.parquet")):
        ids += pq.read_table(part, columns=["caption_id"]).column(0).to_pylist()
    return ids


def record(store: Path, run_id: str) -> dict:
    return json.loads((store / "runs" / f"{run_id}.json").read_text())


def assert_resumes_to_one_caption_per_frame(store: Path, dataset, site: Path) -> None:
    resumed = start(args(store, dataset, "scripted"), site)
    report, err = finish(resumed)
    assert resumed.returncode == 0, err
    ids = caption_ids(store)
    assert len(ids) == len(set(ids)) == FRAMES  # one caption per frame, none twice
    assert report["already_done"] + report["captions"] == FRAMES


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, EXIT_TERMINATED), (signal.SIGHUP, EXIT_HANGUP)])
def test_a_stop_signal_to_the_process_group_drains_and_the_resume_completes(
    larger_dataset, tmp_path, site, sig, code
):
    store, marks = tmp_path / "store", tmp_path / "marks"
    marks.mkdir()
    (marks / "release").touch()  # the held engine only marks its chunks: a run that makes progress
    cmd = args(store, larger_dataset, "held", "--engine-opt", f"marks={marks}", "--engine-opt", "delay_s=0.2")
    proc = start([*cmd, "--max-in-flight", "3", "--flush-rows", "2"], site)
    wait_for(lambda: caption_ids(store), "the first captions on disk")
    # hold the next chunk: it is in the engine (submitted, not answered) when the signal comes
    (marks / "release").unlink()
    seen = len(list(marks.glob("chunk-*")))  # a chunk started after the unlink is held
    wait_for(lambda: len(list(marks.glob("chunk-*"))) > seen, "a held chunk")
    os.killpg(proc.pid, sig)  # the run and its feeder worker, as scancel and Kubernetes signal
    time.sleep(0.5)
    assert proc.poll() is None
    (marks / "release").touch()
    report, err = finish(proc)
    assert proc.returncode == code, err
    assert report["status"] == "interrupted" and report["stopped_by"] == sig.name, report
    assert f"{sig.name}: stopping: no new frame is admitted" in err  # said when it came
    assert f"interrupted by {sig.name}" in err and "re-run the same command to resume" in err
    # every request in flight was answered and written: nothing admitted was lost
    assert report["abandoned"] == 0
    assert report["captions"] + report["failures"] == report["submitted"] < FRAMES
    assert len(caption_ids(store)) == report["captions"] > 0
    rec = record(store, report["run_id"])
    assert rec["status"] == "interrupted" and rec["finished_at"] and rec["stopped_by"] == sig.name
    assert_resumes_to_one_caption_per_frame(store, larger_dataset, site)


def test_a_second_sigterm_stops_at_once_and_keeps_what_was_answered(larger_dataset, tmp_path, site):
    store, marks = tmp_path / "store", tmp_path / "marks"
    marks.mkdir()
    cmd = args(store, larger_dataset, "held", "--engine-opt", f"marks={marks}", "--max-in-flight", "3")
    proc = start([*cmd, "--grace-s", "600"], site)
    wait_for(lambda: list(marks.glob("chunk-*")), "a chunk held by the engine")
    os.killpg(proc.pid, signal.SIGTERM)  # drains: waits on the held chunk (for up to 600 s)
    time.sleep(1.0)
    assert proc.poll() is None
    os.killpg(proc.pid, signal.SIGTERM)
    # the engine never lets the held chunk go and the grace period is 600 s: only a stop at once
    # ends the run within the guard
    report, err = finish(proc, timeout_s=GUARD_S)
    assert proc.returncode == EXIT_TERMINATED, err
    assert report["status"] == "interrupted" and report["stopped_by"] == "SIGTERM"
    # the held requests were never answered: counted, not stored, still to do
    assert report["abandoned"] == report["submitted"] == 3 and report["captions"] == 0
    assert "3 requests in flight were not answered" in err
    assert record(store, report["run_id"])["status"] == "interrupted"
    assert_resumes_to_one_caption_per_frame(store, larger_dataset, site)


def test_the_grace_period_bounds_the_drain(larger_dataset, tmp_path, site):
    store, marks = tmp_path / "store", tmp_path / "marks"
    marks.mkdir()
    cmd = args(store, larger_dataset, "held", "--engine-opt", f"marks={marks}", "--max-in-flight", "3")
    proc = start([*cmd, "--grace-s", "1"], site)
    wait_for(lambda: list(marks.glob("chunk-*")), "a chunk held by the engine")
    os.killpg(proc.pid, signal.SIGTERM)
    report, err = finish(proc, timeout_s=GUARD_S)  # the held chunk never ends: only the grace period
    assert proc.returncode == EXIT_TERMINATED, err
    assert report["status"] == "interrupted" and report["abandoned"] == 3
    assert record(store, report["run_id"])["config"]["grace_s"] == 1.0


def test_signals_inside_a_shielded_section_wait_for_its_end():
    """Unit level: the stop-at-once is deferred to the end of a shielded write, never dropped."""
    before = signal.getsignal(signal.SIGTERM)  # SIG_DFL, or what an earlier test left (ray.init)
    with StopSignals(grace_s=None) as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested and stop.signum == signal.SIGTERM and stop.remaining_s() is None
        done = []
        with pytest.raises(StopNow, match="second signal"), stop.shielded():
            os.kill(os.getpid(), signal.SIGHUP)
            done.append("the whole section ran")
        assert done == ["the whole section ran"]
        stop.disarm()
        os.kill(os.getpid(), signal.SIGINT)  # flushing: noted, nothing raised
    assert signal.getsignal(signal.SIGTERM) is before  # given back as it was


linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
STOPS = {signal.SIGTERM, signal.SIGHUP, signal.SIGINT}


def spawned_children() -> list[int]:
    """This process's multiprocessing children once they run Python (not its resource tracker)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (stat.parent / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == os.getpid() and b"spawn_main" in cmdline:
            found.append(int(stat.parent.name))
    return found


def ignored_signals(pid: int, field: str = "SigIgn") -> set[int]:
    """The signals process ``pid`` ignores (``SigBlk``: blocks); all once it is gone (its death is
    a CrashEvent)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return set(range(1, 65))
    line = next(x for x in status.splitlines() if x.startswith(field))
    mask = int(line.split()[1], 16)
    return {n for n in range(1, 65) if mask >> (n - 1) & 1}


@linux_only
def test_feeder_workers_survive_the_groups_stop_signals_from_their_first_instant(larger_dataset):
    """A group's SIGTERM/SIGHUP reaches the workers too, maybe while they are still starting: they
    must neither die of it (the run would report a crashed worker) nor act on it."""
    import threading

    from poutine_label.images import ImagePolicy
    from poutine_label.pipeline.feeder import CrashEvent, Feeder, FeedSpec, JobEvent
    from poutine_label.plugins import ReaderOptions, SamplingParams

    spec = FeedSpec(
        "frames-jsonl",
        str(larger_dataset.root),
        ReaderOptions(),
        None,
        ImagePolicy(),
        SamplingParams(),
        "h",
        {},
    )
    feeder = Feeder(spec, workers=2, queue_size=1)
    signalled: set[int] = set()
    exposed: list[tuple[int, list[int]]] = []

    def signal_each_worker_at_once() -> None:
        deadline = time.monotonic() + 60
        while len(signalled) < 2 and time.monotonic() < deadline:
            for pid in set(spawned_children()) - signalled:
                covered = ignored_signals(pid) | ignored_signals(pid, "SigBlk")
                if not covered >= STOPS:  # a signal now would be acted on
                    exposed.append((pid, sorted(covered)))
                for sig in STOPS:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, sig)
                signalled.add(pid)
            time.sleep(0.001)

    shooter = threading.Thread(target=signal_each_worker_at_once, daemon=True)
    shooter.start()
    try:
        events = []
        for event in feeder.events():
            events.append(event)
            if len(events) == 1:
                shooter.join(timeout=60)
                wait_for(
                    lambda: all(ignored_signals(pid) >= STOPS for pid in spawned_children()),
                    "both workers to ignore the stop signals (they may still be starting)",
                    timeout_s=60,
                )
    finally:
        feeder.close()
    assert len(signalled) == 2 and not exposed, exposed  # blocked, then ignored, from the start
    assert not [e for e in events if isinstance(e, CrashEvent)]
    assert sum(isinstance(e, JobEvent) for e in events) == FRAMES
    assert not spawned_children()  # closed: killed, as they ignore SIGTERM


class NeverAnswers:
    """An async engine whose requests never finish (a hung server): only the grace period ends them."""

    @staticmethod
    def build(bound: int):
        import asyncio
        import threading

        from poutine_label.plugins import AsyncEngine, Engine, EngineConfig

        class Hung(AsyncEngine, Engine):
            def __init__(self) -> None:
                super().__init__(EngineConfig("hung"))
                self.started: list[str] = []
                self.full = threading.Event()

            async def agenerate(self, request):
                self.started.append(request.request_id)
                if len(self.started) == bound:
                    self.full.set()
                await asyncio.Event().wait()  # cancelled when the run closes its stream

        return Hung()


@pytest.mark.skipif(
    __import__("threading").current_thread() is not __import__("threading").main_thread(),
    reason="needs the main thread",
)
def test_a_run_waiting_on_a_hung_engine_stops_after_the_grace_period(larger_dataset, tmp_path):
    import threading

    from poutine_label.pipeline import RunConfig, RunInterrupted
    from poutine_label.pipeline.runner import CaptionRun
    from poutine_label.store import CaptionStore

    engine = NeverAnswers.build(bound=2)
    cfg = RunConfig(
        dataset="frames-jsonl", root=larger_dataset.root, store=tmp_path / "s", engine="hung", model="m",
        max_in_flight=2, grace_s=0.5,
    )  # fmt: skip

    def terminate_when_full() -> None:
        if engine.full.wait(60):
            os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=terminate_when_full, daemon=True).start()
    with pytest.raises(RunInterrupted) as stopped:
        CaptionRun(cfg, engine=engine).execute()  # waits for room in the full engine meanwhile
    report = stopped.value.report
    assert stopped.value.signum == signal.SIGTERM and report.stopped_by == "SIGTERM"
    assert (report.submitted, report.abandoned, report.captions, report.failures) == (2, 2, 0, 0)
    assert len(engine.started) == 2  # nothing admitted after the signal
    (record,) = CaptionStore.open(tmp_path / "s").run_records()
    assert record["status"] == "interrupted" and record["count_abandoned"] == 2


@pytest.mark.skipif(
    __import__("threading").current_thread() is not __import__("threading").main_thread(),
    reason="needs the main thread",
)
def test_two_signals_while_the_done_set_is_read_stop_the_run_before_it_writes(
    larger_dataset, tmp_path, monkeypatch
):
    from poutine_label.pipeline import RunConfig, RunInterrupted
    from poutine_label.pipeline.runner import CaptionRun
    from poutine_label.store import CaptionStore

    reads = []

    def slow_done_set(self, store, locks):  # a large store: reading its ids takes a while
        reads.append(1)
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # not reached: the second signal stops the run at once
        raise AssertionError("not stopped")

    monkeypatch.setattr(CaptionRun, "_locked_spec", slow_done_set)
    cfg = RunConfig(dataset="frames-jsonl", root=larger_dataset.root, store=tmp_path / "s", model="m")
    with pytest.raises(RunInterrupted) as stopped:
        CaptionRun(cfg, engine=NeverAnswers.build(bound=1)).execute()
    assert reads == [1] and stopped.value.signum == signal.SIGTERM
    assert stopped.value.report.stopped_by == "SIGTERM" and stopped.value.report.submitted == 0
    assert CaptionStore.open(tmp_path / "s").run_records() == []  # nothing was started
