"""``poutine-label review``: a local web page to judge captions one at a time (Starlette on uvicorn).

The page shows a caption as the labeller saw it (the current front image with the expert future
projected on it, a bird's-eye plot of past and future, intent and speed: the audit report's
figures), the answer, its audit checks, and a form: right or wrong for every critical-object
class, the explanation, speed and command, corrections and a note. The keyboard drives it
(``static/review.js``); without JavaScript it is a plain form.

Safety, as the report: every string from the model or the dataset reaches the page through Jinja
with autoescaping (the templates mark nothing safe), and the Content-Security-Policy of the report
(:data:`poutine_label.audit.report.CSP`) is sent as a header and a meta tag, widened only to let
the page load its own script and post its own form. The server binds 127.0.0.1 unless told
otherwise, answers only requests whose ``Host`` is its own address (a DNS-rebinding page gets 403)
and refuses a POST whose ``Origin`` is not its own (or is missing: a cross-site form gets 403).

A verdict is written (one fsynced part, :func:`poutine_label.review.records.write_review`) before
the answer that moves the page on is sent: a killed server loses nothing it acknowledged. Writes
are serialised: a session's parts never race for a sequence number.
"""

from __future__ import annotations

import threading
import urllib.parse
from collections.abc import Awaitable, Callable, MutableMapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pydantic
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, PlainTextResponse, RedirectResponse, Response
from starlette.routing import Route

from poutine_label import __version__
from poutine_label.audit.images import ReportImages
from poutine_label.audit.queries import show_frame
from poutine_label.audit.report import CSP, frame_card, template_environment
from poutine_label.errors import ConfigError
from poutine_label.review.draw import Drawn
from poutine_label.review.records import (
    Review,
    caption_of,
    caption_review,
    corrected_answer,
    load_reviews,
    stored_answer,
    write_review,
)
from poutine_label.schemas import COMMAND_LABELS, CRITICAL_OBJECT_CLASSES, SPEED_LABELS
from poutine_label.store import CaptionStore
from poutine_label.store.tables import REVIEW_PARTS

HERE = Path(__file__).parent
REVIEW_CSP = (
    CSP.replace("form-action 'none'", "form-action 'self'") + "; script-src 'self'; frame-ancestors 'none'"
)
MAX_BODY_BYTES = 64 * 1024
SECURITY_HEADERS = {
    "Content-Security-Policy": REVIEW_CSP,
    "X-Content-Type-Options": "nosniff",
    # not no-referrer: under it Chromium posts forms with "Origin: null", which the guard refuses
    "Referrer-Policy": "same-origin",
    "Cache-Control": "no-store",
}
Scope = MutableMapping[str, Any]
ASGIApp = Callable[[Scope, Callable[[], Awaitable[Any]], Callable[[Any], Awaitable[None]]], Awaitable[None]]


@dataclass
class Session:
    """One reviewer's session: the store, the drawn captions and where verdicts go."""

    store: CaptionStore
    drawn: list[Drawn]
    reviewer: str
    session_id: str
    images: ReportImages
    write_lock: threading.Lock = field(default_factory=threading.Lock)

    def latest(self) -> dict[str, Review]:
        """This reviewer's latest verdict per caption id."""
        return {r.caption_id: r for r in load_reviews(self.store) if r.reviewer == self.reviewer}


class OriginGuard:
    """Refuse (403) a request whose Host is not the server's, or a POST from another origin."""

    def __init__(self, app: ASGIApp, hosts: set[str]) -> None:
        self.app = app
        self.hosts = hosts
        self.origins = {f"http://{h}" for h in hosts}

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] == "http":
            headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
            problem = None
            if headers.get("host") not in self.hosts:
                problem = "this server answers only requests to its own address"
            elif scope["method"] not in ("GET", "HEAD") and headers.get("origin") not in self.origins:
                problem = "a form may only be posted from this server's own page"
            if problem is not None:
                await PlainTextResponse(problem, status_code=403, headers=SECURITY_HEADERS)(
                    scope, receive, send
                )
                return
        await self.app(scope, receive, send)


WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def allowed_hosts(host: str, port: int) -> set[str]:
    """The ``Host`` headers a browser sends to ``host:port`` (both loopback names for loopback)."""
    if host in WILDCARD_HOSTS:
        raise ConfigError(
            f"--host {host!r} binds every address, so no Host header can be checked",
            hint="name the address reviewers open (this machine's name or IP), or keep 127.0.0.1",
        )
    names = {"127.0.0.1", "localhost"} if host in ("127.0.0.1", "localhost") else {host}
    return {f"[{n}]:{port}" if ":" in n else f"{n}:{port}" for n in names}


def _page(html: str, status: int = 200) -> HTMLResponse:
    return HTMLResponse(html, status_code=status, headers=SECURITY_HEADERS)


def _caption_record(session: Session, caption_id: str) -> dict[str, Any]:
    """The caption as ``inspect show`` reads it (inputs, answer, checks, flags)."""
    frame = show_frame(session.store, caption_id)
    return next(c for c in frame["captions"] if c["caption_id"] == caption_id)


