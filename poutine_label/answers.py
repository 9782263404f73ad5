"""The answer policy shared by every engine: parse, validate, retry, classify failures.

Engines only return raw text and counts. Here each answer is

1. rejected when the engine stopped at ``max_tokens`` (``finish_reason == "length"``): a truncated
   answer is never repaired;
2. parsed as strict JSON (no NaN/Infinity, one object, nothing after it);
3. validated with ``jsonschema`` against the published ``schemas/annotation.schema.json``;
4. validated with the Pydantic :class:`~poutine_label.schemas.Annotation` model.

Before that, every field of the engine's :class:`~poutine_label.plugins.GenerationResult` is
treated as untrusted (``read_result``): text that is not a string, a ``finish_reason`` that is not
a short string, or a response the engine could not read (``malformed``) is a ``bad_response``
failure; token counts that are not integers in ``[0, 2**31 - 1]`` and latencies that are not
finite non-negative numbers are left out (``None``), so a report only ever adds validated counts.
The JSON parse (``poutine_label.untrusted.strict_json``) refuses duplicate keys (a ``schema``
failure: the last value would win silently) and nesting too deep to parse (``invalid_json``, never
a ``RecursionError``); an answer that is not valid Unicode (a lone surrogate, which no store can hold) is
``invalid_json``. Control characters (NUL, ANSI escapes) that JSON escapes in a valid answer are
kept as the model wrote them (the store holds them; every human-readable output escapes them,
``cli/output.py``): a caption is what the model said, never an edited copy.

A request that fails is sent again, up to ``RetryPolicy.max_attempts`` in all, with the sampling
temperature raised by ``temperature_step`` per attempt (a greedy retry would repeat itself) and a
new seed. What still fails is returned as a failure with its raw text, reason and attempt count; it
is never stored as a caption (the row builders cap and escape that raw text for storage).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from numbers import Integral, Real
from typing import Any

import jsonschema
import pydantic

from poutine_label.columns import INT32_MAX
from poutine_label.plugins import Engine, GenerationRequest, GenerationResult, SamplingParams
from poutine_label.schemas import Annotation, published_schema
from poutine_label.store.tables import (
    REASON_EMPTY,
    REASON_ENGINE,
    REASON_JSON,
    REASON_LENGTH,
    REASON_MODEL,
    REASON_RESPONSE,
    REASON_SCHEMA,
)
from poutine_label.untrusted import UntrustedJSON, bounded_repr, strict_json, type_name

# A finish reason is a short word ("stop", "length", "tool_calls", a server's own); longer is not one.
MAX_FINISH_REASON_CHARS = 64


@dataclass(frozen=True)
class RetryPolicy:
    max_attempts: int = 3
    temperature_step: float = 0.3
    max_temperature: float = 1.0

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be at least 1")

    def sampling_for(self, base: SamplingParams, attempt: int) -> SamplingParams:
        """Sampling parameters of the ``attempt``-th try (1-based)."""
        if attempt == 1:
            return base
        temperature = min(self.max_temperature, base.temperature + self.temperature_step * (attempt - 1))
        seed = None if base.seed is None else base.seed + attempt - 1
        return replace(base, temperature=max(temperature, base.temperature), seed=seed)

    def to_json(self) -> dict[str, Any]:
        return {
            "max_attempts": self.max_attempts,
            "temperature_step": self.temperature_step,
            "max_temperature": self.max_temperature,
        }


@dataclass(frozen=True)
class Verdict:
    annotation: Annotation | None
    reason: str | None = None
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.annotation is not None


@lru_cache(maxsize=4)
def _validator(filename: str) -> jsonschema.protocols.Validator:
    schema = published_schema(filename)
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def _lone_surrogate(text: str) -> str | None:
    """Where ``text`` is not valid Unicode (a lone surrogate), or None."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        return f"U+{ord(text[exc.start]):04X} at character {exc.start}"
    return None


def _strings(obj: Any) -> list[str]:
    """Every string of a JSON value (keys too), without recursion."""
    found: list[str] = []
    stack = [obj]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            found.append(item)
        elif isinstance(item, dict):
            found.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
    return found


