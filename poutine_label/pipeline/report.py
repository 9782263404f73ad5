"""What a run reports (:class:`RunReport`), how it hears of progress, and how it says it stopped.

Both executors fill the same report (the local run in its process; the Ray driver from the
outcome rows its engine actors return) and raise the same :class:`RunInterrupted` after a stop
signal, so that the CLI reads either run one way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["ProgressCallback", "RunInterrupted", "RunReport"]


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
    duplicates: int = 0  # a frame listed again, or a caption id the store holds already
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

    def counters(self) -> dict[str, int]:
        """The report's counts (every int field but the lists and the status)."""
        return {k: v for k, v in self.__dict__.items() if isinstance(v, int) and not isinstance(v, bool)}


ProgressCallback = Callable[[RunReport], None]


class RunInterrupted(KeyboardInterrupt):
    """Raised after a run stopped on a signal (drained, or at once); carries the report of what
    was done and the first signal (``signum``; None for a KeyboardInterrupt raised otherwise)."""

    def __init__(self, report: RunReport, signum: int | None = None) -> None:
        super().__init__("interrupted")
        self.report = report
        self.signum = signum
