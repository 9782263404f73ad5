"""One reviewer's verdict on one caption: a strict model, its ``reviews`` row, and its part.

A verdict says, for each part of the answer (every critical-object class, the explanation, speed
and command), ``right``, ``wrong`` or nothing (not judged), and may carry a corrected answer (the
caption's answer with the reviewer's corrections, validated against the published answer schema
and the answer model like any model answer, :func:`poutine_label.answers.validate_answer`), a note
and the caption's provenance as reviewed (its answer, model, run, prompt and schema hashes, the
audit rules that flagged it).

Writing: :func:`write_review` writes one part per verdict, fsynced and renamed into place, before
it returns: a verdict the page acknowledged survives a killed server. Parts are never rewritten; a
second verdict on a caption by the same reviewer is a new row, and the ``reviews`` view shows the
latest (``review_log`` every one).

Reading: every row is accepted only by :class:`Review` (:func:`load_reviews`); a row it refuses is a
:class:`StoreError` naming the store, the review and the reason.
"""

from __future__ import annotations

import json
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Literal

import pydantic
from pydantic import BaseModel, ConfigDict, Field, field_validator

from poutine_label.answers import validate_answer
from poutine_label.columns import MAX_TEXT_CHARS
from poutine_label.errors import StoreError
from poutine_label.hashing import content_hash
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES, Annotation
from poutine_label.store import CaptionStore
from poutine_label.store.tables import REVIEW_PARTS
from poutine_label.store.writer import StoreWriter

PartVerdict = Literal["right", "wrong"]
REVIEWER_PATTERN = r"^[A-Za-z0-9_.@\-]{1,64}$"
NOTE_MAX_CHARS = 4000
SHORT = Annotated[str, Field(max_length=400)]
# a dataset's category is text up to MAX_TEXT_CHARS (``columns.py``); the stratum names it
CATEGORY = Annotated[str, Field(max_length=MAX_TEXT_CHARS + 400)]


class Review(BaseModel):
    """One verdict (see the module docstring); ``verdicts`` maps a part to right or wrong."""

    model_config = ConfigDict(extra="forbid", strict=True)

    caption_id: SHORT
    frame_key: SHORT
    dataset: SHORT
    split: SHORT
    category: CATEGORY | None = None
    reviewer: str = Field(pattern=REVIEWER_PATTERN)
    session_id: str = Field(pattern=REVIEWER_PATTERN)
    reviewed_at: datetime
    verdicts: dict[str, PartVerdict]
    corrected: Annotation | None = None
    note: str | None = Field(default=None, max_length=NOTE_MAX_CHARS)
    flags: list[SHORT] = Field(default_factory=list)
    stratum: CATEGORY | None = None
    answer: Annotation
    caption_model: SHORT | None = None
    caption_run_id: SHORT | None = None
    caption_created_at: datetime | None = None
    prompt_hash: SHORT | None = None
    schema_hash: SHORT | None = None

    @field_validator("verdicts")
    @classmethod
    def _known_parts(cls, value: dict[str, str]) -> dict[str, str]:
        unknown = sorted(set(value) - set(REVIEW_PARTS))
        if unknown:
            raise ValueError(f"unknown answer part {unknown[0]!r} (parts: {', '.join(REVIEW_PARTS)})")
        if not value:
            raise ValueError("a verdict judges at least one part")
        return value

    @field_validator("reviewed_at", "caption_created_at")
    @classmethod
    def _aware(cls, value: datetime | None) -> datetime | None:
        if value is not None and value.tzinfo is None:
            raise ValueError("a time needs its time zone")
        return value

    @property
    def rejected(self) -> bool:
        """Some part was judged wrong."""
        return "wrong" in self.verdicts.values()

    @property
    def review_id(self) -> str:
        return content_hash(self.model_dump(mode="json"))


def corrected_answer(
    answer: Annotation,
    verdicts: dict[str, str],
    *,
    explanation: str | None = None,
    speed: str | None = None,
    command: str | None = None,
) -> Annotation | None:
    """The answer with the reviewer's corrections, or None when nothing says what the truth is.

    A class judged wrong is flipped (a class is yes or no, so "wrong" names the truth); a wrong
    explanation, speed or command needs its corrected value (given and different), else the
    corrected answer cannot be formed and None is returned. The result passes the same two
    validations as a model's answer.
    """
    data = answer.model_dump()
    changed = False
    for name in CRITICAL_OBJECT_CLASSES:
        if verdicts.get(name) == "wrong":
            data["critical_objects"][name] = "no" if data["critical_objects"][name] == "yes" else "yes"
            changed = True
    for part, value, where in (
        ("explanation", explanation, data),
        ("speed", speed, data["meta_behaviour"]),
        ("command", command, data["meta_behaviour"]),
    ):
        if verdicts.get(part) != "wrong":
            continue
        if not value or value == where[part]:
            return None
        where[part] = value
        changed = True
    if not changed:
        return None
    checked = validate_answer(json.dumps(data))
    if checked.annotation is None:
        raise ValueError(f"the corrected answer is not a valid answer: {checked.detail}")
    return checked.annotation


def review_row(review: Review) -> dict[str, Any]:
    """The ``reviews`` row of a verdict (``poutine_label.store.tables.REVIEWS``)."""
    row: dict[str, Any] = {
        "review_id": review.review_id,
        **review.model_dump(include={"caption_id", "frame_key", "dataset", "split", "category", "reviewer"}),
        **review.model_dump(include={"session_id", "reviewed_at", "note", "flags", "stratum"}),
        **review.model_dump(
            include={"caption_model", "caption_run_id", "caption_created_at", "prompt_hash", "schema_hash"}
        ),
        "corrected_json": review.corrected.model_dump_json() if review.corrected is not None else None,
        "answer_json": review.answer.model_dump_json(),
    }
    for part in REVIEW_PARTS:
        row[f"verdict_{part}"] = review.verdicts.get(part)
    return row


