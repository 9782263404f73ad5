"""A caption run: feeder -> engine stream -> answer policy -> store writer, with no chunk barrier.

The feeder (``feeder.py``) yields prepared jobs and the frames it skipped. Each job goes to the
engine's stream the moment it is prepared (``answering.py``), while fewer than ``max_in_flight``
are in flight (``run --max-in-flight``, else the engine's ``default_in_flight()``), and each
answer is judged and written the moment it finishes; a failed attempt re-enters the stream at
once with the next attempt's sampling. The writer flushes atomic Parquet parts every
``flush_rows`` rows or ``flush_seconds`` seconds. The engine is loaded when the first job needs
it, so re-opening a finished run costs only the done-set lookup.

Stopping (``stopping.py``; SIGINT, SIGTERM and SIGHUP alike):

* the first signal: no new frame is admitted (also while the run waits for room in a full
  engine, or for the feeder); the requests in flight are answered (their retries included) and
  written for at most ``grace_s`` (``run --grace-s``, 25 s), the writer flushes, the run record
  says ``interrupted`` and names the signal (``stopped_by``), and the CLI exits with 128 + the
  signal's number (130, 143, 129);
* a second signal, or the end of the grace period: stop at once (the answers already received
  are still flushed; the requests left in flight are counted as ``abandoned`` and stay to do);
* ``kill -9``: at most the rows not yet flushed are lost; every part on disk is complete (they are
  renamed into place), and the next run skips what is stored and completes the set.

An engine exception keeps every answer already produced, marks the run ``failed`` and re-raises.

One writer per frame set: before it reads the done set, a run takes the store's lock of its
frames and configuration (``store/locks.py``; one per split it walks, keyed by dataset, split,
model, sampling, image policy and schema, i.e. what its caption ids depend on) for its shard. A
second run of the same frames fails at once with a ``StoreError`` naming the first; shards
``I/N`` of one count run side by side. The lock dies with the process, so after ``kill -9`` the
next run starts, resumes, and marks the killed run's record (still ``running``) ``crashed``.

Every caption is audited as it is written (``poutine_label.audit``): its rule outcomes go to the
``checks`` table in the same flushes, so ``inspect summary`` shows flags without an extra step.
``redo`` containing ``flagged`` re-labels the frames whose current caption is flagged: each gets
a new caption id (the next re-label number) and the retry policy's sampling for that number
(temperature raised, seed moved), so a greedy labeller does not repeat itself.
"""

from __future__ import annotations

from typing import ClassVar

from poutine_label.errors import DatasetError, EngineError, PoutineError, StoreError
from poutine_label.pipeline.answering import AnswerStream
from poutine_label.pipeline.base import FirstListing, RunBase, resolve_revision
from poutine_label.pipeline.config import RunConfig
from poutine_label.pipeline.feeder import (
    NO_FUTURE_REASON,
    CrashEvent,
    DoneEvent,
    Feeder,
    IssueEvent,
    JobEvent,
    SkippedEvent,
)
from poutine_label.pipeline.report import ProgressCallback, RunInterrupted, RunReport
from poutine_label.pipeline.stopping import StopSignals
from poutine_label.pipeline.writing import AnswerWriter
from poutine_label.store import CaptionStore
from poutine_label.store.locks import RunLocks

__all__ = [
    "NO_FUTURE_REASON",
    "CaptionRun",
    "FeederError",
    "LocalExecutor",
    "RunConfig",
    "RunInterrupted",
    "RunReport",
    "resolve_revision",
]


