"""``run --executor ray``: the local run's stages as a streaming Ray Data pipeline on a cluster.

The driver (this process) holds the run's locks, reads the done set, writes the run record and
sums the outcomes; the work happens in Ray:

1. **work units**: ``P`` rows, one per partition of the scenarios (``--ray-partitions``, default
   the cluster's CPUs; 1 with ``--limit``, which means the reader's first frames). Partition ``p``
   owns the scenarios whose name hashes to ``p`` (the feeder's ``stable_bucket``), so a clip is
   decoded by one task;
2. **frames and prompts** (``flat_map``, CPU tasks that Ray re-runs when their worker dies): each
   runs the feeder's :func:`~poutine_label.pipeline.feeder.frame_events` for its partition (reader,
   bad input, the done-set filter, decoding, resizing, rendering) and emits one row per event.
   Images cross the process boundary as PNG bytes: lossless, so the engine sees the local run's
   pixels;
3. **engine actors** (``map_batches`` with :class:`EngineActor`, ``--engine-actors`` of them, each
   reserving the engine's GPUs and ``--cpus-per-actor`` CPUs, 1 by default,
   :func:`engine_resources`; at most as many reader tasks run at once as the CPUs left allow, and
   a cluster that leaves none, or lacks the actors' GPUs, is refused before anything is
   scheduled, :func:`reader_slots`): each builds the engine plugin once, holds up to
   ``BATCHES_PER_ACTOR`` batches at once and answers all of them through one
   :class:`AnswerStream` (answer policy, retries, in-flight bound), so that its engine stays full
   across batch boundaries; writes frames, captions (each with its checks, in one group) and
   failures with the local run's :class:`AnswerWriter` over its own :class:`StoreWriter` into the
   part folder ``<run_id>-a<id>`` (two actors never write the same file; the rows carry the run's
   id), flushes each batch when its last answer is written and returns one small outcome row per
   event. A frame listed twice is dropped by its reader task (one ``duplicate`` row);
4. **the driver** iterates the outcomes: progress, the local run's :class:`RunReport`, and
   ``runs/<run_id>.json`` naming the executor and the cluster's nodes and resources.

Ray Data's streaming executor bounds the blocks queued between stages (back-pressure): no stage
materialises the dataset, and the readers run ahead of the engines by a few blocks only.

Faults. Reader tasks are re-run by Ray. An engine actor that dies is restarted and the batches it
held are asked again (Ray Data's actor pools default to ``max_restarts=-1`` and
``max_task_retries=-1``; an actor that dies while starting counts against
``DataContext.max_consecutive_actor_init_deaths``): what the dead actor had not
flushed is lost with it and written by the retry; what it had flushed is in the store, and the
retry's writer (which reads the stored caption ids when the actor starts) drops it, while the
``captions`` view keeps one row per caption id in any case. A killed driver releases its locks;
the next run (either executor) resumes from the store.

Stopping (a signal to the driver, as for a local run: SIGINT, SIGTERM or SIGHUP): the first
writes a stop marker into the store (``locks/stop-<run_id>``); the reader tasks stop emitting when
they see it, the actors take no new batch (the rows queued between the stages are dropped: their
frames stay to do), answer and flush the batches they hold, and the run ends ``interrupted`` (exit
128 + the signal's number). A second signal, or the end of ``--grace-s``, leaves at once: Ray
cancels the actors, and only their unflushed batches are lost. A run that did not complete
reports its captions and failures as the store holds them (the outcomes of the batches in the
actors never reach the driver). The marker lives in the store because the store is the one
folder every node shares.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import pickle
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from functools import partial
from pathlib import Path
from typing import Any, ClassVar, cast

import duckdb
from PIL import Image

from poutine_label import errors
from poutine_label.answers import Answer
from poutine_label.chat import ChatMessage
from poutine_label.errors import ConfigError, DatasetError, EngineError, MissingExtraError, PoutineError
from poutine_label.frames import ReaderIssue
from poutine_label.pipeline.answering import WAIT_S, AnswerStream
from poutine_label.pipeline.base import FirstListing, RunBase, build_provenance, load_engine
from poutine_label.pipeline.config import RunConfig
from poutine_label.pipeline.feeder import Event, FeedSpec, IssueEvent, JobEvent, SkippedEvent, frame_events
from poutine_label.pipeline.jobs import Job
from poutine_label.pipeline.report import ProgressCallback, RunInterrupted, RunReport
from poutine_label.pipeline.rows import Provenance
from poutine_label.pipeline.stopping import StopSignals
from poutine_label.pipeline.writing import AnswerWriter
from poutine_label.plugins import Engine
from poutine_label.schemas import published_schema
from poutine_label.store import CaptionStore, fetch_row
from poutine_label.store.layout import LOCKS
from poutine_label.store.locks import RunLocks

__all__ = ["EngineActor", "RayCaptionRun", "RayExecutor", "engine_resources"]

STOP_CHECK_S = 0.5  # how often a reader task looks for the stop marker
DEFAULT_BATCH = 64  # --ray-batch-size without --max-in-flight (the engine's bound is not known here)
BATCHES_PER_ACTOR = 16  # batches an engine actor holds at once (ray.data.llm: max_concurrent_batches)
BATCH_SHARE = 4  # the default batch: a quarter of --max-in-flight, so the batches held are 4 x the bound
READER_BLOCK_BYTES = 1 << 20  # Ray Data's target block size for the reader tasks' rows (see _dataset)
ROOM_WAIT_S = 0.02  # how long an actor's pump waits on the engine while its stream has room
DEFAULT_ACTOR_CPUS = 1.0  # what an engine actor reserves (--cpus-per-actor)
READER_CPUS = 1.0  # what a reader task reserves (Ray's default for a task)


def require_ray() -> Any:
    try:
        import ray
        import ray.data
    except ImportError:
        raise MissingExtraError("ray", "ray") from None
    return ray


# ----------------------------------------------------------------------------- events as rows
def _map_parts(
    messages: Sequence[Mapping[str, object]], change: Callable[[dict[str, Any]], dict[str, Any]]
) -> list[Mapping[str, object]]:
    """Copies of the messages with ``change(part)`` applied to every content part."""
    out: list[Mapping[str, object]] = []
    for message in messages:
        content = message.get("content")
        if not isinstance(content, list):
            out.append(message)
            continue
        out.append(
            {**message, "content": [change(part) if isinstance(part, dict) else part for part in content]}
        )
    return out


def _pack_part(part: dict[str, Any]) -> dict[str, Any]:
    image = part.get("image")
    if not isinstance(image, Image.Image):
        return part
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", compress_level=1)
    return {**part, "image": None, "png": buffer.getvalue()}


def _unpack_part(part: dict[str, Any]) -> dict[str, Any]:
    if "png" not in part:
        return part
    image = Image.open(io.BytesIO(part["png"]))
    image.load()
    return {k: v for k, v in part.items() if k != "png"} | {"image": image}


def _pack_messages(messages: list[ChatMessage]) -> list[ChatMessage]:
    """Copies of the messages with each PIL image as PNG bytes (``png``): lossless.

    The packed image parts carry a ``png`` key that :class:`~poutine_label.chat.ImagePart` does not
    declare (and ``image`` is None); they only live inside a pickled payload, until
    :func:`_unpack_messages` restores the image.
    """
    return cast("list[ChatMessage]", _map_parts(messages, _pack_part))


def _unpack_messages(messages: list[ChatMessage]) -> list[ChatMessage]:
    return cast("list[ChatMessage]", _map_parts(messages, _unpack_part))


def encode_event(event: Event) -> dict[str, Any]:
    """A feeder event as a Ray Data row: its kind and the pickled event (images as PNG)."""
    if isinstance(event, JobEvent):
        event = replace(event, job=replace(event.job, messages=_pack_messages(event.job.messages)))
    return {"kind": event.kind, "payload": pickle.dumps(event, protocol=5)}


def decode_event(payload: bytes) -> Event:
    event = pickle.loads(payload)
    if isinstance(event, JobEvent):
        event = replace(event, job=replace(event.job, messages=_unpack_messages(event.job.messages)))
    return event


DUPLICATE = "duplicate"  # the kind of a row for a frame listed again in its partition


def partition_events(
    row: dict[str, Any], *, spec: Any, partitions: int, limit: int | None, stop_path: str
) -> Iterator[dict[str, Any]]:
    """Stage 2: the events of one partition, until the stop marker appears (or ``limit`` jobs). A
    frame listed again is one small ``duplicate`` row: it reaches no engine."""
    ray = require_ray()
    feed: FeedSpec = ray.get(spec) if isinstance(spec, ray.ObjectRef) else spec
    jobs, checked = 0, time.monotonic()
    listing = FirstListing()
    node = ray.get_runtime_context().get_node_id()  # the run record names the nodes that read
    for event in frame_events(feed, int(row["partition"]), partitions):
        if time.monotonic() - checked >= STOP_CHECK_S:
            checked = time.monotonic()
            if os.path.exists(stop_path):
                return
        if listing.again(event):
            yield {"kind": DUPLICATE, "payload": b"", "node": node}
            continue
        if isinstance(event, JobEvent):
            if limit is not None and jobs >= limit:
                return
            jobs += 1
        yield {**encode_event(event), "node": node}


# ----------------------------------------------------------------------------- engine actors
def _report_change(report: RunReport, step: Callable[[], None]) -> tuple[dict[str, int], list[str]]:
    """Run ``step``; returns what it changed in ``report``: the counters, and the rows not stored."""
    before, listed = report.counters(), len(report.not_stored)
    step()
    delta = {k: v - before[k] for k, v in report.counters().items() if v != before[k]}
    return delta, report.not_stored[listed:]


@dataclass
class _Batch:
    """One batch an actor holds: its outcome rows and the caption ids still to answer."""

    events: list[tuple[str, bytes]]
    readers: set[str] = field(default_factory=set)  # the nodes whose reader tasks made its rows
    rows: list[dict[str, Any]] = field(default_factory=list)
    waiting: set[str] = field(default_factory=set)
    submitted: bool = False
    done: threading.Event = field(default_factory=threading.Event)
    waiter: tuple[asyncio.AbstractEventLoop, asyncio.Future[None]] | None = None  # the call's

    def release(self) -> None:
        """Hand the batch back to its call (from the pump thread)."""
        self.done.set()
        if self.waiter is not None:
            loop, future = self.waiter
            loop.call_soon_threadsafe(_resolve, future)


def _resolve(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


class EngineActor:
    """Stage 3, one per ``--engine-actors``: the engine, the answer policy and a writer of its own.

    An async actor, as ``ray.data.llm``'s engine stage: Ray Data runs up to ``BATCHES_PER_ACTOR``
    calls at once on the actor's event loop (and, within one task, several of its batches). Each
    call hands its rows to the actor's one pump thread and awaits them; the pump owns the engine
    stream and the writer: it admits the jobs of every batch it holds into the one stream (while
    fewer than the in-flight bound are in flight), writes each answer as it finishes
    (:class:`~poutine_label.pipeline.writing.AnswerWriter`, the local run's writing, with the
    driver's run id and provenance) and returns a batch to its call, flushed, the moment its last
    answer is written. So the engine never drains at a batch's end: the next batches' jobs are
    already in the stream.
    """

    def __init__(self, config: RunConfig, run_id: str, stop_path: str = "") -> None:
        self.config = config
        self.stop_path = stop_path
        self.writer_id = f"{run_id}-a{uuid.uuid4().hex[:8]}"
        store = CaptionStore.open(config.store)
        writer = store.writer(
            self.writer_id, flush_rows=config.flush_rows, flush_seconds=config.flush_seconds
        )
        self.report = RunReport(run_id)  # what this actor wrote; the driver sums the deltas
        self.answers = AnswerWriter(writer, self.report, self._provenance)
        self._engine: Engine | None = None
        self._engine_info: dict[str, Any] = {}
        self._prov: Provenance | None = None
        self.answering = AnswerStream(
            self._load_engine,
            max_in_flight=config.max_in_flight,
            retry=config.retry,
            sampling=config.sampling,
            schema=published_schema(),
            on_answer=self._on_answer,
        )
        self._owner: dict[str, tuple[_Batch, dict[str, Any]]] = {}  # caption id -> its batch and row
        self._inbox: list[_Batch] = []
        self._held: list[_Batch] = []  # taken by the pump, not yet returned
        self._wake = threading.Condition()
        self._failure: BaseException | None = None
        self._closed = False
        self._where = {
            "writer": self.writer_id,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "node": require_ray().get_runtime_context().get_node_id(),
        }
        self._pump = threading.Thread(target=self._pump_main, daemon=True, name="engine-pump")
        self._pump.start()

    # ------------------------------------------------------------------ calls (Ray's threads)
    async def __call__(self, batch: dict[str, Any]) -> dict[str, list[str]]:
        if self._stopped():
            return {"outcome": []}  # the run was stopped: admit nothing more (its frames stay to do)
        loop = asyncio.get_running_loop()
        held = _Batch(
            list(zip(batch["kind"], (bytes(p) for p in batch["payload"]), strict=True)),
            {str(n) for n in batch["node"]},
            waiter=(loop, loop.create_future()),
        )
        with self._wake:
            queued = self._failure is None
            if queued:
                self._inbox.append(held)
                self._wake.notify()
        if queued:
            assert held.waiter is not None
            await held.waiter[1]
        failure = self._failure
        if isinstance(failure, PoutineError):
            # Ray Data hands the driver a UserCodeException without its cause: the error travels as
            # a row, after what was answered is written (as the local run keeps it).
            error = {"type": type(failure).__name__, "message": str(failure), "hint": failure.hint}
            return {"outcome": [json.dumps({"kind": "error", "error": error})]}
        if failure is not None:
            raise failure
        return {"outcome": [json.dumps(r, default=str) for r in held.rows]}

    def _stopped(self) -> bool:
        return bool(self.stop_path) and os.path.exists(self.stop_path)

    # ------------------------------------------------------------------ the pump (one thread)
    def _pump_main(self) -> None:
        try:
            while not self._closed:
                with self._wake:
                    if not self._inbox and not self.answering.in_flight:
                        self._wake.wait(WAIT_S)
                    taken, self._inbox = self._inbox, []
                for held in taken:
                    self._admit(held)
                # Nothing more to admit now: a partial chunk goes to a chunk-only engine. A stream
                # with room is looked at often, so that a batch that comes meanwhile starts soon.
                wait = WAIT_S if not self.answering.has_room else ROOM_WAIT_S
                self.answering.step(wait, flush=not self._inbox)
        except BaseException as exc:  # every call waiting gets it; what was answered is written
            with self._wake:
                self._failure = exc
                with contextlib.suppress(Exception):
                    self.answers.writer.flush()
                for held in [*self._held, *self._inbox]:
                    held.release()

    def _admit(self, held: _Batch) -> None:
        """Write the batch's frames and submit its jobs (waiting, and writing answers of every
        batch held, while the stream is full)."""
        self._held.append(held)
        if self._stopped():  # taken before the stop, not yet admitted: its frames stay to do
            held.submitted = True
            self._finish(held)
            return
        for kind, payload in held.events:
            if kind == DUPLICATE:
                held.rows.append({"kind": DUPLICATE, "delta": {"duplicates": 1}})
                continue
            row = self._admit_event(held, decode_event(payload))
            held.rows.append(row)
        held.events = []  # the prompts are in the stream now (or answered)
        held.submitted = True
        self._finish(held)

    def _admit_event(self, held: _Batch, event: Event) -> dict[str, Any]:
        row: dict[str, Any] = {"kind": event.kind, "delta": {}}
        if isinstance(event, IssueEvent):
            issue: ReaderIssue = event.issue
            row["issue"] = {"file": issue.file, "record": issue.record, "reason": issue.reason}
            row["issue_text"] = str(issue)
            if not self.config.strict:  # --strict: the driver stops at the first one
                self.answers.issue(issue, self.config.dataset)
        elif isinstance(event, SkippedEvent):
            self.answers.frame(event.frame_row)
        elif isinstance(event, JobEvent):
            job: Job = event.job
            self.answers.frame(event.frame_row)
            if job.caption_id in self._owner:  # the same caption id is in flight
                row["delta"] = {"duplicates": 1}
                return row
            row["delta"] = {"submitted": 1}
            held.waiting.add(job.caption_id)
            self._owner[job.caption_id] = (held, row)
            self.answering.submit(job)
        return row

    def _on_answer(self, job: Job, answer: Answer) -> None:
        delta, not_stored = _report_change(self.report, lambda: self.answers.answer(job, answer))
        held, row = self._owner.pop(job.caption_id)
        for key, value in delta.items():
            row["delta"][key] = row["delta"].get(key, 0) + value
        row["not_stored"] = row.get("not_stored", []) + not_stored
        held.waiting.discard(job.caption_id)
        self._finish(held)

    def _finish(self, held: _Batch) -> None:
        """A batch whose jobs are all answered: flushed (a dead actor loses at most the batches it
        holds), then handed back to its call with the rows the flush refused."""
        if not held.submitted or held.waiting or held.done.is_set():
            return
        self.answers.writer.flush()
        delta, not_stored = _report_change(self.report, self.answers.count_rejected)
        held.rows.append(
            {
                "kind": "batch",
                "delta": delta,
                "not_stored": not_stored,
                "engine_info": self._engine_info,
                "actor": self._where,
                "readers": sorted(held.readers),
            }
        )
        self._held.remove(held)
        held.release()

    def _load_engine(self) -> Engine:
        if self._engine is None:
            self._engine = load_engine(self.config)
            self._engine_info = self._engine.info()
        return self._engine

    def _provenance(self) -> Provenance:
        if self._prov is None:
            self._prov = build_provenance(self.config, self.report.run_id, self._engine_info)
        return self._prov

    def __del__(self) -> None:
        self._closed = True
        try:
            self._pump.join(timeout=2 * WAIT_S)
            self.answering.close()
            self.answers.writer.close()
            if self._engine is not None:
                self._engine.close()
        except Exception:  # shutting down: nothing to report to
            pass


# ----------------------------------------------------------------------------- resources
def engine_resources(config: RunConfig, cluster_gpus: float = 0.0) -> dict[str, Any]:
    """What each engine actor reserves, and the engine options it runs with.

    Returns ``num_gpus``, ``num_cpus``, ``ray_remote_args_fn`` (None, or the function Ray Data
    calls for each actor's scheduling) and ``engine_options``. As ``ray.data.llm`` places vLLM:

    * vllm on one GPU, or with ``distributed_executor_backend=mp``/``uni``: the actor reserves
      ``tensor_parallel_size x pipeline_parallel_size`` GPUs and vLLM runs its workers in them;
    * vllm on more than one GPU otherwise: vLLM's ``ray`` executor backend, the actor reserving no
      GPU, and each actor scheduled into its own placement group of TP x PP bundles of
      ``{"GPU": 1, "CPU": 1}`` (``PACK``; child tasks captured), in which vLLM places its workers,
      across nodes when one node lacks them;
    * transformers: one GPU for ``device=cuda``/``cuda:N``, or for ``auto`` on a cluster with
      GPUs; other engines (openai, plugins): none.

    ``--gpus-per-actor`` overrides the GPU count (and the placement group).
    """
    options = dict(config.engine_options)
    remote_args_fn = None
    vllm: Any = None
    if config.gpus_per_actor is not None:
        gpus = config.gpus_per_actor
    elif config.engine == "vllm":
        from poutine_label.plugins.engines.vllm_engine import VllmOptions  # imports no vllm

        vllm = VllmOptions.parse(options)
        gpus = float(vllm.gpus)
        backend = vllm.distributed_executor_backend or ("ray" if vllm.gpus > 1 else None)
        if backend == "ray":
            options["distributed_executor_backend"] = "ray"
            remote_args_fn = partial(placement_group_strategy, vllm.gpus)
            gpus = 0.0
    elif config.engine == "transformers":
        from poutine_label.plugins.engines.transformers_engine import TransformersOptions  # imports no torch

        device = TransformersOptions.parse(options).device
        gpus = 1.0 if device.startswith("cuda") or (device == "auto" and cluster_gpus >= 1) else 0.0
    else:
        gpus = 0.0
    return {
        "num_gpus": gpus,
        "num_cpus": DEFAULT_ACTOR_CPUS if config.cpus_per_actor is None else config.cpus_per_actor,
        "ray_remote_args_fn": remote_args_fn,
        "bundles": vllm.gpus if remote_args_fn is not None else 0,
        "engine_options": options,
    }


def reader_slots(config: RunConfig, actor: Mapping[str, Any], cluster: Mapping[str, Any]) -> int:
    """How many reader tasks may run at once beside the engine actors; a ConfigError, at once, for
    a configuration that cannot make progress on this cluster.

    The actors' CPUs and GPUs are set aside first and the readers get the whole CPUs left (a reader
    task takes one): readers that took every CPU would leave a restarted actor nowhere to start,
    and actors that take every CPU starve the readers (Ray Data then waits forever). ``cluster``:
    ``ray.cluster_resources()`` when the run starts (an autoscaling cluster: what it has then).
    """
    actors = config.engine_actors
    cpus, gpus = float(cluster.get("CPU", 0)), float(cluster.get("GPU", 0))
    bundles = int(actor.get("bundles") or 0)  # vLLM's ray backend: {GPU: 1, CPU: 1} per bundle
    actor_cpus = float(bundles or actor["num_cpus"])
    actor_gpus = float(bundles or actor["num_gpus"])
    if actor_gpus and actors * actor_gpus > gpus:
        raise ConfigError(
            f"--engine-actors {actors} x {actor_gpus:g} GPU each need {actors * actor_gpus:g} GPUs; "
            f"the Ray cluster has {gpus:g}",
            hint="use fewer --engine-actors, set --gpus-per-actor, or add GPU nodes",
        )
    free = cpus - actors * actor_cpus
    if free < READER_CPUS:
        raise ConfigError(
            f"--engine-actors {actors} x {actor_cpus:g} CPU each leave {max(free, 0.0):g} of the Ray "
            f"cluster's {cpus:g} CPUs to the reader tasks, which need {READER_CPUS:g}: nothing could "
            "be read",
            hint="use fewer --engine-actors, a smaller --cpus-per-actor (an actor that waits on a GPU "
            "or a server needs little CPU), or more CPUs",
        )
    return int(free // READER_CPUS)


def batch_size(config: RunConfig) -> int:
    """The frames of one engine actor's batch (``--ray-batch-size``): by default a quarter of
    ``--max-in-flight``, so that the ``BATCHES_PER_ACTOR`` batches an actor holds are four times the
    in-flight bound, and the stream stays full while the last answers of many batches come in (a
    batch is held until its slowest answer)."""
    if config.ray_batch_size:
        return config.ray_batch_size
    if config.max_in_flight:
        return max(1, -(-config.max_in_flight // BATCH_SHARE))
    return DEFAULT_BATCH


def placement_group_strategy(bundles: int) -> dict[str, Any]:
    """One engine actor's scheduling: a new placement group of ``bundles`` GPU bundles, packed,
    that vLLM's ``ray`` executor backend places its tensor/pipeline-parallel workers in."""
    import ray
    from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

    group = ray.util.placement_group([{"GPU": 1, "CPU": 1}] * bundles, strategy="PACK")
    return {
        "scheduling_strategy": PlacementGroupSchedulingStrategy(
            group, placement_group_capture_child_tasks=True
        )
    }


