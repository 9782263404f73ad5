"""The ``openai`` engine: OpenAI-compatible chat endpoints, such as ``vllm serve`` replicas.

This is how one job spreads over many nodes: start ``vllm serve`` on each (or one data-parallel
deployment) and give every base URL to ``--endpoint`` (the ``endpoints`` option). The engine streams (an
:class:`~poutine_label.plugins.AsyncEngine`): each request, submitted the moment the run has
prepared it, encodes its images off the event loop and then waits, first come first served, for a
slot; each endpoint has ``concurrency`` slots (its connections). A request starts as soon as any
slot frees, never when a chunk starts, so no endpoint waits for another request's slow answer. It
takes the best free slot: one whose last try did not fail, on the least loaded endpoint. So a fast
replica takes more work and a dead one takes none: a slot whose try failed rests (``backoff_s``,
doubled per consecutive failure of that slot, capped at 30 s, with jitter) before it takes another
request, while the request is tried again at once on whichever slot frees. Transport failures
(connection errors, timeouts, HTTP 408/409/429/5xx) are retried so, on any endpoint, up to
``max_retries`` times; then the request comes back with an error, which the core's answer policy
counts as a failed attempt (the frame is asked again, then stored as a failure that a later run
asks again). A client error (another HTTP 4xx) is that request's error at once.

A response is data until it is validated. Its body is streamed and read up to
``max_response_bytes`` (4 MiB; a larger body, declared or sent, is not buffered: the read stops),
must be UTF-8 JSON under a JSON content type, is parsed strictly (no duplicate keys, no NaN, no
nesting too deep to parse: ``poutine_label.untrusted.strict_json``) and then through a strict
model of a chat completion (:class:`ChatCompletion`: each choice's ``message.content`` a string or
null, ``finish_reason`` a string of at most 64 characters or null, ``usage`` token counts integers
in ``[0, 2**31 - 1]``; no other type passes, no coercion). A response that fails any of this is
not retried by the engine: it comes back at once as the result's ``malformed`` reason, with the
body as received as its text; the answer policy asks again and, when the attempts are spent,
stores a ``bad_response`` failure with that raw text (a server that answered is not a dead one:
such answers never stop the run). The slot that got it rests as after a transport failure, so a
misbehaving replica takes less work.

The run keeps :meth:`OpenAIEngine.default_in_flight` requests in flight unless told otherwise:
twice the slots, so that a request stands encoded and ready for each slot that frees.

Structured output is requested with the OpenAI ``response_format`` JSON-schema form, which
``vllm serve`` honours. Start the server with whitespace disabled, as for the offline engine::

    vllm serve Qwen/Qwen2.5-VL-72B-Instruct --tensor-parallel-size 4 --mm-encoder-tp-mode data \\
        --limit-mm-per-prompt '{"image": 24, "video": 0}' \\
        --structured-outputs-config '{"backend": "xgrammar", "disable_any_whitespace": true}'

The API key is read from the environment variable named by ``api_key_env`` (default
``OPENAI_API_KEY``; unset means no key) and is never logged or stored.

Options (:class:`OpenAIOptions`, converted by the core): ``endpoints`` (base URLs ending in
``/v1``; ``run --endpoint URL`` adds one), ``concurrency`` slots per endpoint (8), ``timeout_s``
(600), ``max_retries`` (4), ``backoff_s`` (1.0: a slot's rest after a failed try, doubled per
consecutive failure, capped at 30 s), ``api_key_env``, ``served_model`` (default: ``--model``),
``revision`` (the revision the servers were started with, ``vllm serve --revision``; ``run
--model-revision`` fills it; named in the caption identity and recorded as unverified, since the API
does not report it), ``structured`` (true), ``image_format`` (``jpeg`` or ``png``), ``max_response_bytes`` (4 MiB).

``timeout_s`` is the deadline for one request (one try), from connect to the last byte of the
answer: httpx's own timeouts restart with every read, so a server that trickles its answer a byte
at a time would hold a request for as long as it liked; the deadline ends it as a timeout, a
transport failure retried like the others.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import io
import os
import random
import time
from collections import deque
from collections.abc import AsyncGenerator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Literal, cast
from urllib.parse import urlsplit, urlunsplit

import httpx
import pydantic
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator

from poutine_label.columns import Count
from poutine_label.errors import EngineError
from poutine_label.plugins import AsyncEngine, Engine, EngineConfig, GenerationRequest, GenerationResult
from poutine_label.plugins.engines.common import package_version
from poutine_label.plugins.options import OptionError, PluginOptions, lower
from poutine_label.untrusted import RAW_TEXT_LIMIT, UntrustedJSON, strict_json

RETRY_STATUS = {408, 409, 425, 429, 500, 502, 503, 504}
MAX_BACKOFF_S = 30.0
DEFAULT_MAX_RESPONSE_BYTES = 4 * 1024 * 1024
ERROR_BODY_BYTES = 300  # what of an HTTP error's body its message quotes


class _Transient(Exception):
    """A failure worth retrying on any endpoint."""


class OpenAIOptions(PluginOptions):
    """The openai engine's options (``--engine-opt``; ``run --endpoint URL`` fills ``endpoints``)."""

    endpoints: tuple[str, ...] = Field(
        (),
        validate_default=True,
        description="base URLs of the servers, ending in /v1 (run --endpoint URL, repeatable; "
        "as an option: URL,URL or a JSON list)",
    )
    concurrency: int = Field(8, ge=1, description="slots (connections) per endpoint")
    timeout_s: float = Field(
        600.0, gt=0, description="deadline of one try, from connect to the last byte of the answer"
    )
    max_retries: int = Field(4, ge=0, description="tries again after a transport failure, on any endpoint")
    backoff_s: float = Field(
        1.0, ge=0, description="a slot's rest after a failed try, doubled per consecutive failure (max 30 s)"
    )
    api_key_env: str = Field(
        "OPENAI_API_KEY", description="environment variable holding the API key (unset: no key)"
    )
    served_model: str | None = Field(None, description="the model name the server knows (default: --model)")
    revision: str | None = Field(
        None,
        description="the revision the servers were started with (vllm serve --revision; run "
        "--model-revision fills it): recorded, not verified (the API does not report it)",
    )
    structured: bool = Field(True, description="ask for the JSON schema as response_format")
    image_format: Annotated[Literal["jpeg", "png"], BeforeValidator(lower)] = Field(
        "jpeg", description="how images travel (base64 data URIs)"
    )
    max_response_bytes: int = Field(
        DEFAULT_MAX_RESPONSE_BYTES,
        ge=1024,
        description="the most of a response body that is read; a larger one is a bad_response",
    )

    @field_validator("endpoints", mode="after")
    @classmethod
    def _http_urls(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        endpoints = tuple(e.strip().rstrip("/") for e in value if e.strip())
        if not endpoints:
            raise OptionError(
                "the openai engine needs at least one endpoint", hint="--endpoint http://HOST:8000/v1"
            )
        for e in endpoints:
            if urlsplit(e).scheme not in ("http", "https"):
                raise OptionError(
                    f"endpoint {redact(e)!r} is not an http(s) URL", hint="--endpoint http://HOST:8000/v1"
                )
        return endpoints


def redact(url: str) -> str:
    """A URL without user info (``https://user:secret@host`` -> ``https://host``)."""
    parts = urlsplit(url)
    netloc = parts.hostname or ""
    if parts.port:
        netloc += f":{parts.port}"
    return urlunsplit((parts.scheme, netloc, parts.path, "", ""))


def image_data_uri(image: Any, fmt: str = "jpeg") -> str:
    buf = io.BytesIO()
    if fmt == "jpeg":
        image.convert("RGB").save(buf, format="JPEG", quality=95)
    else:
        image.save(buf, format="PNG")
    return f"data:image/{fmt};base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def to_openai_messages(
    messages: Sequence[Mapping[str, Any]], image_format: str = "jpeg"
) -> list[dict[str, Any]]:
    """Our messages with each image part as a base64 ``image_url`` part; text-only turns as strings."""
    out = []
    for msg in messages:
        content = msg["content"]
        if isinstance(content, str):
            out.append({"role": msg["role"], "content": content})
            continue
        if all(p["type"] == "text" for p in content):
            out.append({"role": msg["role"], "content": "".join(p["text"] for p in content)})
            continue
        parts = []
        for p in content:
            if p["type"] == "text":
                parts.append({"type": "text", "text": p["text"]})
            elif p["type"] == "image":
                if p.get("image") is None:
                    raise EngineError("an image part has no decoded image")
                parts.append(
                    {"type": "image_url", "image_url": {"url": image_data_uri(p["image"], image_format)}}
                )
            else:
                parts.append(p)
        out.append({"role": msg["role"], "content": parts})
    return out