def validate_answer(
    text: str | None, finish_reason: str | None = None, schema_file: str = "annotation.schema.json"
) -> Verdict:
    """Check one raw answer; see the module docstring for the order of the checks."""
    if finish_reason == "length":
        return Verdict(None, REASON_LENGTH, "the engine stopped at max_tokens; the answer is truncated")
    if text is not None and not isinstance(text, str):
        return Verdict(None, REASON_RESPONSE, f"the answer is a {type_name(text)}, not text")
    if text is None or not text.strip():
        return Verdict(None, REASON_EMPTY, "the engine returned no text")
    where = _lone_surrogate(text)
    if where is not None:
        return Verdict(None, REASON_JSON, f"the answer is not valid Unicode: a lone surrogate {where}")
    try:
        obj = strict_json(text)
    except UntrustedJSON as exc:
        return Verdict(None, REASON_SCHEMA if exc.kind == "duplicate_key" else REASON_JSON, str(exc))
    for string in _strings(obj):
        where = _lone_surrogate(string)
        if where is not None:  # an escaped lone surrogate ("\\ud800") decodes to one
            return Verdict(None, REASON_JSON, f"a JSON string is not valid Unicode: a lone surrogate {where}")
    try:
        errors = sorted(_validator(schema_file).iter_errors(obj), key=lambda e: list(e.absolute_path))
    except RecursionError:
        return Verdict(None, REASON_SCHEMA, "the answer is nested too deeply to validate")
    if errors:
        first = errors[0]
        where = "/".join(str(p) for p in first.absolute_path) or "<root>"
        return Verdict(
            None,
            REASON_SCHEMA,
            f"{where}: {first.message}" + (f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""),
        )
    try:
        annotation = Annotation.model_validate(obj)
    except pydantic.ValidationError as exc:
        return Verdict(None, REASON_MODEL, _first_error(exc))
    return Verdict(annotation)


def _first_error(exc: pydantic.ValidationError) -> str:
    """The first error of a validation, without the offending input (which may be huge)."""
    first = exc.errors(include_url=False, include_input=False)[0]
    where = ".".join(str(p) for p in first["loc"]) or "<root>"
    return f"{where}: {first['msg']}"


@dataclass(frozen=True)
class ReadResult:
    """The fields of an engine's result that passed their checks (``read_result``)."""

    text: str | None
    finish_reason: str | None
    prompt_tokens: int | None
    completion_tokens: int | None
    latency_s: float | None


def _token_count(value: Any) -> int | None:
    if isinstance(value, Integral) and not isinstance(value, bool) and 0 <= int(value) <= INT32_MAX:
        return int(value)
    return None


def _latency(value: Any) -> float | None:
    if isinstance(value, Real) and not isinstance(value, bool):
        seconds = float(value)
        if math.isfinite(seconds) and seconds >= 0:
            return seconds
    return None


def read_result(result: GenerationResult) -> tuple[ReadResult, Verdict | None]:
    """``result``'s fields as checked values, and the verdict when the result itself is a failure
    (an engine error, a response the engine could not read, a field of the wrong type)."""
    text, finish = result.text, result.finish_reason
    raw = text if text is None or isinstance(text, str) else bounded_repr(text)
    finish_ok = finish is None or (isinstance(finish, str) and len(finish) <= MAX_FINISH_REASON_CHARS)
    read = ReadResult(
        text=raw,
        finish_reason=finish if finish_ok else None,
        prompt_tokens=_token_count(result.prompt_tokens),
        completion_tokens=_token_count(result.completion_tokens),
        latency_s=_latency(result.latency_s),
    )
    if result.error is not None:
        error = result.error if isinstance(result.error, str) else bounded_repr(result.error)
        return read, Verdict(None, REASON_ENGINE, error or "the engine failed (it gave no reason)")
    if result.malformed is not None:
        why = result.malformed if isinstance(result.malformed, str) else bounded_repr(result.malformed)
        return read, Verdict(
            None, REASON_RESPONSE, why or "the engine could not read the response (no reason given)"
        )
    if text is not None and not isinstance(text, str):
        return read, Verdict(None, REASON_RESPONSE, f"the engine's text is a {type_name(text)}, not a string")
    if not finish_ok:
        what = f"{len(finish)} characters long" if isinstance(finish, str) else f"a {type_name(finish)}"
        return read, Verdict(None, REASON_RESPONSE, f"the finish_reason is {what}, not a short string")
    return read, None