def render_item(session: Session, index: int, error: str | None = None) -> str:
    drawn = session.drawn[index]
    caption = _caption_record(session, drawn.caption_id)
    latest = session.latest()
    previous = latest.get(drawn.caption_id)
    answer = stored_answer(caption_of(session.store, drawn.caption_id)["answer_json"])
    return (
        template_environment(HERE / "templates")
        .get_template("review.html.jinja")
        .render(
            csp=REVIEW_CSP,
            version=__version__,
            card=frame_card(caption, session.images),
            caption=caption,
            answer=answer,
            previous=previous,
            index=index,
            total=len(session.drawn),
            done=len(set(latest) & {d.caption_id for d in session.drawn}),
            stratum=drawn.stratum,
            reviewer=session.reviewer,
            classes=CRITICAL_OBJECT_CLASSES,
            speeds=SPEED_LABELS,
            commands=COMMAND_LABELS,
            error=error,
        )
    )


def parse_form(body: bytes) -> dict[str, str]:
    """An urlencoded form, each field once, as text; a ValueError for anything else."""
    if len(body) > MAX_BODY_BYTES:
        raise ValueError(f"the form is larger than {MAX_BODY_BYTES} bytes")
    pairs = urllib.parse.parse_qsl(body.decode("utf-8"), keep_blank_values=True, strict_parsing=False)
    form: dict[str, str] = {}
    for key, value in pairs:
        if key in form:
            raise ValueError(f"the form field {key!r} is given twice")
        form[key] = value
    return form


def review_from_form(session: Session, drawn: Drawn, form: dict[str, str]) -> Review:
    """The verdict a submitted form states, strictly checked (a ValueError names what is wrong)."""
    known = {f"v-{p}" for p in REVIEW_PARTS} | {"fix-explanation", "fix-speed", "fix-command", "note"}
    unknown = sorted(set(form) - known)
    if unknown:
        raise ValueError(f"unknown form field {unknown[0][:40]!r}")
    verdicts = {p: form[f"v-{p}"] for p in REVIEW_PARTS if form.get(f"v-{p}")}
    caption = caption_of(session.store, drawn.caption_id)
    corrected = corrected_answer(
        stored_answer(caption["answer_json"]),
        verdicts,
        explanation=form.get("fix-explanation", "").strip() or None,
        speed=form.get("fix-speed") or None,
        command=form.get("fix-command") or None,
    )
    return caption_review(
        caption,
        reviewer=session.reviewer,
        session_id=session.session_id,
        verdicts=verdicts,
        corrected=corrected,
        note=form.get("note", "").strip() or None,
        stratum=drawn.stratum,
    )


def _error_text(exc: Exception) -> str:
    if isinstance(exc, pydantic.ValidationError):
        first = exc.errors()[0]
        return f"{'.'.join(map(str, first['loc']))}: {first['msg']}"
    return str(exc)


def build_app(session: Session, *, host: str = "127.0.0.1", port: int = 8765) -> ASGIApp:
    """The review app for ``session``, guarded to answer only at ``host:port``."""

    def _index(request: Request) -> int | None:
        try:
            index = int(request.path_params["index"])
        except ValueError:
            return None
        return index if 0 <= index < len(session.drawn) else None

    async def home(request: Request) -> Response:
        if not session.drawn:
            return _page("<!DOCTYPE html><title>review</title><p>No captions to review.</p>")
        latest = await run_in_threadpool(session.latest)
        first = next((i for i, d in enumerate(session.drawn) if d.caption_id not in latest), 0)
        return RedirectResponse(f"/item/{first}", status_code=303, headers=SECURITY_HEADERS)

    async def item(request: Request) -> Response:
        index = _index(request)
        if index is None:
            return _page("<!DOCTYPE html><title>review</title><p>No such caption.</p>", 404)
        if request.method == "GET":
            return _page(await run_in_threadpool(render_item, session, index))
        try:
            form = parse_form(await request.body())
            review = await run_in_threadpool(review_from_form, session, session.drawn[index], form)
        except (ValueError, UnicodeDecodeError) as exc:
            html = await run_in_threadpool(render_item, session, index, _error_text(exc))
            return _page(html, 400)

        def write() -> None:
            with session.write_lock:
                write_review(session.store, review)

        await run_in_threadpool(write)  # stored (fsynced) before the page moves on
        target = f"/item/{index + 1}" if index + 1 < len(session.drawn) else "/done"
        return RedirectResponse(target, status_code=303, headers=SECURITY_HEADERS)

    async def done(request: Request) -> Response:
        latest = await run_in_threadpool(session.latest)
        count = len(set(latest) & {d.caption_id for d in session.drawn})
        html = (
            template_environment(HERE / "templates")
            .get_template("done.html.jinja")
            .render(csp=REVIEW_CSP, count=count, total=len(session.drawn), reviewer=session.reviewer)
        )
        return _page(html)

    async def script(request: Request) -> Response:
        return FileResponse(
            HERE / "static" / "review.js", media_type="text/javascript", headers=SECURITY_HEADERS
        )

    app = Starlette(
        routes=[
            Route("/", home),
            Route("/item/{index}", item, methods=["GET", "POST"]),
            Route("/done", done),
            Route("/static/review.js", script),
        ]
    )
    return OriginGuard(app, allowed_hosts(host, port))


def serve(session: Session, host: str, port: int) -> None:
    """Run the review page until interrupted (uvicorn, one process)."""
    import uvicorn

    uvicorn.run(build_app(session, host=host, port=port), host=host, port=port, log_level="warning")