def cluster_info(ray: Any) -> dict[str, Any]:
    nodes = [
        {
            "node_id": n.get("NodeID"),
            "address": n.get("NodeManagerAddress"),
            "hostname": n.get("NodeManagerHostname"),
            "alive": n.get("Alive"),
            "resources": n.get("Resources", {}),
        }
        for n in ray.nodes()
    ]
    return {"nodes": nodes, "resources": ray.cluster_resources()}


def _mark_stop(stop: Any, path: Path, finished: threading.Event, seen: Callable[[], None]) -> None:
    """Write the stop marker as soon as the first signal is seen (the driver may be waiting on
    Ray), then call ``seen``."""
    while not finished.wait(0.1):
        if stop.requested:
            path.write_text(datetime.now(UTC).isoformat(timespec="seconds") + "\n", encoding="utf-8")
            seen()
            return


def _rebuilt_error(error: dict[str, Any]) -> PoutineError:
    """The actor's error, as its type (a :mod:`poutine_label.errors` class) with message and hint."""
    cls = getattr(errors, str(error.get("type")), None)
    if not (isinstance(cls, type) and issubclass(cls, PoutineError)):
        cls = EngineError
    rebuilt = cls.__new__(cls)
    PoutineError.__init__(rebuilt, str(error.get("message")), hint=error.get("hint"))
    return rebuilt


