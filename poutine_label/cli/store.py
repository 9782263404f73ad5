"""``poutine-label store``: maintenance of a caption store (init, compact, check and repair)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer

from poutine_label.cli.output import emit_json
from poutine_label.errors import StoreError
from poutine_label.store import CaptionStore
from poutine_label.store.maintenance import check, compact, problems_line, repair

app = typer.Typer(help="Maintain a caption store.", no_args_is_help=True)

StoreOpt = Annotated[Path, typer.Option("--store", help="caption store folder")]


@app.command("init")
def init_command(
    store: StoreOpt,
    adopt: Annotated[
        bool,
        typer.Option(
            "--adopt",
            help="restore poutine-store.json of a store whose format file was deleted "
            "(refused if the folder holds any file a store does not)",
        ),
    ] = False,
) -> None:
    """Create an empty store in a new or empty folder, or adopt a store that lost its format file."""
    created = CaptionStore.create(store, adopt=adopt)
    report = check(created.root)
    emit_json({"store": str(created.root), "format_version": created.meta["format_version"], "check": report})
    if not report["ok"]:
        raise _not_ok(created.root, report)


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
    fix: Annotated[
        bool,
        typer.Option(
            "--repair",
            help="quarantine bad parts and run records, finish compactions, delete stale temporaries "
            "(run when no job writes)",
        ),
    ] = False,
    deep: Annotated[
        bool, typer.Option("--deep", help="also read every data page, not only footers (reads everything)")
    ] = False,
) -> None:
    """Validate every part (footer and schema) and run record; exit 3 if anything is bad.

    Prints the report as JSON; with --repair, what was repaired and the check after it.
    """
    opened = CaptionStore.open(store)
    if fix:
        repaired = repair(opened.root, deep=deep)
        report = check(opened.root, deep=deep)
        emit_json({**report, "repaired": repaired})
    else:
        report = check(opened.root, deep=deep)
        emit_json(report)
    if not report["ok"]:
        raise _not_ok(opened.root, report, repaired=fix, deep=deep)


def _not_ok(root: Path, report: dict, *, repaired: bool = False, deep: bool = False) -> StoreError:
    if repaired:
        hint = "what is left needs a look by hand (see the JSON report)"
    else:
        flags = "--deep --repair" if deep else "--repair"
        hint = f"run `poutine-label store check {flags} --store {root}` when no job is writing"
    return StoreError(f"{root}: {problems_line(report)}", hint=hint)
