"""The ``openai`` engine: OpenAI-compatible chat endpoints, such as ``vllm serve`` replicas.

This is how one job spreads over many nodes: start ``vllm serve`` on each (or one data-parallel
deployment) and give every base URL to ``--endpoint``. Requests of a chunk go into one queue; each
endpoint runs ``concurrency`` workers that pull from it, so a fast replica takes more work and a
dead one takes none. Transport failures (connection errors, timeouts, HTTP 408/409/429/5xx, a body
that is not a chat completion) are retried with exponential backoff and jitter, on any endpoint,
up to ``max_retries`` times; then the request comes back as an engine error, which the core's
answer policy counts as a failed attempt (the frame is asked again, then stored as a failure).

Structured output is requested with the OpenAI ``response_format`` JSON-schema form, which
``vllm serve`` honours. Start the server with whitespace disabled, as for the offline engine::

    vllm serve Qwen/Qwen2.5-VL-72B-Instruct --tensor-parallel-size 4 --mm-encoder-tp-mode data \\
        --limit-mm-per-prompt '{"image": 24, "video": 0}' \\
        --structured-outputs-config '{"backend": "xgrammar", "disable_any_whitespace": true}'

The API key is read from the environment variable named by ``api_key_env`` (default
``OPENAI_API_KEY``; unset means no key) and is never logged or stored.

Options: ``endpoint`` (base URLs ending in ``/v1``, comma separated), ``concurrency`` per endpoint
(8), ``timeout_s`` (600), ``max_retries`` (4), ``backoff_s`` (1.0, doubled per retry, capped at
30), ``api_key_env``, ``served_model`` (default: ``--model``), ``structured`` (true),
``image_format`` (``jpeg`` or ``png``).

``timeout_s`` is the deadline for one request (one try), from connect to the last byte of the
answer: httpx's own timeouts restart with every read, so a server that trickles its answer a byte
at a time would hold a request for as long as it liked; the deadline ends it as a timeout, a
transport failure retried like the others.
"""

from __future__ import annotations

import asyncio
import base64
import io
import os
import random
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import metadata
from typing import Any, ClassVar
from urllib.parse import urlsplit, urlunsplit

import httpx

from poutine_label.errors import ConfigError, EngineError
from poutine_label.plugins import Engine, EngineConfig, GenerationRequest, GenerationResult

RETRY_STATUS = {408, 409, 425, 429, 500, 502, 503, 504}


class _Transient(Exception):
    """A failure worth retrying on any endpoint."""


@dataclass(frozen=True)
class OpenAIOptions:
    endpoints: tuple[str, ...]
    concurrency: int = 8
    timeout_s: float = 600.0
    max_retries: int = 4
    backoff_s: float = 1.0
    api_key_env: str = "OPENAI_API_KEY"
    served_model: str | None = None
    structured: bool = True
    image_format: str = "jpeg"

    @classmethod
    def parse(cls, options: dict[str, Any]) -> OpenAIOptions:
        known = {
            "endpoint",
            "concurrency",
            "timeout_s",
            "max_retries",
            "backoff_s",
            "api_key_env",
            "served_model",
            "structured",
            "image_format",
        }
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(
                f"unknown openai engine option(s): {', '.join(unknown)}",
                hint=f"known: {', '.join(sorted(known))}",
            )
        raw = options.get("endpoint")
        items = raw if isinstance(raw, list | tuple) else str(raw or "").split(",")
        endpoints = tuple(e.strip().rstrip("/") for e in items if str(e).strip())
        if not endpoints:
            raise ConfigError(
                "the openai engine needs at least one endpoint", hint="--endpoint http://HOST:8000/v1"
            )
        for e in endpoints:
            if urlsplit(e).scheme not in ("http", "https"):
                raise ConfigError(
                    f"endpoint {redact(e)!r} is not an http(s) URL", hint="--endpoint http://HOST:8000/v1"
                )
        try:
            parsed = cls(
                endpoints=endpoints,
                concurrency=int(options.get("concurrency", 8)),
                timeout_s=float(options.get("timeout_s", 600.0)),
                max_retries=int(options.get("max_retries", 4)),
                backoff_s=float(options.get("backoff_s", 1.0)),
                api_key_env=str(options.get("api_key_env", "OPENAI_API_KEY")),
                served_model=options.get("served_model") or None,
                structured=str(options.get("structured", "true")).lower() in ("1", "true", "yes", "on"),
                image_format=str(options.get("image_format", "jpeg")).lower(),
            )
        except ValueError as exc:
            raise ConfigError(f"openai engine option: {exc}") from None
        if parsed.concurrency < 1 or parsed.max_retries < 0 or parsed.timeout_s <= 0:
            raise ConfigError(
                "openai engine: concurrency >= 1, max_retries >= 0 and timeout_s > 0 are required"
            )
        if parsed.image_format not in ("jpeg", "png"):
            raise ConfigError(f"image_format must be jpeg or png, got {parsed.image_format!r}")
        return parsed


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


def to_openai_messages(messages: list[dict[str, Any]], image_format: str = "jpeg") -> list[dict[str, Any]]:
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


