"""The streaming hand-over between the run and an engine: no chunk barrier.

A run opens one :class:`EngineStream` (``Engine.stream(max_in_flight)``), submits each request as
soon as it is prepared, while fewer than ``max_in_flight`` are in flight, and collects every result as
soon as the engine has finished it, in whatever order they finish. Two implementations:

* :class:`ChunkedStream`, the adapter for engines that only implement ``generate(chunk)`` (the
  contract before streaming, which third-party plugins keep using unchanged, and the transformers
  engine, which has no continuous batching): requests are buffered and answered ``chunk`` at a
  time, the chunk being the in-flight bound;
* :class:`AsyncStream`, for an :class:`AsyncEngine`, which implements one coroutine per request
  (``agenerate``): an event loop on a thread runs every request in flight concurrently and hands
  each result over the moment it is done. vLLM's ``AsyncLLM`` and HTTP clients fit this shape.

Results carry their ``request_id``; order is never assumed. An exception raised by an engine for
one request is that request's ``error`` (retried by the answer policy); an exception that means
the engine itself is gone is :class:`~poutine_label.errors.EngineError` and stops the run.
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from concurrent.futures import Future
from typing import Protocol

from poutine_label.errors import EngineError
from poutine_label.plugins.generation import GenerationRequest, GenerationResult


class ChunkEngine(Protocol):
    """What :class:`ChunkedStream` needs of an engine (every ``Engine`` is one)."""

    def generate(self, requests: Sequence[GenerationRequest]) -> list[GenerationResult]: ...


class EngineStream(ABC):
    """Requests in, results out, as each finishes. Not thread-safe: one run drives it."""

    @property
    @abstractmethod
    def in_flight(self) -> int:
        """Requests submitted whose result has not been collected yet."""

    @abstractmethod
    def submit(self, request: GenerationRequest) -> None:
        """Start answering ``request`` (never blocks on the answer)."""

    @abstractmethod
    def collect(self, timeout: float | None = None, *, flush: bool = False) -> list[GenerationResult]:
        """The results finished so far; waits up to ``timeout`` seconds for at least one (``None``:
        until one is finished, when any is in flight). ``flush``: nothing more will be submitted
        for now, so a buffering stream must start what it holds."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Stop; results not collected are dropped (the run resumes them)."""


class ChunkedStream(EngineStream):
    """The adapter for ``generate(chunk)`` engines: ``chunk`` requests at a time (or fewer on flush)."""

    def __init__(self, engine: ChunkEngine, chunk: int) -> None:
        if chunk < 1:
            raise ValueError(f"the chunk size must be at least 1, got {chunk}")
        self.engine = engine
        self.chunk = chunk
        self._buffer: list[GenerationRequest] = []

    @property
    def in_flight(self) -> int:
        return len(self._buffer)

    def submit(self, request: GenerationRequest) -> None:
        self._buffer.append(request)

    def collect(self, timeout: float | None = None, *, flush: bool = False) -> list[GenerationResult]:
        if not self._buffer or (len(self._buffer) < self.chunk and not flush):
            return []
        batch, self._buffer = self._buffer[: self.chunk], self._buffer[self.chunk :]
        results = self.engine.generate(batch)
        if len(results) != len(batch):
            raise EngineError(f"the engine returned {len(results)} results for {len(batch)} requests")
        by_id = {r.request_id for r in batch}
        for result in results:
            if result.request_id not in by_id:
                raise EngineError(f"the engine returned a result for unknown request {result.request_id!r}")
        return list(results)


