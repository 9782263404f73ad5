"""The reviews an SFT export honours: captions judged wrong left out, corrected answers trained on.

The export reads its captions through a :class:`~poutine_label.export.captions.CaptionIndex`
(one caption per frame); :func:`apply_reviews` edits that index before the selection sees it,
from each reviewer's latest verdict (the store's ``reviews`` view, every row strictly checked by
``poutine_label.review.records``):

* ``use_corrections``: a caption with a corrected answer is replaced by it (its classes,
  explanation, speed and command; the latest verdict that carries one wins);
* ``drop_rejected``: a caption some reviewer judged wrong in any part, and not replaced by a
  correction, leaves the index: its frame becomes a frame without a caption, so the selection may
  take it as a trajectory-only sample, exactly as a frame whose caption ``--drop-flagged`` dropped.

Nothing in the store is rewritten. The counts go into the export summary (``reviews``):
``reviewed`` captions of the index with a verdict, ``rejected`` of them judged wrong somewhere,
``rejected_dropped``, ``corrected`` (replaced in the index) and ``corrections_used`` (chain-of-thought
samples written from a corrected answer, counted by the export as it writes them:
:func:`count_used`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from poutine_label.export.captions import CaptionIndex
from poutine_label.review.records import Review, load_reviews
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES, Annotation
from poutine_label.store import CaptionStore

CORRECTED = "corrected_by_review"  # marks an index row replaced by a correction


@dataclass(frozen=True)
class ReviewPolicy:
    """What an export does with the reviews (both off: reviews are ignored)."""

    drop_rejected: bool = False
    use_corrections: bool = False

    @property
    def active(self) -> bool:
        return self.drop_rejected or self.use_corrections


def _answer_columns(answer: Annotation) -> dict[str, Any]:
    """The index columns of an answer (``captions._COLUMNS`` without the key and the future)."""
    columns: dict[str, Any] = {
        f"critical_{name}": getattr(answer.critical_objects, name) == "yes"
        for name in CRITICAL_OBJECT_CLASSES
    }
    columns |= {
        "explanation": answer.explanation,
        "speed": answer.meta_behaviour.speed,
        "command": answer.meta_behaviour.command,
    }
    return columns


def apply_reviews(index: CaptionIndex, store: CaptionStore | None, policy: ReviewPolicy) -> dict[str, Any]:
    """Edit ``index`` by ``policy`` (see the module docstring); the counts for the summary."""
    counts = {"reviewed": 0, "rejected": 0, "rejected_dropped": 0, "corrected": 0, "corrections_used": 0}
    if store is None:
        return {**counts, **vars(policy)}
    by_caption: dict[str, list[Review]] = {}
    for review in load_reviews(store):  # oldest first: the last correction of a caption wins
        by_caption.setdefault(review.caption_id, []).append(review)
    for key, row in list(index.by_key.items()):
        reviews = by_caption.get(row["caption_id"])
        if not reviews:
            continue
        counts["reviewed"] += 1
        rejected = any(r.rejected for r in reviews)
        counts["rejected"] += rejected
        corrections = [r.corrected for r in reviews if r.corrected is not None]
        if policy.use_corrections and corrections:
            index.by_key[key] = {**row, **_answer_columns(corrections[-1]), CORRECTED: True}
            counts["corrected"] += 1
        elif policy.drop_rejected and rejected:
            del index.by_key[key]
            counts["rejected_dropped"] += 1
    return {**counts, **vars(policy)}


def count_used(counts: dict[str, Any], caption: dict[str, Any], sample: object | None) -> None:
    """Count a chain-of-thought sample built from ``caption`` (None: none was built)."""
    if sample is not None and caption.get(CORRECTED):
        counts["corrections_used"] += 1


def reviews_line(summary: dict[str, Any]) -> list[str]:
    """The export's use of the reviews, for stderr (nothing when no review option was given)."""
    r = summary.get("reviews") or {}
    if not (r.get("drop_rejected") or r.get("use_corrections")):
        return []
    return [
        f"reviews: {r['reviewed']} captions reviewed, {r['rejected']} judged wrong; "
        f"{r['rejected_dropped']} left out (--drop-rejected), {r['corrections_used']} chain-of-thought "
        f"samples from {r['corrected']} corrected answers (--use-corrections)"
    ]