# --------------------------------------------------------------------------------------- response
class _Strict(BaseModel):
    # strict: no coercion ("12" is not 12, 1.0 is not 1); the fields a server adds are ignored
    model_config = ConfigDict(strict=True, extra="ignore", frozen=True)


class ChatMessage(_Strict):
    content: str | None = None


class ChatChoice(_Strict):
    message: ChatMessage
    finish_reason: Annotated[str, Field(max_length=64)] | None = None


class ChatUsage(_Strict):
    prompt_tokens: Count | None = None
    completion_tokens: Count | None = None


class ChatCompletion(_Strict):
    """What the engine reads of a chat completion; a body that does not fit is a ``malformed`` result."""

    choices: list[ChatChoice] = Field(min_length=1)
    usage: ChatUsage | None = None


@dataclass(frozen=True)
class _Reply:
    """A response read: its completion, or why it is not one (with the body as received)."""

    completion: ChatCompletion | None
    raw: str
    malformed: str | None
    latency_s: float


def _json_media_type(content_type: str) -> bool:
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or media.endswith("+json")


async def _read_capped(response: httpx.Response, cap: int, keep: int = RAW_TEXT_LIMIT) -> tuple[bytes, bool]:
    """The body (transfer and content encodings decoded: a compressed bomb counts at its decoded
    size), read up to ``cap`` bytes; ``(body, False)``, or ``(its first keep bytes, True)`` when
    it is larger (the rest is never read; a body declared larger is read no further than ``keep``)."""
    keep = min(keep, cap)
    declared = response.headers.get("content-length", "")
    read_up_to = keep if declared.isdigit() and int(declared) > cap else cap
    body = bytearray()
    # an async generator, closed here when the read stops early (else its task is left pending)
    stream = cast(AsyncGenerator[bytes, None], response.aiter_bytes())
    async with contextlib.aclosing(stream) as chunks:
        async for chunk in chunks:
            body += chunk
            if len(body) > read_up_to:
                return bytes(body[:keep]), True
    return bytes(body), False


