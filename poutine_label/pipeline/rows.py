"""Builders of store rows from frames, jobs and answers (the schemas are the
store's, ``store/tables.py``: the store itself knows rows and tables only).

A failure keeps the answer's raw text as received, but stored: at most ``RAW_TEXT_LIMIT``
characters (64 KiB; the full size is noted in ``detail``), with what a UTF-8 column cannot hold
(lone surrogates, NUL) escaped (``poutine_label.untrusted.storable_text``), so no failure row is
ever refused by the writer for its text. A caption's text passed the answer policy, which refuses
answers that are not valid Unicode."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from poutine_label.answers import Answer
from poutine_label.frames import Frame, ReaderIssue
from poutine_label.pipeline.jobs import Job, key_columns
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES
from poutine_label.untrusted import DETAIL_LIMIT, capped_text, storable_text


@dataclass(frozen=True)
class Provenance:
    """What produced a caption; identical for every row of one run."""

    model: str
    model_revision: str | None
    engine: str
    schema_hash: str
    sampling_json: str
    image_policy_json: str
    run_id: str

    def row(self, template: dict[str, str]) -> dict[str, Any]:
        return {
            "model": self.model,
            "model_revision": self.model_revision,
            "engine": self.engine,
            **template,  # prompt_name, prompt_variant, prompt_hash
            "schema_hash": self.schema_hash,
            "sampling_json": self.sampling_json,
            "image_policy_json": self.image_policy_json,
            "run_id": self.run_id,
            "created_at": datetime.now(UTC),
        }


def usage_columns(job: Job, answer: Answer) -> dict[str, Any]:
    return {
        "attempts": answer.attempts,
        "finish_reason": None if answer.finish_reason is None else storable_text(answer.finish_reason),
        "prompt_tokens": answer.prompt_tokens,
        "completion_tokens": answer.completion_tokens,
        "image_tokens": job.image_tokens,
        "latency_s": answer.latency_s,
    }


def caption_row(job: Job, answer: Answer, prov: Provenance) -> dict[str, Any]:
    annotation = answer.annotation
    if annotation is None:
        raise ValueError("caption_row needs a validated answer")
    objects = annotation.critical_objects
    return {
        "caption_id": job.caption_id,
        **job.key,
        **{f"critical_{name}": getattr(objects, name) == "yes" for name in CRITICAL_OBJECT_CLASSES},
        "yes_classes": objects.yes_classes(),
        "explanation": annotation.explanation,
        "speed": annotation.meta_behaviour.speed,
        "command": annotation.meta_behaviour.command,
        "answer_json": answer.raw_text,
        **job.inputs,
        **prov.row(job.template),
        **usage_columns(job, answer),
        "redo": job.redo,
        "base_caption_id": job.base_caption_id or job.caption_id,
    }


def failure_row(job: Job, answer: Answer, prov: Provenance) -> dict[str, Any]:
    raw, note = (None, "") if answer.raw_text is None else capped_text(answer.raw_text)
    detail, _ = capped_text(answer.detail, DETAIL_LIMIT)
    return {
        "caption_id": job.caption_id,
        **job.key,
        "reason": answer.reason,
        "detail": storable_text(f"{detail} {note}" if note else detail),
        "raw_text": None if raw is None else storable_text(raw),
        "history": answer.history,
        **prov.row(job.template),
        **usage_columns(job, answer),
    }


def frame_row(frame: Frame, status: str, reason: str | None, run_id: str) -> dict[str, Any]:
    return {
        **key_columns(frame),
        "status": status,
        "reason": reason,
        "source": None,
        "intent": frame.intent,
        "speed_mps": float(frame.speed_mps),
        "category": frame.category,
        "has_future": frame.future_xy is not None,
        "run_id": run_id,
        "created_at": datetime.now(UTC),
    }


def issue_row(issue: ReaderIssue, dataset: str, run_id: str) -> dict[str, Any]:
    return {
        "frame_key": issue.key,
        "dataset": dataset,
        "split": None,
        "scenario_id": None,
        "frame_index": None,
        "status": "bad_input",
        "reason": issue.reason,
        "source": f"{issue.file} [{issue.record}]" if issue.record else issue.file,
        "intent": None,
        "speed_mps": None,
        "category": None,
        "has_future": None,
        "run_id": run_id,
        "created_at": datetime.now(UTC),
    }