class AsyncEngine(ABC):
    """Mixin of an engine that answers one request per coroutine (see :class:`AsyncStream`).

    Subclasses implement :meth:`agenerate`. The engine owns one event loop, on a daemon thread
    started with the first stream: :meth:`astart` runs there once (create clients, start vLLM's
    ``AsyncLLM`` there), every stream's requests run there concurrently, and :meth:`close` runs
    :meth:`aclose` there and stops it. ``generate(chunk)`` comes for free (the chunk's requests
    run concurrently, results in request order), so a caller of the chunk contract (a benchmark,
    a test) sees no difference. Mix it in before :class:`~poutine_label.plugins.Engine`.
    """

    @abstractmethod
    async def agenerate(self, request: GenerationRequest) -> GenerationResult:
        """Answer one request. Raise :class:`EngineError` when the engine is gone; any other
        exception becomes this request's ``error``."""

    async def astart(self) -> None:  # noqa: B027 - optional hook
        """Set up what must live on the engine's event loop."""

    async def aclose(self) -> None:  # noqa: B027 - optional hook
        """Tear down what :meth:`astart` created (runs on the loop before it stops)."""

    def stream(self, max_in_flight: int) -> EngineStream:
        return AsyncStream(self)  # the run bounds what it submits; every request runs at once

    def generate(self, requests: Sequence[GenerationRequest]) -> list[GenerationResult]:
        stream = AsyncStream(self)
        try:
            for request in requests:
                stream.submit(request)
            results: dict[str, GenerationResult] = {}
            while stream.in_flight:
                for result in stream.collect(None):
                    results[result.request_id] = result
            return [results[r.request_id] for r in requests]
        finally:
            stream.close()

    def event_loop(self) -> asyncio.AbstractEventLoop:
        """The engine's loop, started (and :meth:`astart` run on it) on first use."""
        with _LOOP_LOCK:
            loop = self.__dict__.get("_poutine_loop")
            if loop is not None:
                return loop
            loop = asyncio.new_event_loop()
            thread = threading.Thread(target=loop.run_forever, name="poutine-engine-loop", daemon=True)
            thread.start()
            try:
                asyncio.run_coroutine_threadsafe(self.astart(), loop).result()
            except BaseException:
                _stop(loop, thread)
                raise
            self.__dict__["_poutine_loop"], self.__dict__["_poutine_thread"] = loop, thread
            return loop

    def close(self) -> None:
        """Run :meth:`aclose` on the loop, cancel what still runs there, stop the loop thread."""
        loop = self.__dict__.pop("_poutine_loop", None)
        thread = self.__dict__.pop("_poutine_thread", None)
        if loop is None or thread is None:
            return
        with contextlib.suppress(Exception):
            asyncio.run_coroutine_threadsafe(_shutdown(self), loop).result(timeout=60)
        _stop(loop, thread)


_LOOP_LOCK = threading.Lock()


async def _shutdown(engine: AsyncEngine) -> None:
    current = asyncio.current_task()
    tasks = [t for t in asyncio.all_tasks() if t is not current]
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    await engine.aclose()


def _stop(loop: asyncio.AbstractEventLoop, thread: threading.Thread) -> None:
    loop.call_soon_threadsafe(loop.stop)
    thread.join(timeout=10)
    if not thread.is_alive():
        loop.close()


class AsyncStream(EngineStream):
    """One run's requests on an :class:`AsyncEngine`'s loop; results handed over as each finishes."""

    def __init__(self, engine: AsyncEngine) -> None:
        self.engine = engine
        self._loop = engine.event_loop()
        self._done: queue.SimpleQueue[GenerationResult | BaseException] = queue.SimpleQueue()
        self._futures: set[Future[None]] = set()
        self._in_flight = 0
        self._closed = False

    @property
    def in_flight(self) -> int:
        return self._in_flight

    def submit(self, request: GenerationRequest) -> None:
        if self._closed:
            raise EngineError("the engine stream is closed")
        self._in_flight += 1
        future = asyncio.run_coroutine_threadsafe(self._one(request), self._loop)
        self._futures.add(future)
        future.add_done_callback(self._futures.discard)

    async def _one(self, request: GenerationRequest) -> None:
        t0 = time.monotonic()
        try:
            result: GenerationResult | BaseException = await self.engine.agenerate(request)
        except EngineError as exc:
            result = exc
        except Exception as exc:  # one request's failure: retried by the answer policy
            result = GenerationResult(
                request.request_id,
                None,
                latency_s=time.monotonic() - t0,
                error=f"{type(exc).__name__}: {exc}",
            )
        self._done.put(result)

    def collect(self, timeout: float | None = None, *, flush: bool = False) -> list[GenerationResult]:
        out: list[GenerationResult] = []
        if not self._in_flight:
            return out
        try:
            item = self._done.get(timeout=timeout) if timeout != 0 else self._done.get_nowait()
        except queue.Empty:
            return out
        while True:
            self._in_flight -= 1
            if isinstance(item, BaseException):
                raise item
            out.append(item)
            try:
                item = self._done.get_nowait()
            except queue.Empty:
                return out

    def close(self) -> None:
        """Cancel this stream's requests still running (the engine and its loop stay up)."""
        self._closed = True
        for future in list(self._futures):
            future.cancel()
