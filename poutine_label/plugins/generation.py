"""What the run hands an engine and what it gets back: plain data, below the engine contract.

``poutine_label.plugins`` (the :class:`~poutine_label.plugins.Engine` contract) and
``poutine_label.plugins.streaming`` (the hand-over) both build on these, and plugins import them
from ``poutine_label.plugins`` as before; this module imports nothing above ``chat``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from poutine_label.chat import ChatMessage


@dataclass(frozen=True)
class SamplingParams:
    temperature: float = 0.0
    top_p: float = 1.0
    max_tokens: int = 1024
    seed: int | None = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "temperature": self.temperature,
            "top_p": self.top_p,
            "max_tokens": self.max_tokens,
            "seed": self.seed,
        }


@dataclass
class GenerationRequest:
    request_id: str
    messages: list[ChatMessage]  # typed parts: poutine_label/chat.py
    sampling: SamplingParams
    json_schema: dict[str, Any] | None = None


@dataclass
class GenerationResult:
    """What an engine returns for one request: raw text and counts. Engines never validate the
    answer; the core's answer policy (``poutine_label.answers``) trusts none of these fields and
    checks each (a value of the wrong type or out of range is a failure or left out, never a crash).

    ``error``: nothing was answered (a transport or engine failure): a failed attempt that a later
    run asks again. ``malformed``: the engine got a response it could not read (a body that is not
    a completion, a field of the wrong type, a body over the size cap): why, with ``text`` holding
    the response as received (an answer, kept as a failure with its raw text once retries are spent).
    """

    request_id: str
    text: str | None
    finish_reason: str | None = None
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    latency_s: float | None = None
    error: str | None = None  # transport/engine error for this request (retried by the answer policy)
    malformed: str | None = None  # why the response could not be read (``text``: the raw response)