def _poutine_error(exc: BaseException) -> PoutineError | None:
    """The project error inside what Ray raised for a failed task (its ``cause`` chain)."""
    seen: set[int] = set()
    todo: list[BaseException | None] = [exc]
    while todo:
        current = todo.pop()
        if current is None or id(current) in seen:
            continue
        seen.add(id(current))
        if isinstance(current, PoutineError):
            return current
        todo += [getattr(current, "cause", None), current.__cause__, current.__context__]
    return None


# ----------------------------------------------------------------------------- the driver
class RayCaptionRun(RunBase):
    """The driver of a Ray run: locks, done set, the pipeline, the outcomes, the run record."""

    name: ClassVar[str] = "ray"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._cluster: dict[str, Any] = {}
        self._actors: dict[str, dict[str, Any]] = {}
        self._reader_nodes: set[str] = set()

    def _run_record(self, started_at: str) -> dict[str, Any]:
        record = super()._run_record(started_at)
        record["executor"] = "ray"
        record["cluster"] = {
            **self._cluster,
            "engine_actors": list(self._actors.values()),
            "reader_nodes": sorted(self._reader_nodes),
        }
        return record

    def _connect(self, ray: Any) -> bool:
        """Join the cluster (``--ray-address``, else ``RAY_ADDRESS``, else a local one); True when
        this call started Ray (the run shuts it down at the end)."""
        if ray.is_initialized():
            return False
        ray.init(address=self.config.ray_address, ignore_reinit_error=True, log_to_driver=True)
        return True

    def _dataset(self, ray: Any, spec: FeedSpec, stop_path: Path) -> Any:
        cfg = self.config
        resources = self._cluster.get("resources", {})
        partitions = (
            1 if cfg.limit is not None else cfg.ray_partitions or max(1, int(resources.get("CPU", 1)))
        )
        context = ray.data.DataContext.get_current()
        context.enable_progress_bars = False  # the run's own progress, fed from the actors
        context.print_on_execution_start = False
        # Small blocks out of the readers: a task of the actors' stage gets one bundle of blocks
        # and calls the actor for its batches one after another, so blocks of many batches would
        # let an actor hold only as many batches as there are reader blocks in flight.
        context.target_max_block_size = READER_BLOCK_BYTES
        actor = engine_resources(cfg, float(resources.get("GPU", 0)))
        readers = min(partitions, reader_slots(cfg, actor, resources))  # checked before the run began
        units = ray.data.from_items(
            [{"partition": p} for p in range(partitions)], override_num_blocks=partitions
        )
        events = units.flat_map(
            partition_events,
            num_cpus=READER_CPUS,
            concurrency=readers,  # the actors' share stays free (see reader_slots)
            fn_kwargs={
                "spec": ray.put(spec),
                "partitions": partitions,
                "limit": cfg.limit,
                "stop_path": str(stop_path),
            },
        )
        placement = {"ray_remote_args_fn": actor["ray_remote_args_fn"]} if actor["ray_remote_args_fn"] else {}
        actor_config = replace(cfg, engine_options=actor["engine_options"])
        return events.map_batches(
            EngineActor,
            fn_constructor_kwargs={
                "config": actor_config,
                "run_id": self.run_id,
                "stop_path": str(stop_path),
            },
            **placement,
            batch_size=batch_size(cfg),
            # Several batches per actor at once (as ray.data.llm's max_concurrent_batches: an async
            # actor), all feeding the actor's one stream; Ray sends the next ones ahead.
            compute=ray.data.ActorPoolStrategy(
                size=cfg.engine_actors,
                max_concurrent_calls_per_actor=BATCHES_PER_ACTOR,
                max_tasks_in_flight_per_actor=2 * BATCHES_PER_ACTOR,
            ),
            num_gpus=actor["num_gpus"],
            num_cpus=actor["num_cpus"],
            # Restarts of a dead actor and re-runs of its batches: Ray Data's defaults for an actor
            # pool (max_restarts=-1, max_task_retries=-1; passing them through map_batches'
            # **ray_remote_args is deprecated in Ray 2.61 and goes in 2.64).
        )

    def _take(self, outcome: dict[str, Any]) -> None:
        report, kind = self.report, outcome["kind"]
        if kind == "issue":
            report.bad_input += 1
            report.issues.append(outcome["issue_text"])
            if self.config.strict:
                issue = outcome["issue"]
                raise DatasetError(
                    issue["file"], issue["record"], issue["reason"], hint="drop --strict to skip bad input"
                )
        elif kind in ("skipped", "done", "job"):
            report.frames_seen += 1
            report.skipped += kind == "skipped"
            report.already_done += kind == "done"
        elif kind == "error":
            raise _rebuilt_error(outcome["error"])
        elif kind == "batch":
            self._engine_info = outcome["engine_info"] or self._engine_info
            self._actors[outcome["actor"]["writer"]] = outcome["actor"]
            self._reader_nodes.update(outcome.get("readers", []))
        for key, value in outcome.get("delta", {}).items():
            setattr(report, key, getattr(report, key) + value)
        report.not_stored += outcome.get("not_stored", [])
        self._notify()

    def _count_stored(self, store: CaptionStore) -> None:
        """A run that did not complete: its captions and failures as the store holds them (the
        outcomes of the batches the actors held when the driver left never reached it)."""
        try:
            con = store.connect()
            for view in ("captions", "failures"):
                sql = f"SELECT count(*) FROM {view} WHERE run_id = ?"
                setattr(self.report, view, int(fetch_row(con, sql, [self.run_id])[0]))
        except (PoutineError, OSError, duckdb.Error):  # the summary keeps the outcomes' counts
            pass

    def _execute_locked(self, store: CaptionStore, locks: RunLocks, started_at: str) -> RunReport:
        cfg = self.config
        if cfg.engine_actors < 1:
            raise ConfigError(f"--engine-actors must be at least 1, got {cfg.engine_actors}")
        ray = require_ray()
        started_ray = self._connect(ray)
        self._cluster = cluster_info(ray)
        try:  # a configuration that cannot make progress on this cluster is refused at once
            resources = self._cluster["resources"]
            reader_slots(cfg, engine_resources(cfg, float(resources.get("GPU", 0))), resources)
        except ConfigError:
            if started_ray:
                ray.shutdown()
            raise
        spec = self._locked_spec(store, locks)
        store.write_run(self._run_record(started_at))
        stop_path = store.root / LOCKS / f"stop-{self.run_id}"
        stop_path.parent.mkdir(parents=True, exist_ok=True)
        finished = threading.Event()
        with StopSignals(cfg.grace_s) as stop:
            try:
                threading.Thread(
                    target=_mark_stop,
                    args=(stop, stop_path, finished, lambda: self._stopping(stop)),
                    daemon=True,
                    name="ray-stop",
                ).start()
                dataset = self._dataset(ray, spec, stop_path)
                for row in dataset.iter_rows():
                    stop.call_shielded(self._take, json.loads(row["outcome"]))
                self.report.status = "interrupted" if stop.requested else "completed"
            except KeyboardInterrupt:  # a second signal, or the grace period over: leave at once
                self.report.status = "interrupted"
            except Exception as exc:
                error = _poutine_error(exc)
                self.report.status = "failed"
                shown = error or exc
                self.report.error = (
                    str(shown) if isinstance(shown, EngineError) else f"{type(shown).__name__}: {shown}"
                )
                if error is not None and error is not exc:
                    raise error from exc
                raise
            finally:
                stop.disarm()
                finished.set()
                stop_path.unlink(missing_ok=True)
                self._stopping(stop)
                if started_ray:
                    ray.shutdown()  # the actors stop writing before the store is counted
                if self.report.status != "completed":
                    self._count_stored(store)
                self._notify()
                store.write_run(self._run_record(started_at))
        if self.report.status == "interrupted":
            raise RunInterrupted(self.report, stop.signum)
        return self.report


class RayExecutor:
    """``run --executor ray``: a :class:`RayCaptionRun` driving a Ray Data pipeline."""

    name: ClassVar[str] = "ray"

    def execute(self, config: RunConfig, progress: ProgressCallback | None) -> RunReport:
        return RayCaptionRun(config, progress=progress).execute()
