"""A simulated continuous-batching engine, for the streaming benchmark and the tests.

:class:`SimulatedBatchEngine` answers like a vLLM server seen from the run, without a model: each
request first goes through one sequential preprocessing lane (vLLM's front end tokenises and
processes images one request at a time; here a real CPU busy-loop of ``preprocess_s`` on one
thread), then holds one of ``slots`` slots (an ``asyncio.Semaphore``) for a latency drawn from a
seeded log-normal, skewed like answer lengths, and returns a valid annotation. A request's latency
depends only on its id and the seed, so two runs of the same frames ask the same work of it.

It is an :class:`~poutine_label.plugins.streaming.AsyncEngine`: a run streams to it directly, and
``generate(chunk)`` (what ``ChunkedStream`` calls for a chunk-only engine) comes with the mixin.
Every slot hold is recorded (:class:`SlotInterval`, ``time.monotonic``) for the engine's whole
life, across streams, with every request's arrival, so that :func:`occupancy` can say how busy the
slots were: busy slot-seconds / (slots x the window's seconds).
"""

from __future__ import annotations

import asyncio
import json
import math
import random
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, ClassVar

from pydantic import Field

from poutine_label.plugins import AsyncEngine, Engine, EngineConfig, GenerationRequest, GenerationResult
from poutine_label.plugins.options import PluginOptions
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES

VALID_ANSWER = {
    "critical_objects": dict.fromkeys(CRITICAL_OBJECT_CLASSES, "no"),
    "explanation": "The road ahead is clear, so the expert keeps a steady speed in its lane.",
    "meta_behaviour": {"speed": "keep", "command": "lane_follow"},
}
TOKENS_PER_S = 30.0  # one sequence's decode rate under batching: latency -> completion tokens
PROMPT_TOKENS = 1200


@dataclass(frozen=True)
class SlotInterval:
    """One request's hold of one slot, in the engine's clock (seconds)."""

    request_id: str
    start: float
    end: float


def occupancy(intervals: Sequence[SlotInterval], slots: int, start: float, end: float) -> float:
    """Busy slot-seconds inside ``[start, end]`` / (``slots`` x its length)."""
    if end <= start:
        raise ValueError(f"an empty window: {start} .. {end}")
    busy = sum(max(0.0, min(i.end, end) - max(i.start, start)) for i in intervals)
    return busy / (slots * (end - start))


def max_concurrency(intervals: Sequence[SlotInterval]) -> int:
    """The most slots held at once (a release at the instant of a take frees its slot first)."""
    edges = sorted([(i.start, 1) for i in intervals] + [(i.end, -1) for i in intervals])
    held = most = 0
    for _, step in edges:
        held += step
        most = max(most, held)
    return most


def _spin(seconds: float) -> None:
    """Real CPU work for ``seconds`` (the front end's tokenising and image processing)."""
    until = time.perf_counter() + seconds
    while time.perf_counter() < until:
        pass


class SimulatedBatchOptions(PluginOptions):
    """The simulated engine's options (strings as ``--engine-opt`` gives them are converted)."""

    slots: int = Field(64, ge=1, description="sequences decoded together")
    latency_median_s: float = Field(1.5, gt=0, description="median of the log-normal slot time")
    latency_sigma: float = Field(0.5, ge=0, description="sigma of the log-normal slot time")
    preprocess_s: float = Field(0.0015, ge=0, description="preprocessing per request, one at a time")
    seed: int = Field(0, description="seed of the slot times")


class SimulatedBatchEngine(AsyncEngine, Engine):
    """N slots behind a sequential preprocessing lane; see the module docstring and
    :class:`SimulatedBatchOptions`."""

    description = "simulated continuous-batching engine (benchmarks, tests)"
    Options: ClassVar[type[PluginOptions]] = SimulatedBatchOptions
    options: SimulatedBatchOptions

    def __init__(self, config: EngineConfig) -> None:
        super().__init__(config)
        self.intervals: list[SlotInterval] = []
        self.arrivals: list[float] = []
        self._lane = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-preprocess")
        self._slot_sem: asyncio.Semaphore | None = None

    def latency_for(self, request_id: str) -> float:
        """The slot time of ``request_id``: log-normal with median ``latency_median_s``."""
        rng = random.Random(f"{self.options.seed}:{request_id}")
        return rng.lognormvariate(math.log(self.options.latency_median_s), self.options.latency_sigma)

    def default_in_flight(self) -> int:
        return 2 * self.options.slots  # a queue as deep as the batch keeps every slot busy

    async def astart(self) -> None:
        self._slot_sem = asyncio.Semaphore(self.options.slots)

    async def agenerate(self, request: GenerationRequest) -> GenerationResult:
        assert self._slot_sem is not None, "astart runs before any request"
        arrived = time.monotonic()
        self.arrivals.append(arrived)
        # One lane: the requests' preprocessing runs one after another, before any slot is taken.
        await asyncio.get_running_loop().run_in_executor(self._lane, _spin, self.options.preprocess_s)
        latency = self.latency_for(request.request_id)
        async with self._slot_sem:
            start = time.monotonic()
            await asyncio.sleep(latency)
            end = time.monotonic()
            self.intervals.append(SlotInterval(request.request_id, start, end))
        return GenerationResult(
            request.request_id,
            json.dumps(VALID_ANSWER),
            "stop",
            prompt_tokens=PROMPT_TOKENS,
            completion_tokens=max(1, round(latency * TOKENS_PER_S)),
            latency_s=end - arrived,
        )

    def info(self) -> dict[str, Any]:
        return {"model": self.config.model, "revision": "simulated", "versions": {}}

    def close(self) -> None:
        AsyncEngine.close(self)
        self._lane.shutdown(wait=True)

    # ------------------------------------------------------------------ figures
    def window(self, *, drain: bool = False) -> tuple[float, float]:
        """The first request's arrival to the last's (``drain``: to the last slot released)."""
        if not self.intervals:
            raise ValueError("the engine has answered nothing")
        end = max(i.end for i in self.intervals) if drain else max(self.arrivals)
        return min(self.arrivals), end

    def occupancy(self, *, drain: bool = False) -> float:
        """:func:`occupancy` over :meth:`window`."""
        return occupancy(self.intervals, self.options.slots, *self.window(drain=drain))
