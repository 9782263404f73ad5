"""Loopback HTTP helpers for the openai engine's tests: a real server, a fault-injecting proxy and a
scripted server that answers each request with a response of the test's choosing (hostile ones too)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def transformers_serve(model_dir: Path, timeout_s: float = 120.0) -> Iterator[str]:
    """``transformers serve MODEL`` on loopback; yields the base URL (``.../v1``)."""
    port = free_port()
    exe = Path(sys.executable).with_name("transformers")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
    log = open(model_dir.parent / f"serve-{port}.log", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [str(exe), "serve", str(model_dir), "--host", "127.0.0.1", "--port", str(port), "--device", "cpu"],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(
                    f"transformers serve exited: {(model_dir.parent / f'serve-{port}.log').read_text()[-2000:]}"
                )
            try:
                if httpx.get(f"http://127.0.0.1:{port}/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.3)
        else:
            raise RuntimeError("transformers serve did not come up")
        yield f"http://127.0.0.1:{port}/v1"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


class LoopbackServer:
    """An asyncio server on 127.0.0.1, on an event loop in a thread of its own: a subclass answers
    each connection in ``_handle`` and calls ``_start`` once its state is set."""

    port: int

    def _start(self) -> None:
        self.port = free_port()
        self._loop = asyncio.new_event_loop()
        ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, args=(ready,), daemon=True)
        self._thread.start()
        ready.wait(10)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def _serve(self, ready: threading.Event) -> None:
        asyncio.set_event_loop(self._loop)
        self._server = self._loop.run_until_complete(
            asyncio.start_server(self._handle, "127.0.0.1", self.port)
        )
        ready.set()
        self._loop.run_forever()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        raise NotImplementedError

    def close(self) -> None:
        async def shutdown() -> None:  # end the handlers still at work (a trickle the client left)
            self._server.close()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        asyncio.run_coroutine_threadsafe(shutdown(), self._loop).result(timeout=5)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)


@dataclass
class FaultyProxy(LoopbackServer):
    """An HTTP/1.1 proxy that injects faults before forwarding to ``upstream``.

    ``faults`` is consumed one per request: ``"drop"`` closes the connection without answering,
    ``"500"`` answers HTTP 500, ``"garbage"`` answers 200 with a body that is not a completion,
    ``"400"`` answers HTTP 400, ``"trickle"`` sends the headers of a valid completion at once and
    then its body one byte every ``trickle_s`` (a slow server that never stays silent for long),
    ``"hold"`` forwards the request only once :meth:`release` is called (a slow answer, without a
    clock); when it is empty, requests are forwarded (``"pass"``). ``by_marker`` picks the fault
    of a particular request instead: a request whose body contains the key gets its value.
    """

    upstream: str | None
    faults: list[str] = field(default_factory=list)
    always: str | None = None
    by_marker: dict[str, str] = field(default_factory=dict)
    requests: int = 0
    in_flight: int = 0
    max_in_flight: int = 0
    auth_headers: list[str] = field(default_factory=list)
    trickle_s: float = 0.2
    trickled: int = 0  # trickled answers sent to the end
    held: int = 0  # held requests waiting for release()
    port: int = 0

    def __post_init__(self) -> None:
        self._released = asyncio.Event()  # bound to the server's loop when first awaited there
        self._start()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                lines = head.decode("latin-1").split("\r\n")
                method, path, _ = lines[0].split(" ", 2)
                headers = {
                    k.strip().lower(): v.strip()
                    for k, v in (ln.split(":", 1) for ln in lines[1:] if ":" in ln)
                }
                body = await reader.readexactly(int(headers.get("content-length", "0")))
                self.requests += 1
                self.auth_headers.append(headers.get("authorization", ""))
                marked = [f for marker, f in self.by_marker.items() if marker.encode() in body]
                fault = (
                    marked[0] if marked else self.faults.pop(0) if self.faults else (self.always or "pass")
                )
                if fault == "drop":
                    writer.close()
                    return
                if fault == "trickle":
                    await self._trickle(writer)
                    return
                self.in_flight += 1
                self.max_in_flight = max(self.max_in_flight, self.in_flight)
                try:
                    if fault == "hold":
                        self.held += 1
                        await self._released.wait()
                        self.held -= 1
                        fault = "pass"
                    if fault == "pass":
                        async with httpx.AsyncClient(timeout=600) as client:
                            up = await client.request(
                                method,
                                self.upstream + path[len("/v1") :] if self.upstream else "",
                                content=body,
                                headers={"content-type": "application/json"},
                            )
                        status, payload = up.status_code, up.content
                    elif fault == "garbage":
                        status, payload = 200, b"<html>upstream says hi</html>"
                    else:
                        await asyncio.sleep(0.05)
                        status, payload = int(fault), b'{"error": "injected"}'
                finally:
                    self.in_flight -= 1
                writer.write(
                    f"HTTP/1.1 {status} X\r\ncontent-type: application/json\r\ncontent-length: {len(payload)}\r\n\r\n".encode()
                    + payload
                )
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            with contextlib.suppress(Exception):
                writer.close()

    async def _trickle(self, writer: asyncio.StreamWriter) -> None:
        """A valid chat completion, its body one byte at a time until it is sent or the client leaves."""
        payload = json.dumps(
            {
                "choices": [{"message": {"role": "assistant", "content": "slow"}, "finish_reason": "stop"}],
                "usage": {"prompt_tokens": 1, "completion_tokens": 1},
            }
        ).encode()
        writer.write(
            f"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: {len(payload)}\r\n\r\n".encode()
        )
        for i in range(len(payload)):
            if writer.is_closing():
                return
            writer.write(payload[i : i + 1])
            await writer.drain()
            await asyncio.sleep(self.trickle_s)
        self.trickled += 1

    def release(self) -> None:
        """Forward the held requests, and every later one that is to be held."""
        self._loop.call_soon_threadsafe(self._released.set)


@dataclass
class Reply:
    """One scripted HTTP response. ``chunked``: sent in chunks without a length, as a streaming
    server would; ``declared_length``: the content-length header said (the body sent is ``body``,
    then the connection is closed); ``encoding``: a content-encoding header (the body as given)."""

    body: bytes
    status: int = 200
    content_type: str | None = "application/json"
    chunked: bool = False
    declared_length: int | None = None
    encoding: str | None = None


class ScriptedServer(LoopbackServer):
    """An HTTP/1.1 server on loopback whose ``script(n, request_body)`` gives the ``n``-th reply."""

    def __init__(self, script: Callable[[int, bytes], Reply]) -> None:
        self.script = script
        self.requests = 0
        self.bytes_sent = 0
        self._start()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                headers = {
                    k.strip().lower(): v.strip()
                    for k, v in (
                        ln.split(":", 1) for ln in head.decode("latin-1").split("\r\n")[1:] if ":" in ln
                    )
                }
                body = await reader.readexactly(int(headers.get("content-length", "0")))
                n = self.requests
                self.requests += 1
                reply = self.script(n, body)
                if not await self._send(writer, reply):
                    return
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            with contextlib.suppress(Exception):
                writer.close()

    async def _send(self, writer: asyncio.StreamWriter, reply: Reply) -> bool:
        """Send ``reply``; False when the connection is to be closed after it."""
        head = [f"HTTP/1.1 {reply.status} X"]
        if reply.content_type is not None:
            head.append(f"content-type: {reply.content_type}")
        if reply.encoding is not None:
            head.append(f"content-encoding: {reply.encoding}")
        if reply.chunked:
            head.append("transfer-encoding: chunked")
        else:
            head.append(f"content-length: {reply.declared_length or len(reply.body)}")
        writer.write(("\r\n".join(head) + "\r\n\r\n").encode())
        step = 64 * 1024
        for i in range(0, len(reply.body), step):
            piece = reply.body[i : i + step]
            writer.write(f"{len(piece):x}\r\n".encode() + piece + b"\r\n" if reply.chunked else piece)
            await writer.drain()  # a client that stopped reading ends this with ConnectionError
            self.bytes_sent += len(piece)
        if reply.chunked:
            writer.write(b"0\r\n\r\n")
        await writer.drain()
        return reply.declared_length is None
