"""The run frame both executors share: identity, locks, done set, provenance and run record.

:class:`RunBase` is what a run is before it is executed somewhere: its resolved configuration
(:func:`resolve_revision`), its id, its :class:`~poutine_label.pipeline.report.RunReport`, the
store locks of its frames (``lock_scopes``, taken by ``execute``), the feed spec read from the
done set once they are held (``_locked_spec``), the provenance of its rows and its run record.
An executor subclasses it and implements ``_execute_locked``: the local run
(``pipeline/runner.py``) and the Ray driver (``pipeline/ray_executor.py``) build on this module
and never on each other. :class:`Executor` is the interface ``executors.py`` selects them by.

:class:`FirstListing` keeps one request per frame: a frame listed twice by its reader is
answered once, and counted once (as a ``duplicate`` the second time), under either executor.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import socket
import time
import uuid
from abc import ABC, abstractmethod
from dataclasses import replace
from datetime import UTC, datetime
from importlib import metadata
from typing import Any, ClassVar, Protocol

from poutine_label import __version__
from poutine_label.audit.flags import prepare_redo
from poutine_label.errors import ConfigError
from poutine_label.hashing import content_hash
from poutine_label.identity import model_identity
from poutine_label.pipeline.config import RunConfig
from poutine_label.pipeline.feeder import DoneEvent, Event, FeedSpec, JobEvent, SkippedEvent
from poutine_label.pipeline.report import ProgressCallback, RunReport
from poutine_label.pipeline.rows import Provenance
from poutine_label.pipeline.sharding import Shard
from poutine_label.pipeline.stopping import StopSignals, signal_name
from poutine_label.pipeline.writing import AnswerWriter, count_rejected
from poutine_label.plugins import Engine, EngineConfig, get_engine, open_reader
from poutine_label.schemas import published_schema, schema_hash
from poutine_label.store import CaptionStore, StoreWriter
from poutine_label.store.locks import LockScope, RunLocks, acquire_run_locks, dead_runs, mark_crashed

__all__ = [
    "Executor",
    "FirstListing",
    "RunBase",
    "build_provenance",
    "load_engine",
    "new_run_id",
    "package_versions",
    "resolve_revision",
]

VERSION_PACKAGES = ("vllm", "transformers", "torch", "xgrammar", "pyarrow", "duckdb")


class Executor(Protocol):
    """How ``run --executor NAME`` runs a configured run to its report."""

    name: ClassVar[str]

    def execute(self, config: RunConfig, progress: ProgressCallback | None) -> RunReport: ...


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
    Idempotent; raised before the run touches the store (``RunBase.__init__``).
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


def new_run_id(shard: Shard) -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"{stamp}-{uuid.uuid4().hex[:8]}-s{shard.label}"


def package_versions() -> dict[str, str]:
    versions = {"poutine-label": __version__, "python": platform.python_version()}
    for name in VERSION_PACKAGES:
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[name] = metadata.version(name)
    return versions


def load_engine(config: RunConfig) -> Engine:
    """The engine plugin ``config.engine``, built with the run's model and engine options."""
    return get_engine(config.engine)(EngineConfig(config.model, dict(config.engine_options)))


def build_provenance(config: RunConfig, run_id: str, engine_info: dict[str, Any]) -> Provenance:
    """What produced the run's rows; the revision is the one the engine reported, if it did."""
    model = model_identity(config.model, config.model_revision)
    return Provenance(
        model=model["name"],
        model_revision=engine_info.get("revision") or model["revision"],
        engine=config.engine,
        schema_hash=schema_hash(),
        sampling_json=json.dumps(config.sampling.to_json(), sort_keys=True),
        image_policy_json=json.dumps(config.image_policy.to_json(), sort_keys=True),
        run_id=run_id,
    )


def _listed_key(event: Event) -> str | None:
    if isinstance(event, JobEvent | SkippedEvent):
        return str(event.frame_row["frame_key"])
    if isinstance(event, DoneEvent):
        return event.frame_key
    return None


class FirstListing:
    """The frame keys seen so far in one stream of events (a run's, or one Ray partition's: a key
    names its scenario, and a scenario is read by one partition, so that is exact)."""

    def __init__(self) -> None:
        self._seen: set[str] = set()

    def again(self, event: Event) -> bool:
        """True when ``event``'s frame was listed before in this stream (answer it once)."""
        key = _listed_key(event)
        if key is None:
            return False
        if key in self._seen:
            return True
        self._seen.add(key)
        return False


class RunBase(ABC):
    """One run (one shard) over one reader into one store. ``execute`` may be called once."""

    name: ClassVar[str]  # the executor's, in the run record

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

    # ------------------------------------------------------------------ parts
    def _engine_for_run(self) -> Engine:
        if self._engine is None:
            self._engine = load_engine(self.config)
            self._engine_info = self._engine.info()
        return self._engine

    def _provenance(self) -> Provenance:
        """The same for every row of the run: built once, after the engine reported its revision."""
        if self._prov is None:
            self._prov = self._build_provenance()
        return self._prov

    def _build_provenance(self) -> Provenance:
        return build_provenance(self.config, self.run_id, self._engine_info)

    def answer_writer(self, writer: StoreWriter) -> AnswerWriter:
        """The run's answers into ``writer``, counted in the run's report (progress after each)."""
        return AnswerWriter(writer, self.report, self._provenance, on_change=self._notify)

    def _count_rejected(self, writer: StoreWriter) -> None:
        count_rejected(self.report, writer)

    def _notify(self) -> None:
        self.report.elapsed_s = time.monotonic() - self._t0
        if self.progress is not None:
            self.progress(self.report)

    def _stopping(self, stop: StopSignals) -> float | None:
        """Seconds left to drain after a stop signal (None: none came, or no bound); the first time
        a signal is seen, the report names it and the progress hears of it (in this thread)."""
        if stop.requested and self.report.stopped_by is None:
            self.report.stopped_by = signal_name(stop.signum)
            self._notify()
        return stop.remaining_s()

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
            **{f"count_{k}": v for k, v in self.report.counters().items()},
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

    @abstractmethod
    def _execute_locked(self, store: CaptionStore, locks: RunLocks, started_at: str) -> RunReport:
        """The run itself, once its locks are held (``_locked_spec`` reads the done set)."""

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
            done=done,
            redo=prepare_redo(store) if "flagged" in cfg.redo else {},
        )
