"""Run progress: a Rich bar on a terminal, periodic plain or JSON lines in a batch job."""

from __future__ import annotations

import json
import sys
import time
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from poutine_label.cli.output import safe_text
from poutine_label.pipeline import RunReport


def rates(report: RunReport) -> dict[str, Any]:
    elapsed = max(report.elapsed_s, 1e-9)
    answered = report.captions + report.failures
    return {
        "frames_per_s": report.frames_seen / elapsed,
        "captions_per_s": report.captions / elapsed,
        "failure_rate": (report.failures / answered) if answered else 0.0,
        "tokens_per_s": (report.prompt_tokens + report.completion_tokens) / elapsed,
    }


class RunProgress:
    """Callable given to the run; ``total`` (frames to answer, when the reader can count) feeds the ETA."""

    def __init__(
        self,
        console: Console,
        *,
        log_format: str = "auto",
        interval_s: float = 30.0,
        total: int | None = None,
    ) -> None:
        self.console = console
        self.interval_s = interval_s
        self.total = total
        self.mode = ("rich" if console.is_terminal else "text") if log_format == "auto" else log_format
        self._last = 0.0
        self._progress: Progress | None = None
        self._task: Any = None

    def __enter__(self) -> RunProgress:
        if self.mode == "rich":
            self._progress = Progress(
                SpinnerColumn(),
                TextColumn("{task.description}"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=self.console,
                transient=False,
            )
            self._progress.__enter__()
            self._task = self._progress.add_task("starting", total=self.total)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.__exit__(None, None, None)

    def __call__(self, report: RunReport) -> None:
        r = rates(report)
        done = report.captions + report.failures + report.already_done + report.skipped
        if self._progress is not None:
            self._progress.update(
                self._task,
                completed=done,
                description=(
                    f"{r['frames_per_s']:.1f} frames/s  {r['captions_per_s']:.2f} captions/s  "
                    f"fail {r['failure_rate']:.1%}  {r['tokens_per_s']:.0f} tok/s"
                ),
            )
            return
        now = time.monotonic()
        if now - self._last < self.interval_s and report.status == "running":
            return
        self._last = now
        fields = {
            "event": "progress" if report.status == "running" else "end",
            "run_id": report.run_id,
            "status": report.status,
            "elapsed_s": round(report.elapsed_s, 1),
            "frames_seen": report.frames_seen,
            "captions": report.captions,
            "failures": report.failures,
            "already_done": report.already_done,
            "skipped": report.skipped,
            "bad_input": report.bad_input,
            **{k: round(v, 4) for k, v in r.items()},
        }
        if self.total:
            remaining = max(self.total - done, 0)
            per_s = done / max(report.elapsed_s, 1e-9)
            fields["total"] = self.total
            fields["eta_s"] = round(remaining / per_s, 1) if per_s > 0 else None
        if self.mode == "json":
            print(json.dumps(fields), file=sys.stderr, flush=True)
        else:
            text = "  ".join(f"{k}={v}" for k, v in fields.items() if k not in ("event", "run_id"))
            print(safe_text(f"[poutine-label] {text}"), file=sys.stderr, flush=True)