def read_completion(body: bytes, content_type: str | None) -> tuple[ChatCompletion | None, str | None]:
    """``(completion, None)``, or ``(None, why)`` for a body that is not a strict chat completion."""
    if not body.strip():
        return None, "the response body is empty"
    # no content-type: the body decides
    if content_type is not None and not _json_media_type(content_type):
        return None, f"the response's content-type {content_type[:80]!r} is not JSON"
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as exc:
        return None, f"the response body is not UTF-8 ({exc.reason} at byte {exc.start})"
    try:
        data = strict_json(text)
    except UntrustedJSON as exc:
        return None, f"the response body is not strict JSON: {str(exc)[:200]}"
    try:
        return ChatCompletion.model_validate(data), None
    except pydantic.ValidationError as exc:
        errors = exc.errors(include_url=False, include_input=False)
        first = errors[0]
        where = ".".join(str(p) for p in first["loc"]) or "<root>"
        more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
        return None, f"the response is not a chat completion: {where}: {first['msg']}{more}"
    except RecursionError:
        return None, "the response is not a chat completion: nested too deeply to validate"


# ------------------------------------------------------------------------------------------ slots
@dataclass(eq=False)
class _Endpoint:
    url: str
    client: httpx.AsyncClient
    index: int
    busy: int = 0  # its slots answering a request now


@dataclass(eq=False)
class _Slot:
    endpoint: _Endpoint
    failures: int = 0  # consecutive failed tries on this slot (its backoff doubles with each)
    rest_until: float = 0.0  # loop time before which it takes no request
    busy: bool = False