@dataclass
class Answer:
    """The outcome of one request after the policy: a caption or a failure, with its history."""

    request_id: str
    annotation: Annotation | None
    raw_text: str | None
    attempts: int
    finish_reason: str | None
    prompt_tokens: int | None
    completion_tokens: int | None
    latency_s: float | None
    reason: str | None = None
    detail: str = ""
    sampling: SamplingParams | None = None
    history: list[str] = field(default_factory=list)  # failure reason of each failed attempt

    @property
    def ok(self) -> bool:
        return self.annotation is not None


@dataclass
class _InFlight:
    request: GenerationRequest  # as first given
    attempt: int = 1
    history: list[str] = field(default_factory=list)  # failure reason of each failed attempt


class AnswerTracker:
    """The answer policy for requests in a stream: each result is either the request's answer or
    the request to send next (the same prompt, the next attempt's sampling).

    >>> tracker = AnswerTracker(policy)                  # doctest: +SKIP
    >>> stream.submit(tracker.first(request))            # doctest: +SKIP
    >>> answer, retry = tracker.result(result)           # one of the two is None
    """

    def __init__(
        self, policy: RetryPolicy, on_attempt: Callable[[GenerationResult, Verdict], None] | None = None
    ) -> None:
        self.policy = policy
        self.on_attempt = on_attempt
        self._in_flight: dict[str, _InFlight] = {}

    def first(self, request: GenerationRequest) -> GenerationRequest:
        """Start tracking ``request``; returns what to send for the first attempt."""
        if request.request_id in self._in_flight:
            raise ValueError(f"request {request.request_id!r} is already in flight")
        self._in_flight[request.request_id] = _InFlight(request)
        return replace(request, sampling=self.policy.sampling_for(request.sampling, 1))

    def result(self, result: GenerationResult) -> tuple[Answer | None, GenerationRequest | None]:
        """Judge one result: ``(answer, None)`` when the request is done (valid, or out of
        attempts), else ``(None, retry)`` with the request of the next attempt."""
        rid = result.request_id
        tracked = self._in_flight.get(rid)
        if tracked is None:
            raise RuntimeError(f"a result for request {rid!r}, which is not in flight")
        original, attempt = tracked.request, tracked.attempt
        read, verdict_of_result = read_result(result)
        verdict = verdict_of_result or validate_answer(read.text, read.finish_reason)
        if self.on_attempt is not None:
            self.on_attempt(result, verdict)
        if not verdict.ok:
            tracked.history.append(verdict.reason or "?")
            if attempt < self.policy.max_attempts:
                tracked.attempt += 1
                next_sampling = self.policy.sampling_for(original.sampling, tracked.attempt)
                return None, replace(original, sampling=next_sampling)
        del self._in_flight[rid]
        answer = Answer(
            request_id=rid,
            annotation=verdict.annotation,
            raw_text=read.text,
            attempts=attempt,
            finish_reason=read.finish_reason,
            prompt_tokens=read.prompt_tokens,
            completion_tokens=read.completion_tokens,
            latency_s=read.latency_s,
            reason=verdict.reason,
            detail=verdict.detail,
            sampling=self.policy.sampling_for(original.sampling, attempt),
            history=tracked.history,
        )
        return answer, None


def answer_requests(
    engine: Engine,
    requests: Sequence[GenerationRequest],
    policy: RetryPolicy,
    on_attempt: Callable[[GenerationResult, Verdict], None] | None = None,
) -> list[Answer]:
    """Run requests through ``engine.generate`` under ``policy`` in rounds (the chunk contract);
    returns one :class:`Answer` per request, in order. A run streams instead (``AnswerTracker``).

    An exception from ``engine.generate`` itself propagates: the caller keeps what was already
    answered and stops (the run stays resumable).
    """
    tracker = AnswerTracker(policy, on_attempt)
    answers: dict[str, Answer] = {}
    pending = [tracker.first(r) for r in requests]
    while pending:
        results = engine.generate(pending)
        if len(results) != len(pending):
            raise RuntimeError(f"engine returned {len(results)} results for {len(pending)} requests")
        pending = []
        for result in results:
            answer, retry = tracker.result(result)
            if retry is not None:
                pending.append(retry)
            else:
                assert answer is not None
                answers[answer.request_id] = answer
    return [answers[r.request_id] for r in requests]
