"""The feeder: frames from the reader, filtered and prepared, as a stream of events for the run.

With ``workers == 0`` everything happens in the calling process, in the reader's order (what
``--limit`` and the tests use). With ``workers >= 1``, each worker process opens its own reader and
takes the scenarios whose name hashes to its index (a clip or sequence stays in one worker, so it
is decoded once), prepares jobs (image decoding, resizing, prompt rendering) and puts events on
one bounded queue. The engine in the main process takes jobs from the queue while the workers
prepare the next ones: the GPU does not wait on the CPU, and memory stays bounded by the queue.

Workers ignore SIGINT, SIGTERM and SIGHUP: the main process decides how to stop (drain, then
kill them), also when a whole process group is signalled (``scancel``, a terminal's Ctrl-C, a
container's stop). The signals stay blocked from before a worker is started until it ignores them,
so a worker that is still starting cannot die of one either (and the run, not a crashed worker,
sees it).

Workers die with the main process, however it dies (``kill -9`` included), so that no orphan
holds a few hundred MB and the queue's semaphores (and multiprocessing's resource tracker, which
exits once every process holding its pipe is gone) after a run is killed. On Linux each worker
asks the kernel for SIGKILL when its parent dies (``PR_SET_PDEATHSIG``; the kernel sends it when
the *thread* that started the worker exits, so the feeder must be iterated by the thread that
keeps the run alive, as ``CaptionRun.execute`` does), then checks that the parent is still the one
that started it (it may have died before the request). Everywhere, a watchdog thread polls the
parent pid every second and ends the worker when it changed (macOS, or no ``prctl``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Container, Iterator, Mapping
from dataclasses import dataclass, field, replace
from multiprocessing import resource_tracker
from pathlib import Path
from typing import Any, ClassVar

from poutine_label.columns import InvalidValue, validate_job_columns
from poutine_label.frames import Frame, FrameKey, FrameOrIssue, ReaderIssue
from poutine_label.identity import caption_id
from poutine_label.images import ImagePolicy
from poutine_label.pipeline.jobs import Job, prepare_job
from poutine_label.pipeline.rows import frame_row
from poutine_label.pipeline.sharding import Shard, stable_bucket
from poutine_label.pipeline.stopping import STOP_SIGNALS
from poutine_label.plugins import Reader, ReaderOptions, SamplingParams, open_reader
from poutine_label.prompts import UnknownVariantError, load_prompt

NO_FUTURE_REASON = "no ground-truth future trajectory (the annotation prompt needs one)"
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
WATCHDOG_PERIOD_S = 1.0
QUEUE_WAIT_S = 0.25  # how long the run waits on the workers' queue before it looks for a stop
ORPHAN_EXIT_CODE = 3  # what a worker exits with when it finds its parent gone


@dataclass(frozen=True)
class FeedSpec:
    """Everything a worker needs, picklable."""

    dataset: str
    root: str
    reader_options: ReaderOptions
    split: str | None
    image_policy: ImagePolicy
    sampling: SamplingParams
    schema_hash: str
    model: dict[str, str]
    shard: Shard = field(default_factory=Shard)
    # the ids a run skips: an IdSet (store/idset.py) from ``CaptionStore.done_ids``, or any set
    done: Container[str] = frozenset()
    redo: Mapping[str, int] = field(default_factory=dict)  # flagged caption id -> next re-label number


# Events: small frozen dataclasses (picklable: they travel through the workers' queue and, with
# ``--executor ray``, between Ray tasks). ``kind`` names each one in logs and outcome rows.
@dataclass(frozen=True)
class JobEvent:
    """A prepared frame to answer, with its ``frames`` row."""

    job: Job
    frame_row: dict[str, Any]
    kind: ClassVar[str] = "job"


@dataclass(frozen=True)
class SkippedEvent:
    """A frame that will not be asked (no future), with its ``frames`` row and reason."""

    frame_row: dict[str, Any]
    kind: ClassVar[str] = "skipped"


@dataclass(frozen=True)
class DoneEvent:
    """A frame whose caption id is already stored."""

    frame_key: str
    kind: ClassVar[str] = "done"


@dataclass(frozen=True)
class IssueEvent:
    """Bad input, reported (and skipped, unless ``--strict``)."""

    issue: ReaderIssue
    kind: ClassVar[str] = "issue"


@dataclass(frozen=True)
class EndEvent:
    """A worker finished (internal to :class:`Feeder`)."""

    worker: int
    kind: ClassVar[str] = "end"


@dataclass(frozen=True)
class CrashEvent:
    """A worker died; ``text`` is its traceback."""

    worker: int
    text: str
    kind: ClassVar[str] = "crash"


Event = JobEvent | SkippedEvent | DoneEvent | IssueEvent | EndEvent | CrashEvent


def _frame_row(frame: Frame, status: str, reason: str | None) -> dict[str, Any]:
    return frame_row(frame, status, reason, run_id="")  # the run fills in its id


def annotation_frames(
    reader: Reader, split: str | None, worker: int = 0, workers: int = 1
) -> Iterator[FrameOrIssue]:
    """The frames ``run`` captions, of partition ``worker`` of ``workers``: of ``split``, else of
    the reader's default annotation splits (WOD-E2E: ``training``, as the paper captioned; val's
    rated frames are GRPO prompts).

    Each issue is yielded by exactly one partition. A reader that lists its scenarios reads only
    this partition's (``iter_frames(split, scenarios=...)``), so every issue it yields is this
    partition's own; partition 0 also asks for the issues that belong to no scenario
    (``scenarios=()``). A reader that cannot list them is read whole by every partition: its frames
    are kept by scenario, and its issues by the scenario they name (the reader's tag, else the
    frame key's), or by partition 0 when they name none.
    """
    for chosen in reader.default_annotation_splits(split):
        if workers <= 1:
            yield from reader.iter_frames(chosen)
            continue
        listed = reader.scenarios(chosen)
        if listed is None:
            for item in reader.iter_frames(chosen):
                owner = _issue_owner(item) if isinstance(item, ReaderIssue) else item.key.scenario_id
                if (worker == 0) if owner is None else stable_bucket(owner, workers) == worker:
                    yield item
            continue
        if worker == 0:
            yield from reader.iter_frames(chosen, ())
        mine = [s for s in listed if stable_bucket(s, workers) == worker]
        if mine:
            owned = set(mine)  # a reader that ignored the argument must not caption twice
            for item in reader.iter_frames(chosen, mine):
                if isinstance(item, ReaderIssue) or item.key.scenario_id in owned:
                    yield item


def frame_events(spec: FeedSpec, worker: int = 0, workers: int = 1) -> Iterator[Event]:
    """The events of one partition (``worker`` of ``workers``) of the spec's frames."""
    options = spec.reader_options
    if options.image_policy is None:  # readers that decode video resize on decode to the run's sizes
        options = replace(options, image_policy=spec.image_policy)
    reader = open_reader(spec.dataset, Path(spec.root), options)
    for item in annotation_frames(reader, spec.split, worker, workers):
        if isinstance(item, ReaderIssue):
            yield IssueEvent(item)
            continue
        key = str(item.key)
        if not spec.shard.owns(key):
            continue
        if item.future_xy is None:
            yield SkippedEvent(_frame_row(item, "skipped", NO_FUTURE_REASON))
            continue
        try:
            template = load_prompt("annotation", item.prompt_variant)
        except UnknownVariantError as exc:  # the frame names a variant: that frame is bad input
            yield IssueEvent(_frame_issue(item, f"{exc} ({exc.hint})"))
            continue
        cid = caption_id(item, template, spec.schema_hash, spec.model, spec.sampling, spec.image_policy)
        base, redo = cid, spec.redo.get(cid, 0)
        if redo:
            cid = caption_id(
                item, template, spec.schema_hash, spec.model, spec.sampling, spec.image_policy, redo=redo
            )
        if cid in spec.done:
            yield DoneEvent(key)
            continue
        try:
            job = prepare_job(item, cid, spec.image_policy)
            # The columns its caption row will hold, against the store's model: a job that reaches
            # the engine can be written.
            validate_job_columns(job.key, job.inputs)
        except InvalidValue as exc:
            yield IssueEvent(_frame_issue(item, str(exc)))
            continue
        except Exception as exc:  # a decoder may raise anything on bad bytes: one frame is lost
            yield IssueEvent(_frame_issue(item, f"image preparation failed: {type(exc).__name__}: {exc}"))
            continue
        if redo:
            job.redo, job.base_caption_id = redo, base
        yield JobEvent(job, _frame_row(item, "queued", None))


def _frame_issue(frame: Frame, reason: str) -> ReaderIssue:
    file, record = frame.where()
    key = str(frame.key)
    return ReaderIssue(file, record, reason, key=key, scenario_id=frame.key.scenario_id)


def _issue_owner(issue: ReaderIssue) -> str | None:
    """The scenario an issue belongs to, or None for an issue of the whole dataset (a shard, a file)."""
    if issue.scenario_id:
        return issue.scenario_id
    if issue.key:
        try:
            return FrameKey.parse(issue.key).scenario_id
        except ValueError:
            pass
    return None


def _request_parent_death_signal() -> bool:
    """Linux: ask for SIGKILL when the parent (thread) dies. False where that is not available."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent: int, period_s: float) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(ORPHAN_EXIT_CODE)
        time.sleep(period_s)


def die_with_parent(parent: int, period_s: float = WATCHDOG_PERIOD_S) -> None:
    """End this process when ``parent`` (the pid that started it) dies; see the module docstring."""
    _request_parent_death_signal()
    if os.getppid() != parent:  # the parent died before the request: nobody will signal us
        os._exit(ORPHAN_EXIT_CODE)
    threading.Thread(
        target=_watch_parent, args=(parent, period_s), daemon=True, name="parent-watchdog"
    ).start()


def _worker_main(spec: FeedSpec, worker: int, workers: int, out: Any, parent: int) -> None:
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):  # blocked by the parent while it started us
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    die_with_parent(parent)
    try:
        for event in frame_events(spec, worker, workers):
            out.put(event)
        out.put(EndEvent(worker))
    except BaseException:
        out.put(CrashEvent(worker, traceback.format_exc()))


class Feeder:
    """Iterates events from ``workers`` processes (or in-process when 0) until all are done."""

    def __init__(self, spec: FeedSpec, workers: int = 0, queue_size: int = 64) -> None:
        self.spec = spec
        self.workers = workers
        self.queue_size = queue_size
        self._procs: list[Any] = []
        self._queue: Any = None

    def events(self, until: Callable[[], bool] = lambda: False) -> Iterator[Event]:
        """The events, until every worker is done, or ``until()`` is true while waiting on them
        (the run is stopping: a worker that died meanwhile is not reported as a crash)."""
        if self.workers <= 0:
            yield from frame_events(self.spec)
            return
        ctx = mp.get_context("spawn")  # never fork a process that may hold CUDA or threads
        self._queue = ctx.Queue(maxsize=self.queue_size)
        self._procs = [
            ctx.Process(
                target=_worker_main,
                args=(self.spec, i, self.workers, self._queue, os.getpid()),
                daemon=True,
                name=f"poutine-feeder-{i}",
            )
            for i in range(self.workers)
        ]
        self._start_workers()
        running = set(range(self.workers))
        while running:
            if until():
                return
            try:
                event = self._queue.get(timeout=QUEUE_WAIT_S)
            except queue_mod.Empty:
                if until():
                    return
                dead = [
                    i
                    for i in running
                    if not self._procs[i].is_alive() and self._procs[i].exitcode not in (0, None)
                ]
                for i in dead:
                    running.discard(i)
                    yield CrashEvent(i, f"feeder worker {i} exited with code {self._procs[i].exitcode}")
                continue
            if isinstance(event, EndEvent):
                running.discard(event.worker)
                continue
            if isinstance(event, CrashEvent):
                running.discard(event.worker)
            yield event

    def _start_workers(self) -> None:
        """Start the workers with the stop signals blocked (they ignore them before unblocking);
        a signal that comes meanwhile waits, and reaches this process once they are started."""
        blocked = hasattr(signal, "pthread_sigmask") and threading.current_thread() is threading.main_thread()
        previous: set[int | signal.Signals] = set()
        if blocked:
            # Starting multiprocessing's resource tracker unblocks SIGINT and SIGTERM afterwards:
            # start it (when it is not running) before blocking them.
            resource_tracker.ensure_running()
            previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            for proc in self._procs:
                proc.start()
        finally:
            if blocked:
                signal.pthread_sigmask(signal.SIG_SETMASK, previous)

    def close(self) -> None:
        for proc in self._procs:
            if proc.is_alive():
                proc.kill()  # SIGTERM is ignored by the workers (see the module docstring)
        for proc in self._procs:
            proc.join(timeout=5)
        if self._queue is not None:
            self._queue.cancel_join_thread()
            self._queue.close()
        self._procs = []
