"""``poutine-label engines``: list inference engine plugins."""

from __future__ import annotations

from typing import Annotated

import typer

from poutine_label.cli.output import OutputFormat, emit_plugins
from poutine_label.plugins import ENGINES_GROUP

app = typer.Typer(help="Inference engine plugins.", no_args_is_help=True)


@app.command("list")
def list_engines(
    fmt: Annotated[OutputFormat, typer.Option("--format", help="table or json")] = OutputFormat.table,
    options: Annotated[
        bool,
        typer.Option("--options", help="also every engine option (--engine-opt): type, default, meaning"),
    ] = False,
) -> None:
    """List the engines and the distribution each comes from (with --options, their options)."""
    columns = ["name", "distribution", "version", "description"]
    emit_plugins(ENGINES_GROUP, "engines", columns, fmt, "description", options=options)
