"""``poutine-label review``: the local review page (wiring only: :mod:`poutine_label.review.server`)."""

from __future__ import annotations

import getpass
import re
from pathlib import Path
from typing import Annotated

import typer

from poutine_label.audit.rules import RULES
from poutine_label.cli.output import safe_text, stderr
from poutine_label.errors import ConfigError, MissingExtraError
from poutine_label.review.draw import draw_captions
from poutine_label.review.records import REVIEWER_PATTERN, new_session_id
from poutine_label.store import CaptionStore


def _reviewer(name: str | None) -> str:
    if name is None:
        try:
            name = getpass.getuser()
        except (KeyError, OSError):
            name = ""
    if not re.match(REVIEWER_PATTERN, name):
        raise ConfigError(
            f"reviewer name {name[:64]!r} is not 1-64 letters, digits or _ . @ -", hint="pass --reviewer NAME"
        )
    return name


def review_command(
    store: Annotated[Path, typer.Option("--store", help="caption store folder")],
    port: Annotated[int, typer.Option("--port", min=1, max=65535, help="port to listen on")] = 8765,
    host: Annotated[
        str, typer.Option("--host", help="address to bind (default: this machine only)")
    ] = "127.0.0.1",
    sample: Annotated[
        int | None, typer.Option("--sample", min=1, help="review N captions (default: every current caption)")
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="seed of the draw (same seed, same captions)")] = 0,
    flags: Annotated[
        str | None, typer.Option("--flags", help=f"only captions flagged by this rule ({', '.join(RULES)})")
    ] = None,
    reviewer: Annotated[
        str | None, typer.Option("--reviewer", help="your name in the verdicts (default: the login name)")
    ] = None,
    root: Annotated[
        Path | None, typer.Option("--root", help="dataset folder, if it moved since the run")
    ] = None,
    dataset: Annotated[str | None, typer.Option("--dataset", help="reader name, if not the run's")] = None,
) -> None:
    """Review captions in the browser: mark each part right or wrong, correct it, add a note.

    Draws a seeded sample stratified by dataset, category and audit flags (two reviewers with the
    same --sample and --seed get the same captions); every verdict is stored in the store's reviews
    before the page moves on. `inspect quality` measures them; `export sft --drop-rejected` and
    `--use-corrections` apply them.
    """
    try:
        from poutine_label.review.server import Session, serve
    except ImportError as exc:
        raise MissingExtraError(exc.name or "starlette", "review") from None
    from poutine_label.audit.images import ReportImages

    opened = CaptionStore.open(store)
    name = _reviewer(reviewer)
    drawn = draw_captions(opened, sample, seed=seed, rule=flags)
    session = Session(opened, drawn, name, new_session_id(), ReportImages(opened, root, dataset))
    err = stderr()
    err.print(
        safe_text(
            f"{len(drawn)} caption(s) to review as {name}; verdicts go to {opened.root}/reviews/{session.session_id}"
        )
    )
    shown = f"[{host}]" if ":" in host else host
    err.print(safe_text(f"open http://{shown}:{port}/ (Ctrl+C stops; every saved verdict is already stored)"))
    serve(session, host, port)
