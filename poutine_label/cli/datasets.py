"""``poutine-label datasets``: list reader plugins, dump a dataset's frames as JSON lines."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from poutine_label.cli.options import MAX_IMAGE_PIXELS_HELP
from poutine_label.cli.options import reader_options as build_reader_options
from poutine_label.cli.output import OutputFormat, emit_json_line, emit_plugins, safe_text, stderr
from poutine_label.datasets import dump_frames
from poutine_label.errors import DatasetError
from poutine_label.images import DEFAULT_MAX_IMAGE_PIXELS
from poutine_label.plugins import READERS_GROUP, open_reader

app = typer.Typer(help="Dataset reader plugins: list them, dump a dataset's frames.", no_args_is_help=True)


@app.command("list")
def list_datasets(
    fmt: Annotated[OutputFormat, typer.Option("--format", help="table or json")] = OutputFormat.table,
    options: Annotated[
        bool,
        typer.Option("--options", help="also every reader option (--reader-opt): type, default, meaning"),
    ] = False,
) -> None:
    """List the dataset readers and the distribution each comes from (with --options, their options)."""
    columns = ["name", "dataset_id", "distribution", "version", "description"]
    emit_plugins(READERS_GROUP, "dataset readers", columns, fmt, "dataset_id", "description", options=options)


@app.command("dump")
def dump(
    name: Annotated[str, typer.Argument(help="reader name, e.g. wod-e2e, covla, frames-jsonl")],
    root: Annotated[Path, typer.Option("--root", help="dataset folder as downloaded")],
    split: Annotated[str | None, typer.Option("--split", help="only this split")] = None,
    limit: Annotated[int | None, typer.Option("--limit", min=0, help="at most N frames")] = None,
    images: Annotated[
        Path | None, typer.Option("--images", help="write every view, decoded at native size, as PNG here")
    ] = None,
    stride_s: Annotated[float, typer.Option("--stride-s", help="annotation frame spacing in seconds")] = 1.0,
    max_image_pixels: Annotated[str, typer.Option("--max-image-pixels", help=MAX_IMAGE_PIXELS_HELP)] = str(
        DEFAULT_MAX_IMAGE_PIXELS
    ),
    reader_opt: Annotated[
        list[str] | None, typer.Option("--reader-opt", help="reader option KEY=VALUE")
    ] = None,
    strict: Annotated[bool, typer.Option("--strict", help="stop at the first bad input")] = False,
) -> None:
    """Print one JSON object per annotation frame on stdout (bad input is reported on stderr)."""
    reader = open_reader(name, root, build_reader_options(stride_s, reader_opt, max_image_pixels))
    err = stderr()
    issues = 0
    for item in dump_frames(reader, split=split, limit=limit, images_dir=images):
        if isinstance(item, dict):
            emit_json_line(item)
            continue
        issues += 1
        if strict:
            raise DatasetError(item.file, item.record, item.reason, hint="drop --strict to skip bad input")
        err.print(safe_text(f"skipped: {item}"))
    sys.stdout.flush()
    if issues:
        err.print(f"{issues} bad input record(s) skipped")
