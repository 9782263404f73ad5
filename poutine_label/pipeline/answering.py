"""The run's side of the engine stream: jobs in, answers written as each one finishes.

:class:`AnswerStream` keeps up to ``max_in_flight`` requests in the engine. ``submit`` hands a
prepared job over at once (waiting, and writing what finishes meanwhile, only while the bound is
reached); every result is judged by the answer policy (``AnswerTracker``) as it arrives: a final
answer goes to ``on_answer`` (the run writes it), a failed attempt re-enters the stream at once
with the next attempt's sampling. No chunk barrier: the engine never waits for the slowest answer
of a group, nor for a retry round, nor for the writer.

An engine that only implements ``generate(chunk)`` is driven through the core's
:class:`~poutine_label.plugins.streaming.ChunkedStream` (``max_in_flight`` requests per call).

A dead engine stops the run (``EngineError``): either raised by the engine, or seen as
``max_in_flight`` answers in a row that failed in transport (every endpoint down), or as every
answer so far having failed so when the stream runs dry. Those frames are not done: a re-run asks
them again. A server that answered, however badly (a ``bad_response``, invalid JSON, a schema
failure), is not a dead engine: such answers never count toward it, and end as failures that are
done (a burst of them costs those frames their captions, never the run).
"""

from __future__ import annotations

from collections.abc import Callable

from poutine_label.answers import REASON_ENGINE, Answer, AnswerTracker, RetryPolicy
from poutine_label.errors import EngineError
from poutine_label.pipeline.jobs import Job
from poutine_label.plugins import Engine, EngineStream, GenerationRequest, GenerationResult, SamplingParams

# How long one wait for results lasts before the run looks again (a second Ctrl-C gets through).
WAIT_S = 0.5


class AnswerStream:
    def __init__(
        self,
        engine: Callable[[], Engine],
        *,
        max_in_flight: int | None,
        retry: RetryPolicy,
        sampling: SamplingParams,
        schema: dict,
        on_answer: Callable[[Job, Answer], None],
    ) -> None:
        self._engine_factory = engine
        self._requested_bound = max_in_flight
        self.retry = retry
        self.sampling = sampling
        self.schema = schema
        self.on_answer = on_answer
        self.tracker = AnswerTracker(retry)
        self.jobs: dict[str, Job] = {}
        self.stream: EngineStream | None = None
        self.bound = 0
        self.answers = 0
        self._engine_failures_in_row = 0
        self._last_engine_failure = ""

    # ------------------------------------------------------------------ in
    def _open(self) -> EngineStream:
        if self.stream is None:
            engine = self._engine_factory()
            self.bound = self._requested_bound or engine.default_in_flight()
            if self.bound < 1:
                raise EngineError(f"max_in_flight must be at least 1, got {self.bound}")
            self.stream = engine.stream(self.bound)
        return self.stream

    @property
    def in_flight(self) -> int:
        return 0 if self.stream is None else self.stream.in_flight

    @property
    def has_room(self) -> bool:
        """One more request would be admitted without waiting (True before the stream opens)."""
        return self.stream is None or self.stream.in_flight < self.bound

    def wait_for_room(self, stop: Callable[[], bool]) -> bool:
        """Wait until one more request fits, writing what finishes meanwhile; False as soon as
        ``stop()`` is true (a signal came while the engine was full: admit nothing more)."""
        stream = self._open()
        while stream.in_flight >= self.bound:
            if stop():
                return False
            self._handle(stream.collect(WAIT_S))
        return True

    def submit(self, job: Job) -> bool:
        """Start answering ``job``; False when a job of the same caption id is in flight already."""
        stream = self._open()
        if job.caption_id in self.jobs:
            return False
        while stream.in_flight >= self.bound:
            self._handle(stream.collect(WAIT_S))
        request = GenerationRequest(
            job.caption_id,
            job.messages,
            self.retry.sampling_for(self.sampling, 1 + job.redo),  # redo 0: as given
            self.schema,
        )
        self.jobs[job.caption_id] = job
        stream.submit(self.tracker.first(request))
        return True

    # ------------------------------------------------------------------ out
    def poll(self) -> None:
        """Write what has finished, without waiting."""
        if self.stream is not None and self.stream.in_flight:
            self._handle(self.stream.collect(0))

    def step(self, wait_s: float, *, flush: bool) -> None:
        """Wait up to ``wait_s`` for results and write them (``flush``: nothing more is submitted
        for now, so a buffering stream starts what it holds); with nothing in flight, check the
        engine as :meth:`drain` does at its end. For a caller that submits between steps (a Ray
        engine actor, whose batches arrive while others are answered)."""
        if self.stream is not None and self.stream.in_flight:
            self._handle(self.stream.collect(wait_s, flush=flush))
        if self.stream is not None and not self.stream.in_flight:
            self._check_engine(idle=True)

    def drain(self, remaining_s: Callable[[], float | None] = lambda: None) -> None:
        """Nothing more will be submitted: answer everything in flight (retries included), for as
        long as ``remaining_s()`` is None or positive (a stop's grace period); what is still in
        flight then is left in :attr:`jobs` (not answered: a re-run asks it again)."""
        while self.stream is not None and self.stream.in_flight:
            left = remaining_s()
            if left is not None and left <= 0:
                return
            wait = WAIT_S if left is None else min(WAIT_S, left)
            self._handle(self.stream.collect(wait, flush=True))
        self._check_engine(idle=True)

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()

    def _handle(self, results: list[GenerationResult]) -> None:
        assert self.stream is not None
        for result in results:
            answer, retry = self.tracker.result(result)
            if retry is not None:
                self.stream.submit(retry)
                continue
            assert answer is not None
            job = self.jobs.pop(answer.request_id)
            self.answers += 1
            if answer.reason == REASON_ENGINE:
                self._engine_failures_in_row += 1
                self._last_engine_failure = answer.detail
            else:
                self._engine_failures_in_row = 0
            self.on_answer(job, answer)
            self._check_engine(idle=False)

    def _check_engine(self, *, idle: bool) -> None:
        failed = self._engine_failures_in_row
        if not failed:
            return
        if failed >= self.bound or (idle and not self.in_flight and failed == self.answers):
            detail = f": {self._last_engine_failure}" if self._last_engine_failure else ""
            raise EngineError(
                f"{failed} requests in a row failed in the engine{detail}",
                hint="check the engine or endpoints, then re-run the same command: it resumes",
            )
