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

import contextlib
import json
import os
import platform
import socket
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from importlib import metadata
from typing import Any

from poutine_label import __version__
from poutine_label.answers import Answer
from poutine_label.audit.flags import check_rows, prepare_redo
from poutine_label.errors import ConfigError, DatasetError, EngineError, PoutineError, StoreError
from poutine_label.hashing import content_hash
from poutine_label.identity import model_identity
from poutine_label.pipeline.answering import AnswerStream
from poutine_label.pipeline.config import RunConfig
from poutine_label.pipeline.feeder import (
    NO_FUTURE_REASON,
    CrashEvent,
    DoneEvent,
    Feeder,
    FeedSpec,
    IssueEvent,
    JobEvent,
    SkippedEvent,
)
from poutine_label.pipeline.jobs import Job
from poutine_label.pipeline.rows import Provenance, caption_row, failure_row, issue_row
from poutine_label.pipeline.sharding import Shard
from poutine_label.pipeline.stopping import StopSignals, signal_name
from poutine_label.plugins import (
    Engine,
    EngineConfig,
    get_engine,
    open_reader,
)
from poutine_label.schemas import published_schema, schema_hash
from poutine_label.store import CaptionStore, StoreWriter
from poutine_label.store.locks import LockScope, RunLocks, acquire_run_locks, dead_runs, mark_crashed

__all__ = ["NO_FUTURE_REASON", "CaptionRun", "RunConfig", "RunReport", "resolve_revision"]

VERSION_PACKAGES = ("vllm", "transformers", "torch", "xgrammar", "pyarrow", "duckdb")


def _given(value: Any) -> str | None:
    text = str(value).strip() if value is not None else ""
    return text or None


def resolve_revision(config: RunConfig, engine: Engine | None = None) -> RunConfig:
    """``config`` with one model revision, the one the engine loads and the caption identity names.

    ``--model-revision X`` fills the engine's ``revision`` option (what vllm and transformers load;
    for openai, what the servers are said to serve, unverified); ``--engine-opt revision=Y`` alone
    becomes the run's ``model_revision``. X and Y both, and different, is a ConfigError naming both;
    so is ``--model-revision`` for an engine without a ``revision`` option, which could not load it. With
    ``engine`` (an instance given to the run), the revision it was built with counts as Y.
    Idempotent; raised before the run touches the store (``CaptionRun.__init__``).
    """
    asked = _given(config.model_revision)
    option = _given(config.engine_options.get("revision"))
    if engine is not None:
        option = _given(getattr(getattr(engine, "options", None), "revision", None)) or option
    if asked is None and option is None:
        return config
    if asked is not None and option is not None and asked != option:
        raise ConfigError(
            f"--model-revision {asked} and --engine-opt revision={option} name different revisions",
            hint="give the revision once, with --model-revision",
        )
    revision = asked or option
    options_model = type(engine).Options if engine is not None else get_engine(config.engine).Options
    if "revision" not in options_model.model_fields:
        if asked is None:  # --engine-opt revision= alone: the engine's options name the unknown option
            return config
        raise ConfigError(
            f"--model-revision {revision}: engine {config.engine!r} cannot load a chosen revision "
            "(it has no 'revision' option)",
            hint="drop --model-revision, or use an engine that loads revisions (vllm, transformers)",
        )
    return replace(
        config, model_revision=revision, engine_options={**config.engine_options, "revision": revision}
    )


@dataclass
class RunReport:
    run_id: str
    frames_seen: int = 0
    already_done: int = 0
    skipped: int = 0
    bad_input: int = 0
    submitted: int = 0
    captions: int = 0
    failures: int = 0
    duplicates: int = 0
    rejected: int = 0  # rows the store could not take (StoreWriter.rejected), named in issues
    flagged: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    image_tokens: int = 0
    elapsed_s: float = 0.0
    abandoned: int = 0  # requests in flight when the run stopped at once (their frames stay to do)
    status: str = "running"  # running | completed | interrupted | failed (| crashed, set by others)
    stopped_by: str | None = None  # the signal that interrupted the run (SIGINT, SIGTERM, SIGHUP)
    error: str | None = None
    issues: list[str] = field(default_factory=list)
    not_stored: list[str] = field(default_factory=list)  # one line per rejected row

    def to_json(self) -> dict[str, Any]:
        lists = {"issues": self.issues[:100], "not_stored": self.not_stored[:100]}
        return {k: v for k, v in self.__dict__.items() if k not in lists} | lists


ProgressCallback = Callable[[RunReport], None]


