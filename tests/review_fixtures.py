"""Factories of reviews in the real store layout (the tests of ``poutine_label.review`` share them)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

from poutine_label.review.records import Review
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES, Annotation

T0 = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)


def answer(yes: tuple[str, ...] = (), speed: str = "keep", command: str = "straight") -> Annotation:
    return Annotation.model_validate(
        {
            "critical_objects": {c: "yes" if c in yes else "no" for c in CRITICAL_OBJECT_CLASSES},
            "explanation": "The ego vehicle keeps its lane behind a slow car.",
            "meta_behaviour": {"speed": speed, "command": command},
        }
    )


def review(caption_id: str, reviewer: str, minutes: int = 0, **over: Any) -> Review:
    data: dict[str, Any] = {
        "caption_id": caption_id,
        "frame_key": f"covla/train/s/{caption_id[-1]}",
        "dataset": "covla",
        "split": "train",
        "category": "straight",
        "reviewer": reviewer,
        "session_id": f"review-test-{reviewer}",
        "reviewed_at": T0 + timedelta(minutes=minutes),
        "verdicts": {"speed": "right"},
        "answer": answer(),
        "caption_model": "m",
        "caption_run_id": "r1",
        "prompt_hash": "b2:p",
        "schema_hash": "b2:s",
    }
    return Review.model_validate({**data, **over})
