"""``poutine-label demo``: a small synthetic dataset and a tiny random-weight model, ready to run."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated

import typer

from poutine_label.cli.output import stderr, stdout


def demo_command(
    directory: Annotated[Path, typer.Argument(help="folder to write the demo into")],
) -> None:
    """Write demo data and a tiny RANDOMLY INITIALISED Qwen2.5-VL, then print the commands to run."""
    from poutine_label.synthetic.demo import write_demo

    demo = write_demo(directory)
    err = stderr()
    err.print(f"demo written to {directory}", markup=False)
    err.print(
        "note: the model has random weights; its captions are schema-valid but meaningless.", markup=False
    )
    q = shlex.quote
    store = q(str(demo.store))
    frames = q(str(demo.frames_jsonl))
    lines = [
        f"poutine-label run --dataset frames-jsonl --root {frames} --store {store} --model {q(str(demo.model))}",
        f"poutine-label inspect summary --store {store}",
        # named: after the runs of the other datasets the store holds several, and export asks which
        f"poutine-label export sft --store {store} --dataset frames-jsonl --root {frames} --out {q(str(demo.export))}",
    ]
    for name, root in demo.datasets.items():
        lines.insert(
            1,
            f"poutine-label run --dataset {q(name)} --root {q(str(root))} --store {store} --model {q(str(demo.model))}",
        )
    out = stdout()
    for line in lines:
        out.print(line, markup=False, highlight=False, soft_wrap=True)