class OpenAIEngine(Engine):
    """Chat completions over HTTP against one or more OpenAI-compatible endpoints."""

    description: ClassVar[str] = "OpenAI-compatible endpoints (vllm serve replicas): concurrency, retries"

    def __init__(self, config: EngineConfig) -> None:
        super().__init__(config)
        self.options = OpenAIOptions.parse(dict(config.options))
        self.served_model = self.options.served_model or config.model
        key = os.environ.get(self.options.api_key_env) if self.options.api_key_env else None
        self._headers = {"Authorization": f"Bearer {key}"} if key else {}
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="openai-engine", daemon=True)
        self._thread.start()
        self._clients: dict[str, httpx.AsyncClient] = {}
        self.stats = {"requests": 0, "retries": 0, "errors": 0}

    # ------------------------------------------------------------------ requests
    def _client(self, endpoint: str) -> httpx.AsyncClient:
        client = self._clients.get(endpoint)
        if client is None:
            limits = httpx.Limits(
                max_connections=self.options.concurrency, max_keepalive_connections=self.options.concurrency
            )
            # httpx's connect/read/write/pool timeouts are each at most the request's deadline (_post)
            client = httpx.AsyncClient(
                base_url=endpoint, headers=self._headers, timeout=self.options.timeout_s, limits=limits
            )
            self._clients[endpoint] = client
        return client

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

    async def _post(self, endpoint: str, body: dict[str, Any]) -> tuple[dict[str, Any], float]:
        """One try: the completion and its latency; the whole exchange within ``timeout_s``."""
        t0 = time.perf_counter()
        timeout_s = self.options.timeout_s
        try:
            async with asyncio.timeout(timeout_s):  # not reset by each byte, as httpx's are
                response = await self._client(endpoint).post("/chat/completions", json=body)
        except TimeoutError:
            raise _Transient(
                f"{redact(endpoint)}: Timeout: no complete answer within timeout_s={timeout_s:g} s"
            ) from None
        except (httpx.TransportError, httpx.TimeoutException) as exc:
            raise _Transient(f"{redact(endpoint)}: {type(exc).__name__}: {exc}") from None
        latency = time.perf_counter() - t0
        if response.status_code in RETRY_STATUS:
            raise _Transient(f"{redact(endpoint)}: HTTP {response.status_code}")
        if response.status_code >= 400:
            raise EngineError(f"{redact(endpoint)}: HTTP {response.status_code}: {response.text[:300]}")
        try:
            data = response.json()
            choice = data["choices"][0]
            _ = choice["message"]
        except (ValueError, KeyError, IndexError, TypeError):
            raise _Transient(
                f"{redact(endpoint)}: the response is not a chat completion: {response.text[:120]!r}"
            ) from None
        return data, latency

    def _result(self, request: GenerationRequest, data: dict[str, Any], latency: float) -> GenerationResult:
        choice = data["choices"][0]
        usage = data.get("usage") or {}
        return GenerationResult(
            request_id=request.request_id,
            text=choice["message"].get("content"),
            finish_reason=choice.get("finish_reason"),
            prompt_tokens=usage.get("prompt_tokens"),
            completion_tokens=usage.get("completion_tokens"),
            latency_s=latency,
        )

    async def _run_chunk(self, requests: Sequence[GenerationRequest]) -> list[GenerationResult]:
        queue: asyncio.Queue[tuple[int, int]] = asyncio.Queue()
        for i in range(len(requests)):
            queue.put_nowait((i, 0))
        results: dict[int, GenerationResult] = {}
        bodies = [self._body(r) for r in requests]
        remaining = [len(requests)]
        done = asyncio.Event()
        if not requests:
            return []

        def finish(index: int, result: GenerationResult) -> None:
            results[index] = result
            remaining[0] -= 1
            if remaining[0] == 0:
                done.set()

        async def worker(endpoint: str) -> None:
            failures = 0
            while not done.is_set():
                try:
                    index, tries = await asyncio.wait_for(queue.get(), timeout=0.2)
                except TimeoutError:
                    continue
                request = requests[index]
                try:
                    data, latency = await self._post(endpoint, bodies[index])
                    failures = 0
                    self.stats["requests"] += 1
                    finish(index, self._result(request, data, latency))
                except _Transient as exc:
                    failures += 1
                    if tries >= self.options.max_retries:
                        self.stats["errors"] += 1
                        finish(
                            index,
                            GenerationResult(
                                request.request_id, None, error=f"{exc} (after {tries + 1} tries)"
                            ),
                        )
                    else:
                        self.stats["retries"] += 1
                        queue.put_nowait((index, tries + 1))
                        delay = min(30.0, self.options.backoff_s * 2 ** (failures - 1))
                        await asyncio.sleep(delay * (0.5 + random.random() / 2))
                except EngineError as exc:
                    self.stats["errors"] += 1
                    finish(index, GenerationResult(request.request_id, None, error=str(exc)))

        workers = [
            asyncio.create_task(worker(endpoint))
            for endpoint in self.options.endpoints
            for _ in range(self.options.concurrency)
        ]
        try:
            await done.wait()
        finally:
            for w in workers:
                w.cancel()
            await asyncio.gather(*workers, return_exceptions=True)
        return [results[i] for i in range(len(requests))]

    def generate(self, requests: Sequence[GenerationRequest]) -> list[GenerationResult]:
        future = asyncio.run_coroutine_threadsafe(self._run_chunk(list(requests)), self._loop)
        try:
            return future.result()
        except KeyboardInterrupt:
            future.cancel()
            raise

    # ------------------------------------------------------------------ provenance
    def info(self) -> dict[str, Any]:
        return {
            "model": self.served_model,
            "endpoints": [redact(e) for e in self.options.endpoints],
            "concurrency_per_endpoint": self.options.concurrency,
            "versions": {"httpx": metadata.version("httpx")},
        }

    def close(self) -> None:
        async def _close() -> None:
            for client in self._clients.values():
                await client.aclose()

        if self._loop.is_running():
            asyncio.run_coroutine_threadsafe(_close(), self._loop).result(timeout=10)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=10)