def review_from_row(row: dict[str, Any], where: str) -> Review:
    """The strict model of a stored row; a StoreError naming ``where``, the review and the reason."""
    try:
        data = {k: row[k] for k in Review.model_fields if k in row and k not in ("corrected", "answer")}
        data["verdicts"] = {
            p: row[f"verdict_{p}"] for p in REVIEW_PARTS if row.get(f"verdict_{p}") is not None
        }
        data["flags"] = list(row.get("flags") or [])
        data["answer"] = stored_answer(row.get("answer_json"), "answer_json")
        corrected = row.get("corrected_json")
        data["corrected"] = None if corrected is None else stored_answer(corrected, "corrected_json")
        review = Review.model_validate(data)
    except (pydantic.ValidationError, ValueError, TypeError) as exc:
        first = exc.errors()[0] if isinstance(exc, pydantic.ValidationError) else None
        reason = f"{'.'.join(map(str, first['loc']))}: {first['msg']}" if first else str(exc)
        raise StoreError(
            f"{where}: review {str(row.get('review_id'))[:80]} of caption {str(row.get('caption_id'))[:80]} "
            f"refused: {reason}",
            hint="run `poutine-label store check`; quarantine the part that holds it",
        ) from None
    return review


def stored_answer(text: Any, column: str = "answer_json") -> Annotation:
    """An answer stored as JSON text, validated as a model's answer is (a ValueError if refused)."""
    if not isinstance(text, str):
        raise ValueError(f"{column} is not text")
    checked = validate_answer(text)
    if checked.annotation is None:
        raise ValueError(f"{column} is not a valid answer: {checked.detail}")
    return checked.annotation


def new_session_id() -> str:
    """The folder of one review session's parts (``reviews/<session_id>/``): unique per server start."""
    return f"review-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}-{uuid.uuid4().hex[:8]}"


def write_review(store: CaptionStore, review: Review) -> Path:
    """Write one verdict as its own part (fsynced, renamed into place) and return the part's path."""
    writer = StoreWriter(store.root, review.session_id, store_id=store.store_id)
    try:
        writer.add("reviews", review_row(review))
        written = writer.flush()
        rejected = writer.take_rejected()
    finally:
        writer.close()
    if rejected or not written:
        reason = rejected[0].reason if rejected else "nothing written"
        raise StoreError(f"{store.root}: the review of caption {review.caption_id} was not stored: {reason}")
    return written[0]


def load_reviews(store: CaptionStore, *, every: bool = False) -> list[Review]:
    """The latest verdict per caption and reviewer (``every``: all verdicts), each strictly checked."""
    view = "review_log" if every else "reviews"
    cursor = store.connect().execute(f"SELECT * FROM {view} ORDER BY reviewed_at, review_id")
    names = [d[0] for d in cursor.description]
    where = f"{store.root}/reviews"
    return [review_from_row(dict(zip(names, r, strict=True)), where) for r in cursor.fetchall()]


# The caption columns a verdict keeps as the caption's provenance (``caption_review``).
CAPTION_COLUMNS = (
    "caption_id",
    "frame_key",
    "dataset",
    "split",
    "category",
    "answer_json",
    "model",
    "run_id",
    "created_at",
    "prompt_hash",
    "schema_hash",
)


def caption_of(store: CaptionStore, caption_id: str) -> dict[str, Any]:
    """The provenance columns of one caption and the rules that flag it now; a StoreError if absent."""
    con = store.connect()
    cursor = con.execute(
        f"SELECT {', '.join(CAPTION_COLUMNS)} FROM captions WHERE caption_id = ?", [caption_id]
    )
    row = cursor.fetchone()
    if row is None:
        raise StoreError(f"{store.root}: no caption {caption_id[:80]!r}")
    caption = dict(zip(CAPTION_COLUMNS, row, strict=True))
    flags = con.execute("SELECT DISTINCT rule FROM flags WHERE caption_id = ? ORDER BY rule", [caption_id])
    caption["flags"] = [r[0] for r in flags.fetchall()]
    return caption


def caption_review(
    caption: dict[str, Any],
    *,
    reviewer: str,
    session_id: str,
    verdicts: dict[str, str],
    corrected: Annotation | None = None,
    note: str | None = None,
    stratum: str | None = None,
    reviewed_at: datetime | None = None,
) -> Review:
    """The verdict of ``reviewer`` on ``caption`` (a :func:`caption_of` row), strictly checked."""
    return Review.model_validate(
        {
            **{k: caption[k] for k in ("caption_id", "frame_key", "dataset", "split", "category")},
            "reviewer": reviewer,
            "session_id": session_id,
            "reviewed_at": reviewed_at or datetime.now(UTC),
            "verdicts": verdicts,
            "corrected": corrected,
            "note": note or None,
            "flags": list(caption.get("flags") or []),
            "stratum": stratum,
            "answer": stored_answer(caption["answer_json"], "answer_json"),
            "caption_model": caption.get("model"),
            "caption_run_id": caption.get("run_id"),
            "caption_created_at": caption.get("created_at"),
            "prompt_hash": caption.get("prompt_hash"),
            "schema_hash": caption.get("schema_hash"),
        }
    )
