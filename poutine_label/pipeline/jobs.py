"""A ``Job``: one frame prepared for the engine, the hand-over between preparation and inference.

Preparation (decoding and resizing images, rendering the chat) can run in a worker process; a job
is therefore plain, picklable data: the messages with their decoded images, and the columns the
store needs (key, inputs, template), already computed. The frame and its lazy image sources stay
in the worker. ``pipeline.rows`` builds the store's rows from jobs (one way: jobs know no rows).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from poutine_label.chat import ChatMessage
from poutine_label.frames import Frame, calibrations_json, frame_values
from poutine_label.images import ImagePolicy
from poutine_label.prompts import PreparedPrompt, render_annotation_prompt


def key_columns(frame: Frame) -> dict[str, Any]:
    return frame.key.columns()


def input_columns(prepared: PreparedPrompt) -> dict[str, Any]:
    """``columns.InputColumns`` of a prepared frame: its values (``frames.frame_values``, as every
    other view of a frame has them) and the prepared images."""
    frame = prepared.frame
    return {
        **frame_values(frame),
        "images": [img.columns() for img in prepared.images],
        "calibrations_json": json.dumps(calibrations_json(frame), sort_keys=True),
    }


@dataclass
class Job:
    caption_id: str
    messages: list[ChatMessage]
    key: dict[str, Any]
    inputs: dict[str, Any]
    template: dict[str, str]
    image_tokens: int
    redo: int = 0  # n-th re-label of a flagged caption (run --redo flagged)
    base_caption_id: str | None = None  # the first caption's id when redo > 0

    @property
    def frame_key(self) -> str:
        return self.key["frame_key"]


def prepare_job(frame: Frame, caption_id: str, policy: ImagePolicy) -> Job:
    prepared = render_annotation_prompt(frame, policy)
    t = prepared.template
    return Job(
        caption_id=caption_id,
        messages=prepared.messages,
        key=key_columns(frame),
        inputs=input_columns(prepared),
        template={"prompt_name": t.name, "prompt_variant": t.variant, "prompt_hash": t.hash},
        image_tokens=prepared.image_tokens,
    )
