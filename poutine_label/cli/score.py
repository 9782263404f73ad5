"""``poutine-label score PREDICTIONS --root DIR``: RFS and ADE of a planner on the rated frames."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from poutine_label.cli.options import parse_kv
from poutine_label.cli.output import OutputFormat, emit_json, safe_text, stderr, stdout, table
from poutine_label.export.scoring import rated_dataset, rated_frames, read_predictions, score_predictions
from poutine_label.export.source import DatasetSpec


def score_command(
    predictions: Annotated[
        Path,
        typer.Argument(
            help="JSONL: one {key | frame_name | scenario_id+frame_index, trajectory | text} per line"
        ),
    ],
    root: Annotated[Path, typer.Option("--root", help="dataset folder (e.g. the WOD-E2E release)")],
    dataset: Annotated[
        str | None,
        typer.Option(
            "--dataset",
            "-d",
            help="reader name (default: the only installed reader whose frames carry rated trajectories)",
        ),
    ] = None,
    split: Annotated[
        list[str] | None, typer.Option("--split", help="split to read (repeatable; default all)")
    ] = None,
    reader_opt: Annotated[
        list[str] | None, typer.Option("--reader-opt", help="reader option KEY=VALUE")
    ] = None,
    format: Annotated[OutputFormat, typer.Option("--format", help="table or json")] = OutputFormat.table,
) -> None:
    """RFS (official algorithm) and ADE@3s/5s against the top-rated trajectory, per category and overall.

    "trajectory" is 20 x [x, y] at 4 Hz or 5 x [x, y] at 1 Hz; "text" is a model's raw answer
    ("Future trajectory: [x_1, y_1], ..."), parsed strictly. 1 Hz points are spline-upsampled.
    """
    spec = DatasetSpec(rated_dataset(dataset), root, extra=parse_kv(reader_opt, "--reader-opt"))
    report = score_predictions(rated_frames(spec, split), read_predictions(predictions))
    data = report.to_json()
    problems = {k: v for k, v in data["problems"].items() if v}
    for kind, items in problems.items():
        count = data[kind]
        stderr().print(safe_text(f"{count} {kind}: {', '.join(items[:5])}{' ...' if count > 5 else ''}"))
    if format == OutputFormat.json:
        emit_json(data)
        return
    rows = [
        (name, c["frames"], c["rfs"], c["ade_3s"], c["ade_5s"])
        for name, c in data.get("per_category", {}).items()
    ]
    if "overall" in data:
        o = data["overall"]
        rows.append(
            (
                "overall (mean of categories)",
                data["scored"],
                o["rfs"],
                o["ade_3s_category_mean"],
                o["ade_5s_category_mean"],
            )
        )
        rows.append(
            ("all frames (frame mean)", data["scored"], o["rfs_frame_mean"], o["ade_3s"], o["ade_5s"])
        )
    stdout().print(table("RFS and ADE (m)", ["category", "frames", "RFS", "ADE@3s", "ADE@5s"], rows))
