"""``poutine-label export sft|grpo``: trainer datasets (LLaMA-Factory, ms-swift, TRL, verl).

SIGTERM and SIGHUP stop an export as an exception would: its temporaries are removed, no file
is half-written, and the exit code is 128 + the signal (143, 129). What SIGKILL leaves, the next
export into the folder removes (:mod:`poutine_label.export.tmpfiles`).
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from types import FrameType
from typing import Annotated

import typer

from poutine_label.cli.options import parse_kv, size_option
from poutine_label.cli.output import emit_json, safe_text, stderr
from poutine_label.export import Conditioning, export_grpo, export_sft, resolve_dataset
from poutine_label.export.exporter import sft_summary_line
from poutine_label.export.reviewed import ReviewPolicy
from poutine_label.store import CaptionStore

app = typer.Typer(help="Export training data for a Poutine-style planner.", no_args_is_help=True)

STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name))


class Terminated(SystemExit):
    """Raised in the main thread by SIGTERM or SIGHUP; its code is 128 + the signal number."""

    def __init__(self, signum: int) -> None:
        super().__init__(128 + signum)
        self.signum = signum


def _raise_terminated(signum: int, frame: FrameType | None) -> None:
    raise Terminated(signum)


@contextmanager
def stopped_by_signals() -> Iterator[None]:
    """Turn SIGTERM and SIGHUP into :class:`Terminated` while an export writes, so the cleanup of
    its temporaries runs (by default these signals end the process at once, cleanup skipped)."""
    try:
        previous = {sig: signal.signal(sig, _raise_terminated) for sig in STOP_SIGNALS}
    except ValueError:  # not the main thread: signals cannot be caught here
        yield
        return
    try:
        yield
    except Terminated as exc:
        name = signal.Signals(exc.signum).name
        stderr().print(f"export stopped by {name}: no file half-written, its temporaries removed; re-run it")
        raise
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class SftFormat(StrEnum):
    swift = "swift"
    llamafactory = "llamafactory"
    trl = "trl"
    verl = "verl"


class GrpoFormat(StrEnum):
    trl = "trl"
    verl = "verl"
    swift = "swift"


Out = Annotated[Path, typer.Option("--out", help="export folder (images are written under it)")]
Dataset = Annotated[
    str | None, typer.Option("--dataset", "-d", help="reader name (default: the store's, if it has one)")
]
Root = Annotated[Path | None, typer.Option("--root", help="dataset folder (default: the store's run root)")]
Split = Annotated[list[str] | None, typer.Option("--split", help="split to walk (repeatable)")]
ReaderOpt = Annotated[list[str] | None, typer.Option("--reader-opt", help="reader option KEY=VALUE")]
Seed = Annotated[int, typer.Option("--seed", help="selection seed")]
NoHistory = Annotated[
    bool,
    typer.Option("--no-history", help="drop intent and past from the prompt (the paper's initial phase)"),
]
NoIntent = Annotated[
    bool, typer.Option("--no-intent", help="drop only the intent (the paper drops it at inference)")
]
MaxSize = Annotated[str, typer.Option("--max-size", help="largest image, WIDTHxHEIGHT (aspect kept)")]
Tokenizer = Annotated[
    str | None,
    typer.Option(
        "--tokenizer",
        help="count text tokens with this local tokenizer or model folder (default: a UTF-8 byte upper bound)",
    ),
]


@app.command("sft")
def sft(
    out: Out,
    store: Annotated[
        Path | None,
        typer.Option("--store", help="caption store (without one, every sample is trajectory-only)"),
    ] = None,
    dataset: Dataset = None,
    root: Root = None,
    format: Annotated[SftFormat, typer.Option("--format", "-f", help="trainer format")] = SftFormat.swift,
    name: Annotated[str, typer.Option("--name", help="file name stem and dataset name")] = "sft",
    split: Split = None,
    fraction: Annotated[
        float | None,
        typer.Option(
            "--fraction",
            help="share of each scenario's native-rate frames to select "
            "(default: the dataset's, the paper's 0.2 for wod-e2e and 0.1 for covla; 1 for frames-jsonl)",
        ),
    ] = None,
    caption_share: Annotated[
        float | None,
        typer.Option(
            "--caption-share",
            help="share of the selected frames given their caption (default: the paper's 0.5; "
            "1 in a scenario whose every frame is captioned, as a frames-jsonl dataset captioned whole)",
        ),
    ] = None,
    seed: Seed = 0,
    no_history: NoHistory = False,
    no_intent: NoIntent = False,
    drop_flagged: Annotated[
        bool, typer.Option("--drop-flagged", help="do not use captions the audit flagged")
    ] = False,
    drop_rejected: Annotated[
        bool,
        typer.Option(
            "--drop-rejected", help="do not use captions a reviewer judged wrong (`poutine-label review`)"
        ),
    ] = False,
    use_corrections: Annotated[
        bool,
        typer.Option(
            "--use-corrections", help="train on the reviewers' corrected answers where they gave one"
        ),
    ] = False,
    reader_opt: ReaderOpt = None,
    max_size: MaxSize = "512x512",
    tokenizer: Tokenizer = None,
) -> None:
    """SFT samples: four-turn chain of thought for captioned frames, trajectory-only for the others.

    Walks every frame of the training scenarios at the dataset's native rate (WOD-E2E 10 Hz, CoVLA
    20 Hz), selects --fraction of each scenario's frames with a seed, and gives --caption-share of
    them their caption (the others: frames without one). Prints a JSON summary on stdout and one
    line per dataset on stderr, with the longest sample's token count for the trainer's limits.
    """
    caption_store = CaptionStore.open(store) if store is not None else None
    spec = resolve_dataset(caption_store, dataset, root, parse_kv(reader_opt, "--reader-opt") or None)
    with stopped_by_signals():
        summary = export_sft(
            out,
            spec,
            caption_store,
            format=format.value,
            name=name,
            splits=split,
            fraction=fraction,
            caption_share=caption_share,
            seed=seed,
            conditioning=Conditioning(intent=not (no_history or no_intent), past=not no_history),
            max_size=size_option(max_size, "--max-size"),
            drop_flagged=drop_flagged,
            tokenizer=tokenizer,
            reviews=ReviewPolicy(drop_rejected=drop_rejected, use_corrections=use_corrections),
        )
    emit_json(summary)
    stderr().print(safe_text(sft_summary_line(summary), multiline=True))
    _print_recipe(summary)
    _print_issues(summary)


@app.command("grpo")
def grpo(
    out: Out,
    dataset: Dataset = None,
    root: Root = None,
    store: Annotated[
        Path | None, typer.Option("--store", help="caption store, only to find the dataset and root")
    ] = None,
    format: Annotated[GrpoFormat, typer.Option("--format", "-f", help="trainer format")] = GrpoFormat.trl,
    name: Annotated[str, typer.Option("--name", help="file name stem")] = "grpo",
    split: Split = None,
    held_out: Annotated[
        int, typer.Option("--held-out", help="scenarios kept out of training (paper: 63 of 479)")
    ] = 0,
    seed: Seed = 0,
    no_history: NoHistory = False,
    no_intent: NoIntent = False,
    reader_opt: ReaderOpt = None,
    max_size: MaxSize = "512x512",
    tokenizer: Tokenizer = None,
) -> None:
    """GRPO prompts of the frames with rated trajectories, with the RFS reward inputs.

    Writes NAME-train (and NAME-heldout with --held-out) plus, for swift and verl, the reward
    file the trainer is pointed at. Prints a JSON summary.
    """
    caption_store = CaptionStore.open(store) if store is not None else None
    spec = resolve_dataset(caption_store, dataset, root, parse_kv(reader_opt, "--reader-opt") or None)
    with stopped_by_signals():
        summary = export_grpo(
            out,
            spec,
            format=format.value,
            name=name,
            splits=split,
            held_out=held_out,
            seed=seed,
            conditioning=Conditioning(intent=not (no_history or no_intent), past=not no_history),
            max_size=size_option(max_size, "--max-size"),
            tokenizer=tokenizer,
        )
    emit_json(summary)
    lengths = summary["lengths"]
    stderr().print(
        f"{sum(summary['samples'].values())} GRPO prompts; longest prompt {lengths['longest_prompt_tokens']} "
        f"tokens ({lengths['text_tokens']}): set the trainer's prompt length limit above it",
        markup=False,
        highlight=False,
    )
    _print_recipe(summary)
    _print_issues(summary)


def _print_recipe(summary: dict) -> None:
    """The recipe written beside the data and the limits it sets (never below the figures above)."""
    recipe = summary.get("recipe")
    if recipe:
        limits = [f"{k.removesuffix('_limit')} limit {v}" for k, v in recipe.items() if k.endswith("_limit")]
        stderr().print(
            safe_text(
                f"recipe {recipe['file']}: {', '.join(limits)} (see its first lines to install and run)"
            ),
            markup=False,
            highlight=False,
        )


def _print_issues(summary: dict) -> None:
    """The bad input an export skipped, on stderr (the summary keeps the first 20 too)."""
    err = stderr()
    for issue in summary["issues"]:
        err.print(safe_text(f"skipped bad input: {issue}"))
    if summary["reader_issues"] > len(summary["issues"]):
        err.print(f"... and {summary['reader_issues'] - len(summary['issues'])} more", markup=False)