def new_run_id(shard: Shard) -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"{stamp}-{uuid.uuid4().hex[:8]}-s{shard.label}"


def package_versions() -> dict[str, str]:
    versions = {"poutine-label": __version__, "python": platform.python_version()}
    for name in VERSION_PACKAGES:
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[name] = metadata.version(name)
    return versions


class CaptionRun:
    """One run (one shard) over one reader into one store. ``execute`` may be called once."""

    def __init__(
        self,
        config: RunConfig,
        *,
        run_id: str | None = None,
        progress: ProgressCallback | None = None,
        engine: Engine | None = None,
    ):
        """``engine``: an engine instance to use instead of loading ``config.engine`` (benchmarks,
        tests); the run still closes it at the end."""
        config = resolve_revision(config, engine)
        self.config = config
        self.run_id = run_id or new_run_id(config.shard)
        self.progress = progress
        self.report = RunReport(self.run_id)
        self.schema = published_schema()
        self.schema_hash = schema_hash()
        self.model = model_identity(config.model, config.model_revision)
        self._engine: Engine | None = engine
        self._engine_info: dict[str, Any] = engine.info() if engine is not None else {}
        self._lock_paths: list[str] = []
        self._prov: Provenance | None = None
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ stages
    def _engine_for_run(self) -> Engine:
        if self._engine is None:
            cls = get_engine(self.config.engine)
            self._engine = cls(EngineConfig(self.config.model, dict(self.config.engine_options)))
            self._engine_info = self._engine.info()
        return self._engine

    def _provenance(self) -> Provenance:
        """The same for every row of the run: built once, after the engine reported its revision."""
        if self._prov is None:
            self._prov = self._build_provenance()
        return self._prov

    def _build_provenance(self) -> Provenance:
        return Provenance(
            model=self.model["name"],
            model_revision=self._engine_info.get("revision") or self.model["revision"],
            engine=self.config.engine,
            schema_hash=self.schema_hash,
            sampling_json=json.dumps(self.config.sampling.to_json(), sort_keys=True),
            image_policy_json=json.dumps(self.config.image_policy.to_json(), sort_keys=True),
            run_id=self.run_id,
        )

    def _write_answer(self, job: Job, answer: Answer, writer: StoreWriter) -> None:
        """One final answer, written the moment it arrives: a caption and its checks, or a failure.
        The token counts added up are the answer policy's validated ones (None: not counted)."""
        self.report.prompt_tokens += answer.prompt_tokens or 0
        self.report.completion_tokens += answer.completion_tokens or 0
        self.report.image_tokens += job.image_tokens
        prov = self._provenance()
        if answer.ok:
            row = caption_row(job, answer, prov)
            with writer.group():  # the caption and its checks land in the same flush
                if writer.add("captions", row):
                    self.report.captions += 1
                    checks = check_rows(row, self.run_id)
                    writer.add_many("checks", checks)
                    self.report.flagged += any(c["status"] == "flag" for c in checks)
                else:
                    self.report.duplicates += 1
        else:
            writer.add("failures", failure_row(job, answer, prov))
            self.report.failures += 1
        self._count_rejected(writer)
        self._notify()

    def _count_rejected(self, writer: StoreWriter) -> None:
        """Rows the writer could not store, so that the counts stay those of the rows written: a
        rejected caption was stored as a failure instead; a rejected failure is not in the table
        (``rejected`` and ``not_stored`` name it)."""
        for rejected in writer.take_rejected():
            self.report.rejected += 1
            if rejected.table == "captions":
                self.report.captions -= 1
                self.report.failures += 1
            elif rejected.table == "failures":
                self.report.failures -= 1
            self.report.not_stored.append(str(rejected))

    def _notify(self) -> None:
        self.report.elapsed_s = time.monotonic() - self._t0
        if self.progress is not None:
            self.progress(self.report)

    def _run_record(self, started_at: str) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "started_at": started_at,
            "finished_at": None
            if self.report.status == "running"
            else datetime.now(UTC).isoformat(timespec="seconds"),
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "locks": self._lock_paths,
            "shard": {"index": self.config.shard.index, "count": self.config.shard.count},
            "config": self.config.to_json(),
            "model": self.model,
            "engine_info": {k: v for k, v in self._engine_info.items() if k != "versions"},
            "versions": {**package_versions(), **self._engine_info.get("versions", {})},
            **{
                f"count_{k}": v
                for k, v in self.report.to_json().items()
                if isinstance(v, int) and k != "run_id"
            },
            "elapsed_s": round(self.report.elapsed_s, 3),
            "status": self.report.status,
            "stopped_by": self.report.stopped_by,
            "error": self.report.error,
        }

    def lock_scopes(self) -> list[LockScope]:
        """One lock scope per split the run walks (resolved as the feeder resolves them, so that
        ``--split training`` and the default that means ``training`` are the same frames)."""
        cfg = self.config
        reader = open_reader(cfg.dataset, cfg.root, cfg.reader_options)
        splits: list[str | None] = list(reader.default_annotation_splits(cfg.split))
        if None in splits:  # every split: lock each, so that a run of one split conflicts
            splits = list(reader.splits()) or [None]
        identity = {
            "dataset": cfg.dataset,
            "model": self.model,
            "sampling": cfg.sampling.to_json(),
            "images": cfg.image_policy.to_json(),
            "schema": self.schema_hash,
        }
        return [
            LockScope(
                content_hash({**identity, "split": split}).split(":")[-1][:24],
                {"dataset": cfg.dataset, "split": split or "(all)", "model": self.model["name"]},
            )
            for split in splits
        ]

    # ------------------------------------------------------------------ run
    def execute(self) -> RunReport:
        cfg = self.config
        scopes = self.lock_scopes()  # opens the reader: a missing --root is one line before a store is made
        store = CaptionStore.open(cfg.store, create=True)
        started_at = datetime.now(UTC).isoformat(timespec="seconds")
        holder = {"run_id": self.run_id, "started_at": started_at}
        with acquire_run_locks(store.root, scopes, cfg.shard.index, cfg.shard.count, holder) as locks:
            return self._execute_locked(store, locks, started_at)

    def _locked_spec(self, store: CaptionStore, locks: RunLocks) -> FeedSpec:
        """Once the locks are held (either executor): the run's feed spec, from the done set."""
        self._lock_paths = locks.paths
        # Runs of this host that died without closing their record (their lock is free).
        mark_crashed(store.root, dead_runs(store.root, host=socket.gethostname()))
        cfg = self.config
        # Read after the lock is held: a run that finished just before sees its captions done.
        done = store.caption_ids() if "failed" in cfg.redo else store.done_ids()
        return FeedSpec(
            dataset=cfg.dataset,
            root=str(cfg.root),
            reader_options=cfg.reader_options,
            split=cfg.split,
            image_policy=cfg.image_policy,
            sampling=cfg.sampling,
            schema_hash=self.schema_hash,
            model=self.model,
            shard=cfg.shard,
            done=frozenset(done),
            redo=prepare_redo(store) if "flagged" in cfg.redo else {},
        )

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
                on_answer=lambda job, answer: stop.call_shielded(self._write_answer, job, answer, writer),
            )
            close_error: StoreError | None = None  # the store refused the last flush or the record
            try:
                self._feed(feeder, answering, writer, stop)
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
                self._count_rejected(writer)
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

    def _feed(self, feeder: Feeder, answering: AnswerStream, writer: StoreWriter, stop: StopSignals) -> None:
        """Admit the feeder's frames into the engine until they end or a stop is requested."""
        cfg = self.config
        for event in feeder.events(until=lambda: stop.requested):
            if isinstance(event, IssueEvent):
                issue = event.issue
                self.report.bad_input += 1
                self.report.issues.append(str(issue))
                if cfg.strict:
                    raise DatasetError(
                        issue.file, issue.record, issue.reason, hint="drop --strict to skip bad input"
                    )
                writer.add("frames", issue_row(issue, cfg.dataset, self.run_id))
            elif isinstance(event, CrashEvent):
                raise FeederError(event.worker, event.text)
            elif isinstance(event, SkippedEvent):
                self.report.frames_seen += 1
                self.report.skipped += 1
                writer.add("frames", {**event.frame_row, "run_id": self.run_id})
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
                writer.add("frames", {**event.frame_row, "run_id": self.run_id})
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

    def _stopping(self, stop: StopSignals) -> float | None:
        """Seconds left to drain after a stop signal (None: none came, or no bound); the first time
        a signal is seen, the report names it and the progress hears of it (in this thread)."""
        if stop.requested and self.report.stopped_by is None:
            self.report.stopped_by = signal_name(stop.signum)
            self._notify()
        return stop.remaining_s()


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


class RunInterrupted(KeyboardInterrupt):
    """Raised after a run stopped on a signal (drained, or at once); carries the report of what
    was done and the first signal (``signum``; None for a KeyboardInterrupt raised otherwise)."""

    def __init__(self, report: RunReport, signum: int | None = None) -> None:
        super().__init__("interrupted")
        self.report = report
        self.signum = signum