class CaptionRun(RunBase):
    """A run in this process: the feeder, the engine's stream and one answer writer."""

    name: ClassVar[str] = "local"

    def _execute_locked(self, store: CaptionStore, locks: RunLocks, started_at: str) -> RunReport:
        cfg = self.config
        # From here a stop signal is the run's: one that comes while the done set is read stops
        # the run before it admits anything (the record then says `interrupted`).
        with StopSignals(cfg.grace_s) as stop:
            try:
                spec = self._locked_spec(store, locks)
            except KeyboardInterrupt:  # stopped at once before anything was written
                self.report.status = "interrupted"
                self._stopping(stop)
                raise RunInterrupted(self.report, stop.signum) from None
            writer = store.writer(self.run_id, flush_rows=cfg.flush_rows, flush_seconds=cfg.flush_seconds)
            answers = self.answer_writer(writer)
            store.write_run(self._run_record(started_at))
            # --limit means "the first N frames": keep the reader's order, in this process.
            feeder = Feeder(
                spec,
                workers=0 if cfg.limit is not None else cfg.workers,
                queue_size=cfg.queue_size,
            )
            answering = AnswerStream(
                self._engine_for_run,
                max_in_flight=cfg.max_in_flight,
                retry=cfg.retry,
                sampling=cfg.sampling,
                schema=self.schema,
                # a stop-at-once waits for the end of the answer being written (row and counts)
                on_answer=lambda job, answer: stop.call_shielded(answers.answer, job, answer),
            )
            close_error: StoreError | None = None  # the store refused the last flush or the record
            try:
                self._feed(feeder, answering, answers, stop)
                # A stop signal (once) or the end of the frames: nothing new is admitted, what is
                # in flight is answered and written (for at most the grace period after a signal).
                answering.drain(lambda: self._stopping(stop))
                self.report.status = "interrupted" if stop.requested else "completed"
            except KeyboardInterrupt:  # a second signal, the grace period over, or Ctrl-C elsewhere
                self.report.status = "interrupted"
            except Exception as exc:
                self.report.status = "failed"
                self.report.error = (
                    str(exc) if isinstance(exc, EngineError) else f"{type(exc).__name__}: {exc}"
                )
                raise
            finally:
                stop.disarm()  # nothing interrupts the flush
                self.report.abandoned = len(answering.jobs)  # in flight, never answered: still to do
                self._stopping(stop)
                answering.close()
                feeder.close()
                try:
                    writer.close()
                except StoreError as exc:  # a full disk: the rows not written stay to do
                    close_error = exc
                    if self.report.status != "failed":
                        self.report.status, self.report.error = "failed", str(exc)
                answers.count_rejected()
                if self._engine is not None:
                    self._engine.close()
                self._notify()
                try:
                    store.write_run(self._run_record(started_at))
                except StoreError as exc:  # the record stays `running`; the next run marks it crashed
                    close_error = close_error or exc
        if close_error is not None:  # raised here only when nothing else is being raised
            raise close_error
        if self.report.status == "interrupted":
            raise RunInterrupted(self.report, stop.signum)
        return self.report

    def _feed(
        self, feeder: Feeder, answering: AnswerStream, answers: AnswerWriter, stop: StopSignals
    ) -> None:
        """Admit the feeder's frames into the engine until they end or a stop is requested; a frame
        listed again is counted a duplicate, once, and not asked again."""
        cfg = self.config
        listing = FirstListing()
        for event in feeder.events(until=lambda: stop.requested):
            if listing.again(event):
                self.report.duplicates += 1
                continue
            if isinstance(event, IssueEvent):
                issue = event.issue
                self.report.bad_input += 1
                self.report.issues.append(str(issue))
                if cfg.strict:
                    raise DatasetError(
                        issue.file, issue.record, issue.reason, hint="drop --strict to skip bad input"
                    )
                answers.issue(issue, cfg.dataset)
            elif isinstance(event, CrashEvent):
                raise FeederError(event.worker, event.text)
            elif isinstance(event, SkippedEvent):
                self.report.frames_seen += 1
                self.report.skipped += 1
                answers.frame(event.frame_row)
            elif isinstance(event, DoneEvent):
                self.report.frames_seen += 1
                self.report.already_done += 1
            elif isinstance(event, JobEvent):
                if cfg.limit is not None and self.report.submitted >= cfg.limit:
                    break
                # A full engine is waited on here: a signal meanwhile admits nothing more.
                if not answering.wait_for_room(lambda: stop.requested):
                    break
                self.report.frames_seen += 1
                answers.frame(event.frame_row)
                if answering.submit(event.job):
                    self.report.submitted += 1
                else:  # the same caption id is in flight (a frame listed twice)
                    self.report.duplicates += 1
            answering.poll()
            if stop.requested:
                break
            if not isinstance(event, JobEvent):
                self._notify()
        self._stopping(stop)


class FeederError(PoutineError):
    """A feeder worker died: one line for the user, the worker's traceback for ``POUTINE_LABEL_DEBUG``."""

    def __init__(self, worker: int, text: str) -> None:
        last = next((line for line in reversed(text.strip().splitlines()) if line.strip()), "no message")
        super().__init__(
            f"feeder worker {worker} failed: {last.strip()}",
            hint="re-run with POUTINE_LABEL_DEBUG=1 for the worker's traceback, and report it; "
            "a re-run resumes",
        )
        self.details = text


class LocalExecutor:
    """``run --executor local``: one :class:`CaptionRun` in this process."""

    name: ClassVar[str] = "local"

    def execute(self, config: RunConfig, progress: ProgressCallback | None) -> RunReport:
        return CaptionRun(config, progress=progress).execute()
