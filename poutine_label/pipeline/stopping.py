"""How a run stops on a signal: the first drains, the second (or the end of the grace period) stops at once.

SIGINT (Ctrl-C), SIGTERM (``scancel``, preemption, Kubernetes, ``docker stop``) and SIGHUP (the
terminal went away) are one thing to a run: the first asks it to stop admitting frames and to
drain what is in flight; a second one of any of them, or ``grace_s`` seconds after the first,
stops it at once (what was received is still written). The exit code names the first signal:
``128 + signum`` (130, 143, 129).

The handlers only set flags, except to stop at once: then :class:`StopNow` (a
``KeyboardInterrupt``) is raised in the main thread, wherever it is (a chunk engine answering in
this thread is interrupted too). Inside :meth:`StopSignals.shielded` (the run writing one answer:
a caption and its counts) it is deferred to the end of the section, so a row and its count never
part. Once :meth:`StopSignals.disarm` is called (the run flushing and closing) signals are only
noted: nothing interrupts the flush.

Handlers can only be installed by the main thread; elsewhere (a run in a thread of a test or a
notebook) the object is inert and the caller's own handling applies.
"""

from __future__ import annotations

import _thread
import contextlib
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, ParamSpec, TypeVar

__all__ = ["DEFAULT_GRACE_S", "STOP_SIGNALS", "StopNow", "StopSignals", "signal_name"]

# Kubernetes' default terminationGracePeriodSeconds is 30 s: a drain of 25 s leaves 5 s to flush.
DEFAULT_GRACE_S = 25.0
STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)

P = ParamSpec("P")
T = TypeVar("T")


def signal_name(signum: int | None) -> str:
    if signum is None:
        return "none"
    with contextlib.suppress(ValueError):
        return signal.Signals(signum).name
    return f"signal {signum}"


class StopNow(KeyboardInterrupt):
    """Stop at once: a second signal, or the grace period of the first ran out."""

    def __init__(self, why: str) -> None:
        super().__init__(why)
        self.why = why


class StopSignals:
    """The run's handlers of :data:`STOP_SIGNALS`, installed for the ``with`` block."""

    def __init__(self, grace_s: float | None = DEFAULT_GRACE_S) -> None:
        """``grace_s``: how long the drain after the first signal may last (None: no bound)."""
        self.grace_s = grace_s
        self.signum: int | None = None  # the first signal
        self.deadline: float | None = None  # time.monotonic() when the drain must end
        self.stopped_now = False
        self._previous: dict[int, Any] = {}
        # The grace period's watcher: started before any signal, so that a handler only sets an
        # event (starting a thread in a handler could wait on a lock the interrupted code holds).
        self._signalled = threading.Event()
        self._disarmed = threading.Event()
        self._watcher: threading.Thread | None = None
        self._armed = True
        self._shield = 0
        self._deferred: str | None = None
        self._grace_expired = False

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
            if self.grace_s is not None:
                self._watcher = threading.Thread(target=self._watch_grace, daemon=True, name="stop-grace")
                self._watcher.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disarm()
        if self._watcher is not None:  # its last interrupt_main, if any, reaches this handler
            self._watcher.join(timeout=1.0)
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous = {}

    def remaining_s(self) -> float | None:
        """Seconds left of the grace period (None: no stop requested, or no bound)."""
        if self.deadline is None:
            return None
        return max(0.0, self.deadline - time.monotonic())

    def disarm(self) -> None:
        """From now on signals are only noted (the run is flushing): nothing is raised."""
        self._armed = False
        self._disarmed.set()
        self._signalled.set()  # the watcher, if no signal came, ends too

    @contextlib.contextmanager
    def shielded(self) -> Iterator[None]:
        """A section that a stop-at-once must not cut in two: the stop waits for its end."""
        self._shield += 1
        try:
            yield
        finally:
            self._shield -= 1
        if not self._shield and self._deferred is not None and self._armed:
            why, self._deferred = self._deferred, None
            raise StopNow(why)

    def call_shielded(self, fn: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
        with self.shielded():
            return fn(*args, **kwargs)

    # ------------------------------------------------------------------ handlers
    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is None:
            self.signum = signum
            if self.grace_s is not None:
                self.deadline = time.monotonic() + self.grace_s
            self._signalled.set()
            return
        self._stop_now(f"second signal ({signal_name(signum)})")

    def _watch_grace(self) -> None:
        """The end of the grace period: a thread cannot raise in the main thread, so it re-enters
        the handler there (``interrupt_main`` simulates the first signal), which stops at once."""
        self._signalled.wait()
        if self._disarmed.wait(self.grace_s) or self.signum is None:
            return
        self._grace_expired = True
        _thread.interrupt_main(signal.Signals(self.signum))

    def _stop_now(self, why: str) -> None:
        if self._grace_expired:
            why = f"grace period of {self.grace_s:g} s over"
        if not self._armed or self.stopped_now:
            return
        self.stopped_now = True
        if self._shield:
            self._deferred = why
            return
        raise StopNow(why)
