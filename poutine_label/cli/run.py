"""``poutine-label run``: caption a dataset with an engine into a store."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from poutine_label.answers import RetryPolicy
from poutine_label.budget import DEFAULT_COMPLETION_TOKENS, budget_tokenizer, sizes_summary, token_budget
from poutine_label.cli.errors import interrupted_exit_code
from poutine_label.cli.options import (
    CURRENT_FRONT_PIXELS_HELP,
    MAX_IMAGE_PIXELS_HELP,
    OTHER_MAX_SIZE_HELP,
    image_policy_options,
    parse_kv,
)
from poutine_label.cli.options import reader_options as build_reader_options
from poutine_label.cli.output import OutputFormat, emit_json, stderr, stdout, table
from poutine_label.cli.progress import RunProgress
from poutine_label.errors import ConfigError
from poutine_label.frames import Frame
from poutine_label.images import DEFAULT_MAX_IMAGE_PIXELS
from poutine_label.pipeline import RunConfig, RunInterrupted, RunReport, resolve_shard, run
from poutine_label.pipeline.feeder import annotation_frames
from poutine_label.pipeline.stopping import DEFAULT_GRACE_S
from poutine_label.plugins import SamplingParams, open_reader
from poutine_label.schemas import answer_token_budget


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


def run_command(
    dataset: Annotated[
        str, typer.Option("--dataset", "-d", help="reader name (poutine-label datasets list)")
    ],
    root: Annotated[Path, typer.Option("--root", help="dataset folder as downloaded")],
    store: Annotated[Path, typer.Option("--store", help="caption store folder (created if missing)")],
    model: Annotated[str | None, typer.Option("--model", "-m", help="checkpoint folder or hub id")] = None,
    engine: Annotated[
        str, typer.Option("--engine", "-e", help="engine name (poutine-label engines list)")
    ] = "transformers",
    model_revision: Annotated[
        str | None,
        typer.Option(
            "--model-revision",
            help="hub revision the engine loads and the caption ids name (fills the engine's revision option)",
        ),
    ] = None,
    split: Annotated[
        str | None,
        typer.Option(
            "--split", help="only this split (default: the reader's annotation splits; wod-e2e: training)"
        ),
    ] = None,
    limit: Annotated[int | None, typer.Option("--limit", min=0, help="at most N frames")] = None,
    strict: Annotated[
        bool, typer.Option("--strict", help="stop at the first bad input instead of skipping it")
    ] = False,
    engine_opt: Annotated[
        list[str] | None, typer.Option("--engine-opt", help="engine option KEY=VALUE")
    ] = None,
    endpoint: Annotated[
        list[str] | None,
        typer.Option(
            "--endpoint", help="openai engine: base URL of a server (repeatable; its endpoints option)"
        ),
    ] = None,
    reader_opt: Annotated[
        list[str] | None, typer.Option("--reader-opt", help="reader option KEY=VALUE")
    ] = None,
    stride_s: Annotated[float, typer.Option("--stride-s", help="annotation frame spacing in seconds")] = 1.0,
    max_image_pixels: Annotated[str, typer.Option("--max-image-pixels", help=MAX_IMAGE_PIXELS_HELP)] = str(
        DEFAULT_MAX_IMAGE_PIXELS
    ),
    temperature: Annotated[float, typer.Option("--temperature", min=0.0, help="sampling temperature")] = 0.0,
    top_p: Annotated[float, typer.Option("--top-p", min=0.0, max=1.0)] = 1.0,
    max_tokens: Annotated[
        int | None, typer.Option("--max-tokens", min=1, help="default: the bound derived from the schema")
    ] = None,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    max_attempts: Annotated[
        int, typer.Option("--max-attempts", min=1, help="tries per frame before a failure")
    ] = 3,
    max_in_flight: Annotated[
        int | None,
        typer.Option(
            "--max-in-flight",
            "--chunk-size",  # the name before streaming: a chunk engine's chunk is this bound
            min=1,
            help="requests kept in the engine at once (default: the engine's; vllm: 2 x max_num_seqs; "
            "a chunk-only engine answers this many per call)",
        ),
    ] = None,
    current_front_pixels: Annotated[
        str, typer.Option("--current-front-pixels", help=CURRENT_FRONT_PIXELS_HELP)
    ] = "512x512",
    other_max_size: Annotated[str, typer.Option("--other-max-size", help=OTHER_MAX_SIZE_HELP)] = "256x256",
    redo: Annotated[
        list[str] | None,
        typer.Option("--redo", help="re-ask stored answers: failed, flagged (audit flags; repeatable)"),
    ] = None,
    dry_run: Annotated[
        bool,
        typer.Option("--dry-run", help="render every prompt without an engine and report the token budget"),
    ] = False,
    assume_tokens_per_s: Annotated[
        float | None,
        typer.Option("--assume-tokens-per-s", help="dry run: tokens/s of one replica, for the estimate"),
    ] = None,
    gpus_per_replica: Annotated[
        int, typer.Option("--gpus-per-replica", min=1, help="dry run: GPUs per replica")
    ] = 1,
    assume_completion_tokens: Annotated[
        int, typer.Option("--assume-completion-tokens", min=0, help="dry run: answer tokens per frame")
    ] = DEFAULT_COMPLETION_TOKENS,
    shard: Annotated[
        str | None, typer.Option("--shard", help="I/N: this node's share (default: SLURM array, else 0/1)")
    ] = None,
    workers: Annotated[
        int, typer.Option("--workers", min=0, help="feeder processes (0: prepare in this process)")
    ] = 2,
    queue_size: Annotated[
        int, typer.Option("--queue-size", min=1, help="prepared frames buffered ahead")
    ] = 64,
    executor: Annotated[
        str, typer.Option("--executor", help="local (this process and --workers) or ray (a Ray cluster)")
    ] = "local",
    ray_address: Annotated[
        str | None,
        typer.Option("--ray-address", help="ray: cluster address (default: RAY_ADDRESS, else a local one)"),
    ] = None,
    engine_actors: Annotated[
        int, typer.Option("--engine-actors", min=1, help="ray: engine replicas (actors)")
    ] = 1,
    ray_partitions: Annotated[
        int | None,
        typer.Option("--ray-partitions", min=1, help="ray: reader tasks over the scenarios (default: CPUs)"),
    ] = None,
    ray_batch_size: Annotated[
        int | None,
        typer.Option(
            "--ray-batch-size",
            min=1,
            help="ray: frames per engine-actor batch (default: --max-in-flight, else 64)",
        ),
    ] = None,
    gpus_per_actor: Annotated[
        float | None,
        typer.Option(
            "--gpus-per-actor", min=0.0, help="ray: GPUs per engine actor (default: from the engine)"
        ),
    ] = None,
    cpus_per_actor: Annotated[
        float | None,
        typer.Option(
            "--cpus-per-actor",
            min=0.0,
            help="ray: CPUs each engine actor reserves (default 1; the reader tasks get what is left)",
        ),
    ] = None,
    grace_s: Annotated[
        float,
        typer.Option(
            "--grace-s",
            min=0.0,
            help="after Ctrl-C, SIGTERM or SIGHUP, answer what is in flight for at most this long, "
            "then write and exit (a second signal: at once)",
        ),
    ] = DEFAULT_GRACE_S,
    flush_rows: Annotated[int, typer.Option("--flush-rows", min=1, help="write a part every N rows")] = 256,
    flush_seconds: Annotated[
        float, typer.Option("--flush-seconds", min=0.1, help="... or every T seconds")
    ] = 30.0,
    log_format: Annotated[
        str,
        typer.Option("--log-format", help="auto (bar on a terminal, text lines otherwise), rich, text, json"),
    ] = "auto",
    fmt: Annotated[
        OutputFormat, typer.Option("--format", help="summary as table or json")
    ] = OutputFormat.table,
) -> None:
    """Caption every annotation frame of a dataset and store the validated answers.

    Re-running the same command skips what is already stored and resumes the rest.
    """
    image_policy = image_policy_options(current_front_pixels, other_max_size)
    reader_options = build_reader_options(stride_s, reader_opt, max_image_pixels)
    if dry_run:
        _dry_run(
            dataset,
            root,
            split,
            limit,
            reader_options,
            image_policy,
            model,
            {
                "completion_tokens_per_frame": assume_completion_tokens,
                "tokens_per_s": assume_tokens_per_s,
                "gpus_per_replica": gpus_per_replica,
            },
            fmt,
        )
        return
    if not model:
        raise ConfigError(
            "--model is required (except with --dry-run)", hint="--model Qwen/Qwen2.5-VL-72B-Instruct"
        )
    redo_set = frozenset(redo or [])
    unknown = redo_set - {"failed", "flagged"}
    if unknown:
        raise ConfigError(f"--redo accepts 'failed' and 'flagged', got {sorted(unknown)}")
    engine_options = parse_kv(engine_opt, "--engine-opt")
    if endpoint:  # sugar for the openai engine's `endpoints` option
        if "endpoints" in engine_options:
            raise ConfigError(
                "--endpoint and --engine-opt endpoints= both name the endpoints", hint="use one of the two"
            )
        engine_options["endpoints"] = ",".join(endpoint)
    config = RunConfig(
        dataset=dataset,
        root=root,
        store=store,
        engine=engine,
        model=model,
        model_revision=model_revision,
        split=split,
        limit=limit,
        strict=strict,
        engine_options=engine_options,
        reader_options=reader_options,
        sampling=SamplingParams(
            temperature=temperature, top_p=top_p, max_tokens=max_tokens or answer_token_budget(), seed=seed
        ),
        retry=RetryPolicy(max_attempts=max_attempts),
        image_policy=image_policy,
        max_in_flight=max_in_flight,
        redo=redo_set,
        shard=resolve_shard(shard),
        workers=workers,
        queue_size=queue_size,
        flush_rows=flush_rows,
        flush_seconds=flush_seconds,
        grace_s=grace_s,
        executor=executor,
        ray_address=ray_address,
        engine_actors=engine_actors,
        ray_partitions=ray_partitions,
        ray_batch_size=ray_batch_size,
        gpus_per_actor=gpus_per_actor,
        cpus_per_actor=cpus_per_actor,
    )
    if executor not in ("local", "ray"):
        raise ConfigError(f"--executor must be local or ray, got {executor!r}")
    if log_format not in ("auto", "rich", "text", "json"):
        raise ConfigError(f"--log-format must be auto, rich, text or json, got {log_format!r}")
    err = stderr()
    total = _count(dataset, root, reader_options, split, limit, config.shard.count)
    interrupted = False
    with RunProgress(err, log_format=log_format, total=total) as progress:
        try:
            report = run(config, progress=_announcing_stop(progress, err, grace_s))
        except RunInterrupted as stop:
            report, interrupted = stop.report, True
    data = report.to_json()
    if report.frames_seen == 0 and not interrupted:
        err.print(
            f"warning: {dataset} at {root} yielded no frames"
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
        if interrupted:
            raise typer.Exit(interrupted_exit_code(report.stopped_by))
        return
    rows = [[k, v] for k, v in data.items() if k not in ("issues", "not_stored", "error") and v is not None]
    stdout().print(table(f"run {report.run_id}", ["", "value"], rows))
    for issue in report.issues[:20]:
        err.print(f"skipped bad input: {issue}", markup=False, highlight=False)
    if report.bad_input > 20:
        err.print(
            f"... and {report.bad_input - 20} more; all of them: poutine-label inspect sql --store {store} "
            "\"SELECT source, reason FROM frames WHERE status = 'bad_input'\"",
            markup=False,
            highlight=False,
        )
    for line in report.not_stored[:20]:
        err.print(line, markup=False, highlight=False)
    if interrupted:
        raise typer.Exit(interrupted_exit_code(report.stopped_by))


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
