"""``poutine-label store``: maintenance of a caption store (init, compact, check and repair)."""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer

from poutine_label.cli.output import emit_json
from poutine_label.errors import StoreError
from poutine_label.store import CaptionStore
from poutine_label.store.maintenance import check, compact, problems_line, repair
from poutine_label.store.meta import FormatFileError

app = typer.Typer(help="Maintain a caption store.", no_args_is_help=True)

StoreOpt = Annotated[Path, typer.Option("--store", help="caption store folder")]
WaitOpt = Annotated[
    bool,
    typer.Option("--wait", help="wait for the runs writing into the store to finish instead of refusing"),
]


@app.command("init")
def init_command(
    store: StoreOpt,
    adopt: Annotated[
        bool,
        typer.Option(
            "--adopt",
            help="restore poutine-store.json of a store whose format file was deleted or is broken "
            "(the broken one is quarantined; refused if the folder holds any file a store does not)",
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
    wait: WaitOpt = False,
) -> None:
    """Merge small parts into large ones without changing the content.

    Refused (exit 3, naming the run) while a run writes into the store, unless --wait.
    """
    opened = CaptionStore.open(store)
    emit_json(asdict(compact(opened.root, target_rows=target_rows, wait_s=math.inf if wait else 0.0)))


@app.command("check")
def check_command(
    store: StoreOpt,
    fix: Annotated[
        bool,
        typer.Option(
            "--repair",
            help="finish or roll back compactions; quarantine bad, foreign and linked parts, broken run "
            "records and stale temporaries; rebuild a broken poutine-store.json (refused while a run writes)",
        ),
    ] = False,
    wait: WaitOpt = False,
    deep: Annotated[
        bool, typer.Option("--deep", help="also read every data page, not only footers (reads everything)")
    ] = False,
) -> None:
    """Validate every part (footer and schema) and run record; exit 3 if anything is bad.

    Prints the report as JSON; with --repair, what was repaired and the check after it.
    """
    rebuilt = None
    try:
        opened = CaptionStore.open(store)
    except FormatFileError:
        if not fix:
            raise
        opened = CaptionStore.create(store, adopt=True)  # quarantines the broken format file
        rebuilt = str(opened.root / "poutine-store.json")
    if fix:
        repaired = repair(opened.root, deep=deep, wait_s=math.inf if wait else 0.0)
        repaired["rebuilt_format_file"] = rebuilt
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