@dataclass(eq=False)
class _SlotPool:
    """Every endpoint's slots, handed to the waiting requests first come, first served.

    Lives on the engine's event loop and is used only there (no locks). A slot is free when it is
    not busy and not resting; of the free slots, a request takes one whose last try did not fail,
    then the one on the least loaded endpoint, then the first endpoint given. A slot that rests
    wakes the waiters by a timer, since no release will.
    """

    slots: list[_Slot]
    backoff_s: float
    _waiters: deque[asyncio.Future[_Slot]] = field(default_factory=deque, init=False)
    _timer: asyncio.TimerHandle | None = field(default=None, init=False)

    @classmethod
    def over(cls, endpoints: list[_Endpoint], concurrency: int, backoff_s: float) -> _SlotPool:
        return cls([_Slot(e) for e in endpoints for _ in range(concurrency)], backoff_s)

    async def acquire(self) -> _Slot:
        """The best free slot, once one is free and every request that waited before has one."""
        if not self._waiters:
            slot = self._best(asyncio.get_running_loop().time())
            if slot is not None:
                return self._take(slot)
        waiter: asyncio.Future[_Slot] = asyncio.get_running_loop().create_future()
        self._waiters.append(waiter)
        self._arm()
        try:
            return await waiter
        except asyncio.CancelledError:
            if waiter.done() and not waiter.cancelled():  # handed a slot as it was cancelled
                self.release(waiter.result(), None)
            with contextlib.suppress(ValueError):
                self._waiters.remove(waiter)
            raise

    def release(self, slot: _Slot, healthy: bool | None) -> None:
        """Give ``slot`` back. ``healthy``: its try succeeded (True: its backoff resets), failed in
        transport (False: it rests before it takes another), or says nothing of the endpoint (None)."""
        slot.busy = False
        slot.endpoint.busy -= 1
        if healthy:
            slot.failures = 0
        elif healthy is False:
            slot.failures += 1
            delay = min(MAX_BACKOFF_S, self.backoff_s * 2 ** (slot.failures - 1))
            slot.rest_until = asyncio.get_running_loop().time() + delay * (0.5 + random.random() / 2)
        self._dispatch()

    def _best(self, now: float) -> _Slot | None:
        free = [s for s in self.slots if not s.busy and s.rest_until <= now]
        return min(free, key=lambda s: (s.failures > 0, s.endpoint.busy, s.endpoint.index), default=None)

    def _take(self, slot: _Slot) -> _Slot:
        slot.busy = True
        slot.endpoint.busy += 1
        return slot

    def _dispatch(self) -> None:
        now = asyncio.get_running_loop().time()
        while self._waiters:
            if self._waiters[0].done():  # its request was cancelled
                self._waiters.popleft()
                continue
            slot = self._best(now)
            if slot is None:
                break
            self._waiters.popleft().set_result(self._take(slot))
        self._arm()

    def _arm(self) -> None:
        """While requests wait, dispatch again when the first resting slot has rested."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if not self._waiters:
            return
        loop = asyncio.get_running_loop()
        resting = [s.rest_until for s in self.slots if not s.busy and s.rest_until > loop.time()]
        if resting:
            self._timer = loop.call_at(min(resting), self._dispatch)


# ----------------------------------------------------------------------------------------- engine
class OpenAIEngine(AsyncEngine, Engine[OpenAIOptions]):
    """Chat completions over HTTP against one or more OpenAI-compatible endpoints, one coroutine
    per request (``generate(chunk)`` comes from :class:`~poutine_label.plugins.AsyncEngine`)."""

    description: ClassVar[str] = "OpenAI-compatible endpoints (vllm serve replicas): concurrency, retries"

    def __init__(self, config: EngineConfig) -> None:
        super().__init__(config)  # converts config.options into self.options (OpenAIOptions)
        self.served_model = self.options.served_model or config.model
        key = os.environ.get(self.options.api_key_env) if self.options.api_key_env else None
        self._headers = {"Authorization": f"Bearer {key}"} if key else {}
        self._endpoints: list[_Endpoint] = []
        self._pool: _SlotPool | None = None  # made on the engine's loop (astart)
        self.stats = {"requests": 0, "retries": 0, "errors": 0, "malformed": 0}

    def default_in_flight(self) -> int:
        """Twice the slots (endpoints x ``concurrency``): one request answering in each slot and one
        encoded and waiting to take it when it frees."""
        return 2 * len(self.options.endpoints) * self.options.concurrency

    # ------------------------------------------------------------------ the loop's resources
    async def astart(self) -> None:
        n = self.options.concurrency
        limits = httpx.Limits(max_connections=n, max_keepalive_connections=n)
        # httpx's connect/read/write/pool timeouts are each at most the request's deadline (_post)
        self._endpoints = [
            _Endpoint(
                url,
                httpx.AsyncClient(
                    base_url=url, headers=self._headers, timeout=self.options.timeout_s, limits=limits
                ),
                i,
            )
            for i, url in enumerate(self.options.endpoints)
        ]
        self._pool = _SlotPool.over(self._endpoints, n, self.options.backoff_s)

    async def aclose(self) -> None:
        for endpoint in self._endpoints:
            await endpoint.client.aclose()
        self._endpoints, self._pool = [], None

    # ------------------------------------------------------------------ requests
    async def agenerate(self, request: GenerationRequest) -> GenerationResult:
        """One request, tried on a free slot and again after each transport failure, up to
        ``max_retries`` times; every failure comes back as the result's ``error``."""
        try:  # JPEG/PNG encoding is CPU work: off the loop, which serves every other request
            body = await asyncio.to_thread(self._body, request)
        except EngineError as exc:
            return self._failed(request, str(exc))
        tries = 0
        while True:
            tries += 1
            try:
                reply = await self._try(body)
            except _Transient as exc:
                if tries > self.options.max_retries:
                    return self._failed(request, f"{exc} (after {tries} tries)")
                self.stats["retries"] += 1
                continue
            except EngineError as exc:  # a client error: the same request would fail again
                return self._failed(request, str(exc))
            self.stats["requests"] += 1
            return self._result(request, reply)

    async def _try(self, body: dict[str, Any]) -> _Reply:
        """One try on the best free slot, given back however the try ends (cancelled too)."""
        assert self._pool is not None, "astart runs before any request"
        slot = await self._pool.acquire()
        healthy: bool | None = None  # a client error or a cancellation says nothing of the endpoint
        try:
            reply = await self._post(slot.endpoint, body)
            healthy = reply.malformed is None  # a replica that answers garbage rests too
            return reply
        except _Transient:
            healthy = False
            raise
        finally:
            self._pool.release(slot, healthy)

    def _failed(self, request: GenerationRequest, error: str) -> GenerationResult:
        self.stats["errors"] += 1
        return GenerationResult(request.request_id, None, error=error)

    def _body(self, request: GenerationRequest) -> dict[str, Any]:
        s = request.sampling
        body: dict[str, Any] = {
            "model": self.served_model,
            "messages": to_openai_messages(request.messages, self.options.image_format),
            "temperature": s.temperature,
            "top_p": s.top_p,
            "max_tokens": s.max_tokens,
        }
        if s.seed is not None:
            body["seed"] = s.seed
        if self.options.structured and request.json_schema is not None:
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {"name": "poutine_annotation", "schema": request.json_schema, "strict": True},
            }
        return body

    async def _post(self, endpoint: _Endpoint, body: dict[str, Any]) -> _Reply:
        """One try: the response read (at most ``max_response_bytes``) and checked, and its latency;
        the whole exchange within ``timeout_s``."""
        t0 = time.perf_counter()
        timeout_s = self.options.timeout_s
        cap = self.options.max_response_bytes
        where = redact(endpoint.url)
        try:
            async with asyncio.timeout(timeout_s):  # not reset by each byte, as httpx's are
                async with endpoint.client.stream("POST", "/chat/completions", json=body) as response:
                    status = response.status_code
                    if status in RETRY_STATUS:
                        raise _Transient(f"{where}: HTTP {status}")
                    if status >= 400:
                        quoted, _ = await _read_capped(response, ERROR_BODY_BYTES, ERROR_BODY_BYTES)
                        text = quoted.decode("utf-8", "backslashreplace")
                        raise EngineError(f"{where}: HTTP {status}: {text}")
                    raw, over = await _read_capped(response, cap)
                    content_type = response.headers.get("content-type")
        except TimeoutError:
            raise _Transient(
                f"{where}: Timeout: no complete answer within timeout_s={timeout_s:g} s"
            ) from None
        except httpx.DecodingError as exc:  # a body whose content-encoding does not decode
            raw, over, content_type = b"", False, None
            malformed: str | None = f"the response body does not decode: {exc}"
        except (httpx.RequestError, httpx.TimeoutException) as exc:
            raise _Transient(f"{where}: {type(exc).__name__}: {exc}") from None
        else:
            if over:
                malformed = f"the response body is over max_response_bytes={cap} (the rest was not read)"
            else:
                completion, malformed = read_completion(raw, content_type)
                if completion is not None:
                    return _Reply(completion, "", None, time.perf_counter() - t0)
        text = raw.decode("utf-8", "backslashreplace")
        return _Reply(None, text, f"{where}: {malformed}", time.perf_counter() - t0)

    def _result(self, request: GenerationRequest, reply: _Reply) -> GenerationResult:
        if reply.completion is None:
            self.stats["malformed"] += 1
            return GenerationResult(
                request.request_id, reply.raw, latency_s=reply.latency_s, malformed=reply.malformed
            )
        choice = reply.completion.choices[0]
        usage = reply.completion.usage or ChatUsage()
        return GenerationResult(
            request_id=request.request_id,
            text=choice.message.content,
            finish_reason=choice.finish_reason,
            prompt_tokens=usage.prompt_tokens,
            completion_tokens=usage.completion_tokens,
            latency_s=reply.latency_s,
        )

    # ------------------------------------------------------------------ provenance
    def info(self) -> dict[str, Any]:
        """The revision, when one is given, is the one the servers are said to serve: the API does
        not report it, so the record says it is unverified."""
        revision = (
            {"revision": self.options.revision, "revision_verified": False} if self.options.revision else {}
        )
        return {
            "model": self.served_model,
            **revision,
            "endpoints": [redact(e) for e in self.options.endpoints],
            "concurrency_per_endpoint": self.options.concurrency,
            "versions": {"httpx": package_version("httpx")},
        }
