"""The ``placeholder`` engine: schema-valid answers without a model, for smoke tests of readers and runs.

It loads nothing (no torch, no weights, no server) and answers every request at once. An answer
is derived from a BLAKE2b hash of the request's messages (each text part, and each image part's
``uuid``: the view's reference and size, never its pixels): the same request always gets the same
answer, and two frames, whose prompts differ, get different but reproducible answers. Every
answer is valid for the published annotation schema (``schemas.Annotation``): each critical
object class ``yes`` or ``no``, one speed and one command label from the schema's lists, and an
explanation that says what it is (``placeholder caption from the model-free `placeholder` engine``),
so nobody mistakes a stored placeholder for a model's caption; ``info()`` names the engine as its
provenance, and the caption's model is whatever ``--model`` says (``placeholder`` by convention).

A plugin author runs a new reader end to end with the core alone installed:
``poutine-label run -d MY-READER --root DATA -e placeholder -m placeholder``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from typing import Any

from pydantic import Field

from poutine_label.chat import ChatMessage
from poutine_label.hashing import canonical_json
from poutine_label.plugins import Engine, GenerationRequest, GenerationResult
from poutine_label.plugins.engines.common import package_version
from poutine_label.plugins.options import PluginOptions
from poutine_label.schemas import COMMAND_LABELS, CRITICAL_OBJECT_CLASSES, EXPLANATION_MAX_CHARS, SPEED_LABELS

PLACEHOLDER_EXPLANATION = "placeholder caption from the model-free `placeholder` engine, not a model's answer"
PROVENANCE = "poutine-label placeholder engine (no model)"


class PlaceholderOptions(PluginOptions):
    """The placeholder engine's options (``--engine-opt``)."""

    explanation: str = Field(
        PLACEHOLDER_EXPLANATION,
        min_length=1,
        max_length=EXPLANATION_MAX_CHARS,
        description="the explanation of every answer",
    )
    yes_fraction: float = Field(
        0.25, ge=0.0, le=1.0, description="about this share of the critical object classes is answered yes"
    )


def messages_digest(messages: Sequence[ChatMessage]) -> bytes:
    """A BLAKE2b digest of the messages' roles, texts and image ids (never their pixels)."""
    parts: list[Any] = []
    for message in messages:
        content: list[Any] = []
        for part in message["content"]:
            if part["type"] == "text":
                content.append(["text", part["text"]])
            else:
                content.append(["image", part["uuid"]])
        parts.append([message["role"], content])
    return hashlib.blake2b(canonical_json(parts).encode("utf-8"), digest_size=32).digest()


def placeholder_answer(
    messages: Sequence[ChatMessage],
    explanation: str = PLACEHOLDER_EXPLANATION,
    yes_fraction: float = 0.25,
) -> dict[str, Any]:
    """The answer for ``messages``: every label chosen by one byte of their digest."""
    digest = messages_digest(messages)
    threshold = round(yes_fraction * 256)
    objects = {
        name: "yes" if digest[i] < threshold else "no" for i, name in enumerate(CRITICAL_OBJECT_CLASSES)
    }
    n = len(CRITICAL_OBJECT_CLASSES)
    return {
        "critical_objects": objects,
        "explanation": explanation,
        "meta_behaviour": {
            "speed": SPEED_LABELS[digest[n] % len(SPEED_LABELS)],
            "command": COMMAND_LABELS[digest[n + 1] % len(COMMAND_LABELS)],
        },
    }


class PlaceholderEngine(Engine[PlaceholderOptions]):
    """Deterministic, schema-valid answers without a model; see the module docstring."""

    description = "model-free placeholder answers, deterministic per request (reader smoke tests, no GPU)"

    def generate(self, requests: Sequence[GenerationRequest]) -> list[GenerationResult]:
        results = []
        for request in requests:
            answer = placeholder_answer(request.messages, self.options.explanation, self.options.yes_fraction)
            text = json.dumps(answer, separators=(",", ":"))
            results.append(
                GenerationResult(
                    request.request_id,
                    text,
                    "stop",
                    latency_s=0.0,  # no token counts: nothing is tokenised
                )
            )
        return results

    def info(self) -> dict[str, Any]:
        return {
            "model": self.config.model,
            "revision": "placeholder",
            "engine": PROVENANCE,
            "versions": {"poutine-label": package_version("poutine-label")},
        }
