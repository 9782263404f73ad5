"""``poutine-label store``: maintenance of a caption store (compact, check)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer

from poutine_label.cli.output import emit_json
from poutine_label.store import CaptionStore
from poutine_label.store.locks import mark_crashed
from poutine_label.store.maintenance import check, compact

app = typer.Typer(help="Maintain a caption store.", no_args_is_help=True)

StoreOpt = Annotated[Path, typer.Option("--store", help="caption store folder")]


@app.command("compact")
def compact_command(
    store: StoreOpt,
    target_rows: Annotated[int, typer.Option("--target-rows", min=1, help="rows per merged part")] = 200_000,
) -> None:
    """Merge small parts into large ones without changing the content (run when no job writes)."""
    opened = CaptionStore.open(store)
    emit_json(asdict(compact(opened.root, target_rows=target_rows)))


@app.command("check")
def check_command(
    store: StoreOpt,
    repair: Annotated[
        bool, typer.Option("--repair", help="mark the dead runs (records still running) crashed")
    ] = False,
) -> None:
    """Read every part's footer; list unreadable parts, leftover temporaries and dead runs (exit 3 if unreadable)."""
    opened = CaptionStore.open(store)
    report = check(opened.root)
    if repair:
        report["marked_crashed"] = mark_crashed(opened.root, report["dead_runs"])
    emit_json(report)
    if not report["ok"]:
        raise typer.Exit(3)
