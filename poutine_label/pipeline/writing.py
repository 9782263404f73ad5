"""The answer writer: one final answer, or one frame, into the store and the run's counts.

:class:`AnswerWriter` is the one place where a run turns what it was told into rows: a caption
and its audit checks (``poutine_label.audit``) in one writer group, so that they land in the same
flush; a failure; a ``frames`` row; the tokens the answer policy validated; and the rows the
store refused (:func:`count_rejected`), so that the counts stay those of the rows written. The
local run uses one over its :class:`~poutine_label.store.StoreWriter`; each Ray engine actor uses
one over a writer of its own part folder, with the driver's run id and provenance.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol

from poutine_label.answers import Answer
from poutine_label.audit.flags import check_rows
from poutine_label.frames import ReaderIssue
from poutine_label.pipeline.jobs import Job
from poutine_label.pipeline.report import RunReport
from poutine_label.pipeline.rows import Provenance, caption_row, failure_row, issue_row
from poutine_label.store import StoreWriter

__all__ = ["AnswerWriter", "count_rejected"]


class RejectedRows(Protocol):
    def take_rejected(self) -> list[Any]: ...


def count_rejected(report: RunReport, writer: RejectedRows) -> None:
    """Take the rows ``writer`` could not store into ``report``: a rejected caption was stored as
    a failure instead; a rejected failure is not in the table (``rejected`` and ``not_stored``
    name it)."""
    for rejected in writer.take_rejected():
        report.rejected += 1
        if rejected.table == "captions":
            report.captions -= 1
            report.failures += 1
        elif rejected.table == "failures":
            report.failures -= 1
        report.not_stored.append(str(rejected))


class AnswerWriter:
    """Writes one run's answers and frames into ``writer`` and counts them in ``report``.

    ``provenance`` is called for the first answer (it names the revision the engine reported, so
    it is built once the engine is loaded); ``on_change`` after every answer (progress).
    """

    def __init__(
        self,
        writer: StoreWriter,
        report: RunReport,
        provenance: Callable[[], Provenance],
        *,
        on_change: Callable[[], None] = lambda: None,
    ) -> None:
        self.writer = writer
        self.report = report
        self._provenance = provenance
        self._on_change = on_change

    @property
    def run_id(self) -> str:
        return self.report.run_id

    def frame(self, row: Mapping[str, Any]) -> None:
        """A ``frames`` row from the feeder (its ``run_id`` is this run's)."""
        self.writer.add("frames", {**row, "run_id": self.run_id})

    def issue(self, issue: ReaderIssue, dataset: str) -> None:
        """Bad input, as a ``frames`` row of status ``bad_input``."""
        self.writer.add("frames", issue_row(issue, dataset, self.run_id))

    def answer(self, job: Job, answer: Answer) -> None:
        """One final answer, written the moment it arrives: a caption and its checks, or a failure.
        The token counts added up are the answer policy's validated ones (None: not counted)."""
        report, writer = self.report, self.writer
        report.prompt_tokens += answer.prompt_tokens or 0
        report.completion_tokens += answer.completion_tokens or 0
        report.image_tokens += job.image_tokens
        prov = self._provenance()
        if answer.ok:
            row = caption_row(job, answer, prov)
            with writer.group():  # the caption and its checks land in the same flush
                if writer.add("captions", row):
                    report.captions += 1
                    checks = check_rows(row, self.run_id)
                    writer.add_many("checks", checks)
                    report.flagged += any(c["status"] == "flag" for c in checks)
                else:
                    report.duplicates += 1
        else:
            writer.add("failures", failure_row(job, answer, prov))
            report.failures += 1
        self.count_rejected()
        self._on_change()

    def count_rejected(self) -> None:
        count_rejected(self.report, self.writer)
