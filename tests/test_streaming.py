"""The run streams: results in any order, retries inside the stream, no request stalls the others,
Ctrl-C drains what is in flight, and a chunk-only engine still runs through the adapter.

The engines here are driven through the real runner (``CaptionRun(config, engine=...)``). They
order their answers with events, never with sleeps or timing assertions.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import threading

import pytest

from poutine_label.answers import RetryPolicy
from poutine_label.pipeline import RunConfig
from poutine_label.pipeline.runner import CaptionRun, RunInterrupted
from poutine_label.plugins import (
    AsyncEngine,
    ChunkedStream,
    Engine,
    EngineConfig,
    GenerationRequest,
    GenerationResult,
    SamplingParams,
)
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES
from poutine_label.store import CaptionStore

VALID = {
    "critical_objects": {k: "no" for k in CRITICAL_OBJECT_CLASSES},
    "explanation": "The road ahead is clear, so the expert keeps a steady speed in its lane.",
    "meta_behaviour": {"speed": "keep", "command": "lane_follow"},
}
GUARD_S = 20.0  # a hang guard only: no assertion depends on how long anything takes


def answer_for(request: GenerationRequest) -> str:
    """A valid answer naming its request, so a stored caption shows which request it came from."""
    return json.dumps({**VALID, "explanation": f"The road is clear for request {request.request_id}."})


def ok(request: GenerationRequest, text: str | None = None) -> GenerationResult:
    return GenerationResult(request.request_id, answer_for(request) if text is None else text, "stop", 10, 20)


class ReverseGroups(AsyncEngine, Engine):
    """Holds each group of ``group`` requests (by arrival) until it is complete, then finishes it
    last-in first-out."""

    def __init__(self, group: int) -> None:
        super().__init__(EngineConfig("stream-test"))
        self.group = group
        self.order: list[str] = []
        self.arrived: list[str] = []
        self._groups: dict[int, list[asyncio.Event]] = {}

    async def agenerate(self, request: GenerationRequest) -> GenerationResult:
        index = len(self.arrived) // self.group
        self.arrived.append(request.request_id)
        waiting = self._groups.setdefault(index, [])
        mine = asyncio.Event()
        waiting.append(mine)
        if len(waiting) == self.group:
            waiting.pop().set()
        await asyncio.wait_for(mine.wait(), GUARD_S)
        self.order.append(request.request_id)
        if waiting:
            waiting.pop().set()
        return ok(request)


def config(dataset, store, **over):
    base = dict(dataset="frames-jsonl", root=dataset.root, store=store, engine="stream-test", model="m")
    return RunConfig(**{**base, **over})


def captions(store):
    return (
        CaptionStore.open(store)
        .connect()
        .sql("SELECT caption_id, explanation, attempts FROM captions")
        .fetchall()
    )


def test_results_arrive_out_of_order_and_are_stored_by_request_id(larger_dataset, tmp_path):
    engine = ReverseGroups(group=5)
    report = CaptionRun(config(larger_dataset, tmp_path / "s", max_in_flight=5), engine=engine).execute()
    assert (report.captions, report.failures, report.status) == (30, 0, "completed")
    rows = captions(tmp_path / "s")
    assert len(rows) == 30 and all(cid in explanation for cid, explanation, _ in rows)
    # the engine finished them out of submission order: each group of 5 last-in first-out
    groups = [engine.arrived[i : i + 5] for i in range(0, 30, 5)]
    assert engine.order == [rid for group in groups for rid in reversed(group)]


class RetryInStream(AsyncEngine, Engine):
    """The first request answers garbage at once; the others finish only after its retry started,
    which a blocking retry round (the chunk barrier) would never do."""

    def __init__(self) -> None:
        super().__init__(EngineConfig("stream-test"))
        self.first: str | None = None
        self.temperatures: dict[str, list[float]] = {}
        self.retry_started = asyncio.Event()
        self.events: list[tuple[str, str]] = []

    async def agenerate(self, request: GenerationRequest) -> GenerationResult:
        self.temperatures.setdefault(request.request_id, []).append(request.sampling.temperature)
        if self.first is None:
            self.first = request.request_id
        if request.request_id == self.first:
            if len(self.temperatures[request.request_id]) == 1:
                return ok(request, "not json")
            self.events.append(("retry", request.request_id))
            self.retry_started.set()
            return ok(request)
        await asyncio.wait_for(self.retry_started.wait(), GUARD_S)
        self.events.append(("other", request.request_id))
        return ok(request)


def test_a_retry_re_enters_the_stream_while_other_requests_are_in_flight(demo_dataset, tmp_path):
    engine = RetryInStream()
    report = CaptionRun(config(demo_dataset, tmp_path / "s", max_in_flight=4), engine=engine).execute()
    assert (report.captions, report.failures) == (6, 0)
    assert engine.events[0] == ("retry", engine.first)  # before any other request of the group finished
    assert engine.temperatures[engine.first] == [0.0, 0.3]  # the answer policy's rising temperature
    attempts = {cid: a for cid, _, a in captions(tmp_path / "s")}
    assert attempts[engine.first] == 2 and sorted(attempts.values()).count(1) == 5


class OneBadRequest(AsyncEngine, Engine):
    """Every attempt of one request raises; the others answer (after it failed, to show it did
    not hold them back)."""

    def __init__(self) -> None:
        super().__init__(EngineConfig("stream-test"))
        self.bad: str | None = None
        self.bad_done = asyncio.Event()
        self.bad_tries = 0

    async def agenerate(self, request: GenerationRequest) -> GenerationResult:
        if self.bad is None:
            self.bad = request.request_id
        if request.request_id == self.bad:
            self.bad_tries += 1
            if self.bad_tries == 2:
                self.bad_done.set()
            raise ValueError("this request's images were refused")
        await asyncio.wait_for(self.bad_done.wait(), GUARD_S)
        return ok(request)


def test_a_request_error_does_not_stall_the_others(demo_dataset, tmp_path):
    engine = OneBadRequest()
    cfg = config(demo_dataset, tmp_path / "s", max_in_flight=3, retry=RetryPolicy(max_attempts=2))
    report = CaptionRun(cfg, engine=engine).execute()
    assert (report.captions, report.failures, report.status) == (5, 1, "completed")
    (failure,) = (
        CaptionStore.open(tmp_path / "s")
        .connect()
        .sql("SELECT caption_id, reason, detail FROM failures")
        .fetchall()
    )
    assert failure[0] == engine.bad and failure[1] == "engine_error" and "images were refused" in failure[2]


class InterruptWhileInFlight(AsyncEngine, Engine):
    """Sends SIGINT to the run when ``bound`` requests are in flight, then answers them all."""

    def __init__(self, bound: int) -> None:
        super().__init__(EngineConfig("stream-test"))
        self.bound = bound
        self.started: list[str] = []
        self.release = asyncio.Event()

    async def agenerate(self, request: GenerationRequest) -> GenerationResult:
        self.started.append(request.request_id)
        if len(self.started) == self.bound:
            os.kill(os.getpid(), signal.SIGINT)  # the run's handler: stop admitting, drain
            await asyncio.sleep(0)
            asyncio.get_running_loop().call_later(0.2, self.release.set)
        await asyncio.wait_for(self.release.wait(), GUARD_S)
        return ok(request)


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(), reason="needs the main thread")
def test_ctrl_c_drains_the_requests_in_flight_and_writes_them(larger_dataset, tmp_path):
    engine = InterruptWhileInFlight(bound=4)
    run = CaptionRun(config(larger_dataset, tmp_path / "s", max_in_flight=4), engine=engine)
    with pytest.raises(RunInterrupted) as stopped:
        run.execute()
    report = stopped.value.report
    assert report.status == "interrupted"
    # every request that was in flight was answered and written; nothing beyond was admitted
    # (the runner may admit the frame it was handing over when the signal came, never more)
    assert report.captions == len(engine.started) and 4 <= len(engine.started) <= 5 < 30
    assert {cid for cid, *_ in captions(tmp_path / "s")} == set(engine.started)
    resumed = CaptionRun(
        config(larger_dataset, tmp_path / "s", max_in_flight=4), engine=ReverseGroups(group=1)
    )
    assert resumed.execute().captions == 30 - len(engine.started)


class ChunkOnly(Engine):
    """A third-party engine written against the chunk contract: generate() only."""

    description = "chunk-only"

    def __init__(self) -> None:
        super().__init__(EngineConfig("chunk-only"))
        self.batches: list[list[str]] = []
        self.seen: set[str] = set()

    def generate(self, requests):
        self.batches.append([r.request_id for r in requests])
        out = []
        for r in requests:
            first_time = r.request_id not in self.seen
            self.seen.add(r.request_id)
            # every third request fails its first attempt: its retry joins a later batch
            text = "{" if first_time and len(self.seen) % 3 == 0 else answer_for(r)
            out.append(GenerationResult(r.request_id, text, "stop", 1, 1))
        return out


def test_a_chunk_only_engine_runs_unchanged_through_the_adapter(larger_dataset, tmp_path):
    engine = ChunkOnly()
    assert isinstance(engine.stream(4), ChunkedStream)
    report = CaptionRun(config(larger_dataset, tmp_path / "s", max_in_flight=4), engine=engine).execute()
    assert (report.captions, report.failures, report.status) == (30, 0, "completed")
    assert max(len(b) for b in engine.batches) <= 4
    retried = [rid for rid in engine.seen if sum(rid in b for b in engine.batches) == 2]
    assert len(retried) == 10
    attempts = {cid: a for cid, _, a in captions(tmp_path / "s")}
    assert all(attempts[rid] == 2 for rid in retried)


def test_async_engine_generate_keeps_the_chunk_contract():
    engine = ReverseGroups(group=3)
    requests = [GenerationRequest(f"r{i}", [], SamplingParams()) for i in range(3)]
    try:
        results = engine.generate(requests)
    finally:
        engine.close()
    assert [r.request_id for r in results] == ["r0", "r1", "r2"]  # request order, whatever finished first
    assert engine.order == ["r2", "r1", "r0"]
