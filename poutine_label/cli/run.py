"""``poutine-label run``: caption a dataset with an engine into a store.

The options are declared once, in ``pipeline/options.py`` (:class:`RunOptions`): Typer's
parameters of ``run`` are built from it (``cli/options.py:declared_command``), and so is the
:class:`RunConfig` the run gets. This module only runs and reports."""

from __future__ import annotations

from collections.abc import Callable

import typer
from rich.console import Console

from poutine_label.budget import budget_tokenizer, sizes_summary, token_budget
from poutine_label.cli.errors import interrupted_exit_code
from poutine_label.cli.options import declared_command
from poutine_label.cli.output import OutputFormat, emit_json, stderr, stdout, table
from poutine_label.cli.progress import RunProgress
from poutine_label.errors import ConfigError
from poutine_label.frames import Frame
from poutine_label.pipeline import RunConfig, RunInterrupted, RunReport, run
from poutine_label.pipeline.feeder import annotation_frames
from poutine_label.pipeline.options import RunOptions
from poutine_label.plugins import open_reader


def _count(dataset, root, reader_options, split, limit, shards) -> int | None:
    """Frames to expect (for the ETA), when the reader can count them cheaply."""
    try:
        reader = open_reader(dataset, root, reader_options)
        counts = [reader.count_frames(s) for s in reader.default_annotation_splits(split)]
    except Exception:  # the count is a nicety; the run reports real errors itself
        return None
    if any(c is None for c in counts):
        return None
    total = sum(c for c in counts if c is not None)
    total = -(-total // shards)
    return min(total, limit) if limit is not None else total


@declared_command(RunOptions)
def run_command(options: RunOptions) -> None:
    """Caption every annotation frame of a dataset and store the validated answers.

    Re-running the same command skips what is already stored and resumes the rest.
    """
    if options.dry_run:
        _dry_run(
            options.dataset,
            options.root,
            options.split,
            options.limit,
            options.reader_options(),
            options.image_policy(),
            options.model,
            options.estimate(),
            options.fmt,
        )
        return
    config = options.config()
    err = stderr()
    total = _count(
        config.dataset, config.root, config.reader_options, config.split, config.limit, config.shard.count
    )
    interrupted = False
    with RunProgress(err, log_format=options.log_format, total=total) as progress:
        try:
            report = run(config, progress=_announcing_stop(progress, err, options.grace_s))
        except RunInterrupted as stop:
            report, interrupted = stop.report, True
    _summarise(report, config, interrupted, options.fmt)
    if interrupted:
        raise typer.Exit(interrupted_exit_code(report.stopped_by))


def _summarise(report: RunReport, config: RunConfig, interrupted: bool, fmt: OutputFormat) -> None:
    """The run's report: the summary on stdout (a table or JSON), what went wrong on stderr."""
    err = stderr()
    data = report.to_json()
    if report.frames_seen == 0 and not interrupted:
        err.print(
            f"warning: {config.dataset} at {config.root} yielded no frames"
            + (f" ({report.bad_input} bad input, named below)" if report.bad_input else ""),
            markup=False,
            highlight=False,
        )
    if interrupted:
        by = f" by {report.stopped_by}" if report.stopped_by else ""
        left = (
            f" ({report.abandoned} requests in flight were not answered: their frames stay to do)"
            if report.abandoned
            else ""
        )
        err.print(
            f"interrupted{by}: finished captions are stored{left}; re-run the same command to resume",
            markup=False,
            highlight=False,
        )
    if fmt is OutputFormat.json:
        emit_json(data)
        return
    rows = [[k, v] for k, v in data.items() if k not in ("issues", "not_stored", "error") and v is not None]
    stdout().print(table(f"run {report.run_id}", ["", "value"], rows))
    for issue in report.issues[:20]:
        err.print(f"skipped bad input: {issue}", markup=False, highlight=False)
    if report.bad_input > 20:
        err.print(
            f"... and {report.bad_input - 20} more; all of them: poutine-label inspect sql --store "
            f"{config.store} \"SELECT source, reason FROM frames WHERE status = 'bad_input'\"",
            markup=False,
            highlight=False,
        )
    for line in report.not_stored[:20]:
        err.print(line, markup=False, highlight=False)


def _announcing_stop(progress: RunProgress, err: Console, grace_s: float) -> Callable[[RunReport], None]:
    """The progress callback, and one line on stderr when the run first reports a stop signal."""
    told = False

    def callback(report: RunReport) -> None:
        nonlocal told
        if report.stopped_by and not told and report.status == "running":
            told = True
            in_flight = max(report.submitted - report.captions - report.failures, 0)
            drain = (
                f"the {in_flight} requests in flight are answered for at most {grace_s:g} s "
                "(a second signal stops at once)"
                if in_flight
                else "nothing is in flight"
            )
            err.print(
                f"{report.stopped_by}: stopping: no new frame is admitted; {drain}",
                markup=False,
                highlight=False,
            )
        progress(report)

    return callback


def _dry_run(dataset, root, split, limit, reader_options, image_policy, model, estimate, fmt) -> None:
    """``run --dry-run``: the token budget of every prompt, without an engine."""
    reader = open_reader(dataset, root, reader_options)  # the local arguments first, then the model
    tokenizer, counted, bound_line = budget_tokenizer(model)

    def frames():
        count = 0
        for item in annotation_frames(reader, split):
            if isinstance(item, Frame):
                if limit is not None and count >= limit:
                    return
                count += 1
            yield item

    report = None
    for running in token_budget(frames(), image_policy, tokenizer, counted):
        report = running
    if report is None:
        raise ConfigError(f"no frames in {root}")
    totals = report.totals(**estimate)
    if bound_line:
        stderr().print(bound_line, markup=False, highlight=False, soft_wrap=True)
    if fmt is OutputFormat.json:
        emit_json({**totals, "per_frame": report.per_frame})
        return
    out = stdout()
    rows = [
        [f["key"], sizes_summary(f["images_wxh"]), f["image_tokens"], f["text_tokens"], f["prompt_tokens"]]
        for f in report.per_frame[:50]
    ]
    out.print(
        table("prompt tokens per frame", ["frame", "images (W x H px)", "image", "text", "prompt"], rows)
    )
    if len(report.per_frame) > 50:
        out.print(f"... {len(report.per_frame) - 50} more frames (--format json lists all)", markup=False)
    out.print(table("token budget", ["", "value"], [[k, v] for k, v in totals.items() if v is not None]))
