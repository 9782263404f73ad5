"""The options of ``poutine-label run``, declared once: :class:`RunOptions`.

Each field of :class:`RunOptions` is one command-line option: its type (an enum for a closed
choice), its default, and in its metadata (:func:`option`) its flags, help, bounds, group and the
key of the run record's ``config`` it lands in. From this one declaration come the Typer
parameters of ``run`` (``cli/run.py`` builds them with ``cli/options.py:declared_command``), the
:class:`~poutine_label.pipeline.config.RunConfig` the executors read (:meth:`RunOptions.config`)
and so the record (``RunConfig.to_json``). This is vLLM's split between ``EngineArgs`` (one flat
declaration the CLI is built from) and ``VllmConfig`` (the structured configuration the engine
reads): the command stays flat, the run keeps its typed parts (sampling, image policy, shard).

The text parsers of option values (``KEY=VALUE`` lists, sizes, pixel budgets) live here too, below
the CLI, so that the library turns the same text into the same configuration.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import MISSING, dataclass, fields
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, get_args, get_type_hints

from poutine_label.answers import RetryPolicy
from poutine_label.budget import DEFAULT_COMPLETION_TOKENS
from poutine_label.choices import OutputFormat
from poutine_label.errors import ConfigError
from poutine_label.images import DEFAULT_MAX_IMAGE_PIXELS, ImagePolicy, parse_pixels, parse_size
from poutine_label.pipeline.config import ExecutorName, RunConfig
from poutine_label.pipeline.sharding import resolve_shard
from poutine_label.pipeline.stopping import DEFAULT_GRACE_S
from poutine_label.plugins import ReaderOptions, SamplingParams
from poutine_label.schemas import answer_token_budget

__all__ = [
    "Group",
    "LogFormat",
    "Option",
    "OutputFormat",
    "Redo",
    "RunOptions",
    "declared_options",
    "image_policy_options",
    "option",
    "parse_kv",
    "pixels_option",
    "reader_options",
    "size_option",
]


class Group(StrEnum):
    """The groups of ``run --help``, in the order shown."""

    dataset = "Dataset"
    engine = "Engine"
    images = "Images"
    sampling = "Sampling"
    executor = "Executor"
    output = "Output and logging"
    dry_run = "Dry run"


class LogFormat(StrEnum):
    auto = "auto"  # a bar on a terminal, text lines otherwise
    rich = "rich"
    text = "text"
    json = "json"


class Redo(StrEnum):
    failed = "failed"
    flagged = "flagged"


@dataclass(frozen=True)
class Option:
    """One declared option. :func:`option` fills the part written in the declaration;
    :func:`declared_options` adds the field's name, type and default."""

    group: Group
    help: str
    flags: tuple[str, ...] = ()  # default: --the-field-name
    min: float | None = None
    max: float | None = None
    # The key path of RunConfig.to_json() the value lands in ("sampling.top_p"); the field's own
    # name when it is copied as it is (after `convert`); None: the command's alone (not recorded).
    record: str | None = ""
    convert: Callable[[Any], Any] | None = None  # applied before the copy into RunConfig
    name: str = ""
    annotation: Any = None
    default: Any = None
    required: bool = False  # no default


def option(
    group: Group,
    help: str,
    *flags: str,
    min: float | None = None,
    max: float | None = None,
    record: str | None = "",
    convert: Callable[[Any], Any] | None = None,
) -> Option:
    """The metadata of one field of a declaration such as :class:`RunOptions`:
    ``name: Annotated[type, option(group, help, *flags, ...)] = default``."""
    return Option(group, help, flags, min, max, record, convert)


def declared_options(declaration: type) -> tuple[Option, ...]:
    """Every option of ``declaration`` (a dataclass of :func:`option`-annotated fields), in order."""
    hints = get_type_hints(declaration, include_extras=True)
    out = []
    for f in fields(declaration):
        annotation = hints[f.name]
        spec = next(m for m in get_args(annotation)[1:] if isinstance(m, Option))
        out.append(
            dataclasses.replace(
                spec,
                name=f.name,
                annotation=get_args(annotation)[0],
                default=None if f.default is MISSING else f.default,
                required=f.default is MISSING,
                flags=spec.flags or ("--" + f.name.replace("_", "-"),),
                record=f.name if spec.record == "" else spec.record,
            )
        )
    return tuple(out)


MAX_IMAGE_PIXELS_HELP = (
    "refuse (and name) an image over this many pixels instead of decoding it: 50000000 or 8000x6250 "
    "(a decompression bomb or a wrong header)"
)
CURRENT_FRONT_PIXELS_HELP = (
    "pixel budget of the current front view: 512x512 or 262144 (Qwen2.5-VL's smart_resize: aspect "
    "kept, sides multiples of 28, never upscaled)"
)
OTHER_MAX_SIZE_HELP = "WxH box every other view is shrunk to fit in (aspect kept)"


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """What ``poutine-label run`` takes, one field per option (see the module docstring)."""

    # dataset: which frames
    dataset: Annotated[
        str, option(Group.dataset, "reader name (poutine-label datasets list)", "--dataset", "-d")
    ]
    root: Annotated[Path, option(Group.dataset, "dataset folder as downloaded")]
    split: Annotated[
        str | None,
        option(Group.dataset, "only this split (default: the reader's annotation splits; wod-e2e: training)"),
    ] = None
    limit: Annotated[int | None, option(Group.dataset, "at most N frames", min=0)] = None
    stride_s: Annotated[
        float, option(Group.dataset, "annotation frame spacing in seconds", record="reader_options.stride_s")
    ] = 1.0
    reader_opt: Annotated[
        list[str] | None, option(Group.dataset, "reader option KEY=VALUE", record="reader_options")
    ] = None
    strict: Annotated[bool, option(Group.dataset, "stop at the first bad input instead of skipping it")] = (
        False
    )
    redo: Annotated[
        list[Redo] | None,
        option(
            Group.dataset,
            "re-ask stored answers: failed, flagged (audit flags; repeatable)",
            convert=lambda redo: frozenset(str(r) for r in redo or ()),
        ),
    ] = None
    # engine: what answers, and how hard it is pushed
    engine: Annotated[
        str, option(Group.engine, "engine name (poutine-label engines list)", "--engine", "-e")
    ] = "transformers"
    model: Annotated[str | None, option(Group.engine, "checkpoint folder or hub id", "--model", "-m")] = None
    model_revision: Annotated[
        str | None,
        option(
            Group.engine,
            "hub revision the engine loads and the caption ids name (fills the engine's revision option)",
        ),
    ] = None
    engine_opt: Annotated[
        list[str] | None, option(Group.engine, "engine option KEY=VALUE", record="engine_options")
    ] = None
    endpoint: Annotated[
        list[str] | None,
        option(
            Group.engine,
            "openai engine: base URL of a server (repeatable; its endpoints option)",
            record="engine_options",
        ),
    ] = None
    max_in_flight: Annotated[
        int | None,
        option(
            Group.engine,
            "requests kept in the engine at once (default: the engine's; vllm: 2 x max_num_seqs; "
            "a chunk-only engine answers this many per call)",
            "--max-in-flight",
            "--chunk-size",  # the name before streaming: a chunk engine's chunk is this bound
            min=1,
        ),
    ] = None
    max_attempts: Annotated[
        int, option(Group.engine, "tries per frame before a failure", min=1, record="retry.max_attempts")
    ] = 3
    # images
    current_front_pixels: Annotated[
        str, option(Group.images, CURRENT_FRONT_PIXELS_HELP, record="image_policy.current_front.max_pixels")
    ] = "512x512"
    other_max_size: Annotated[
        str, option(Group.images, OTHER_MAX_SIZE_HELP, record="image_policy.other_max")
    ] = "256x256"
    max_image_pixels: Annotated[
        str, option(Group.images, MAX_IMAGE_PIXELS_HELP, record="reader_options.max_image_pixels")
    ] = str(DEFAULT_MAX_IMAGE_PIXELS)
    # sampling
    temperature: Annotated[
        float, option(Group.sampling, "sampling temperature", min=0.0, record="sampling.temperature")
    ] = 0.0
    top_p: Annotated[
        float,
        option(Group.sampling, "nucleus sampling: the probability mass kept", min=0.0, max=1.0,
               record="sampling.top_p"),
    ] = 1.0  # fmt: skip
    max_tokens: Annotated[
        int | None,
        option(
            Group.sampling, "default: the bound derived from the schema", min=1, record="sampling.max_tokens"
        ),
    ] = None
    seed: Annotated[int, option(Group.sampling, "sampling seed", record="sampling.seed")] = 0
    # executor: where the stages run
    executor: Annotated[
        ExecutorName,
        option(
            Group.executor, "local (this process and --workers) or ray (a Ray cluster)", convert=ExecutorName
        ),
    ] = ExecutorName.local
    shard: Annotated[
        str | None,
        option(
            Group.executor, "I/N: this node's share (default: SLURM array, else 0/1)", convert=resolve_shard
        ),
    ] = None
    workers: Annotated[
        int, option(Group.executor, "local: feeder processes (0: prepare in this process)", min=0)
    ] = 2
    queue_size: Annotated[int, option(Group.executor, "local: prepared frames buffered ahead", min=1)] = 64
    grace_s: Annotated[
        float,
        option(
            Group.executor,
            "after Ctrl-C, SIGTERM or SIGHUP, answer what is in flight for at most this long, "
            "then write and exit (a second signal: at once)",
            min=0.0,
        ),
    ] = DEFAULT_GRACE_S
    ray_address: Annotated[
        str | None, option(Group.executor, "ray: cluster address (default: RAY_ADDRESS, else a local one)")
    ] = None
    engine_actors: Annotated[int, option(Group.executor, "ray: engine replicas (actors)", min=1)] = 1
    ray_partitions: Annotated[
        int | None, option(Group.executor, "ray: reader tasks over the scenarios (default: CPUs)", min=1)
    ] = None
    ray_batch_size: Annotated[
        int | None,
        option(
            Group.executor, "ray: frames per engine-actor batch (default: --max-in-flight, else 64)", min=1
        ),
    ] = None
    gpus_per_actor: Annotated[
        float | None, option(Group.executor, "ray: GPUs per engine actor (default: from the engine)", min=0.0)
    ] = None
    cpus_per_actor: Annotated[
        float | None,
        option(
            Group.executor,
            "ray: CPUs each engine actor reserves (default 1; the reader tasks get what is left)",
            min=0.0,
        ),
    ] = None
    # output and logging
    store: Annotated[Path, option(Group.output, "caption store folder (created if missing)")]
    flush_rows: Annotated[int, option(Group.output, "write a part every N rows", min=1)] = 256
    flush_seconds: Annotated[float, option(Group.output, "... or every T seconds", min=0.1)] = 30.0
    log_format: Annotated[
        LogFormat,
        option(Group.output, "auto (bar on a terminal, text lines otherwise), rich, text, json", record=None),
    ] = LogFormat.auto
    fmt: Annotated[
        OutputFormat, option(Group.output, "summary as table or json", "--format", record=None)
    ] = OutputFormat.table
    # dry run: the token budget without an engine
    dry_run: Annotated[
        bool,
        option(
            Group.dry_run, "render every prompt without an engine and report the token budget", record=None
        ),
    ] = False
    assume_tokens_per_s: Annotated[
        float | None, option(Group.dry_run, "dry run: tokens/s of one replica, for the estimate", record=None)
    ] = None
    gpus_per_replica: Annotated[
        int, option(Group.dry_run, "dry run: GPUs per replica", min=1, record=None)
    ] = 1
    assume_completion_tokens: Annotated[
        int, option(Group.dry_run, "dry run: answer tokens per frame", min=0, record=None)
    ] = DEFAULT_COMPLETION_TOKENS

    def __post_init__(self) -> None:
        # Typer checks the bounds on the command line; this checks them for a caller from Python.
        for spec in declared_options(type(self)):
            value = getattr(self, spec.name)
            if value is None or isinstance(value, bool):
                continue
            if (spec.min is not None and value < spec.min) or (spec.max is not None and value > spec.max):
                bounds = f"{'' if spec.min is None else spec.min} .. {'' if spec.max is None else spec.max}"
                raise ConfigError(f"{spec.flags[0]} must be in {bounds.strip()}, got {value!r}")

    def config(self) -> RunConfig:
        """The run these options ask for (``--model`` is required: only a dry run goes without)."""
        if not self.model:
            raise ConfigError(
                "--model is required (except with --dry-run)", hint="--model Qwen/Qwen2.5-VL-72B-Instruct"
            )
        copied = {
            spec.name: spec.convert(getattr(self, spec.name)) if spec.convert else getattr(self, spec.name)
            for spec in declared_options(type(self))
            if spec.record == spec.name
        }
        return RunConfig(
            **copied,
            engine_options=self.engine_options(),
            reader_options=self.reader_options(),
            image_policy=self.image_policy(),
            sampling=SamplingParams(
                temperature=self.temperature,
                top_p=self.top_p,
                max_tokens=self.max_tokens or answer_token_budget(),
                seed=self.seed,
            ),
            retry=RetryPolicy(max_attempts=self.max_attempts),
        )

    def engine_options(self) -> dict[str, Any]:
        """``--engine-opt`` with ``--endpoint`` as the openai engine's ``endpoints`` option."""
        options: dict[str, Any] = parse_kv(self.engine_opt, "--engine-opt")
        if self.endpoint:
            if "endpoints" in options:
                raise ConfigError(
                    "--endpoint and --engine-opt endpoints= both name the endpoints",
                    hint="use one of the two",
                )
            options["endpoints"] = ",".join(self.endpoint)
        return options

    def reader_options(self) -> ReaderOptions:
        return reader_options(self.stride_s, self.reader_opt, self.max_image_pixels)

    def image_policy(self) -> ImagePolicy:
        return image_policy_options(self.current_front_pixels, self.other_max_size)

    def estimate(self) -> dict[str, Any]:
        """The dry run's assumptions, as ``BudgetReport.totals`` takes them."""
        return {
            "completion_tokens_per_frame": self.assume_completion_tokens,
            "tokens_per_s": self.assume_tokens_per_s,
            "gpus_per_replica": self.gpus_per_replica,
        }


def parse_kv(items: list[str] | None, option: str) -> dict[str, str]:
    """``KEY=VALUE`` items as a dict (a bad item names ``option``)."""
    out: dict[str, str] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(
                f"{option} expects KEY=VALUE, got {item!r}", hint=f"for example {option} batch_size=8"
            )
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def size_option(text: str, option: str) -> tuple[int, int]:
    try:
        return parse_size(text)
    except ValueError as exc:
        raise ConfigError(f"{option}: {exc}", hint=f"for example {option} 256x256") from exc


def pixels_option(text: str, option: str) -> int:
    try:
        return parse_pixels(text)
    except ValueError as exc:
        raise ConfigError(f"{option}: {exc}", hint=f"for example {option} 512x512") from exc


def image_policy_options(current_front_pixels: str, other_max_size: str) -> ImagePolicy:
    """The labeller's :class:`ImagePolicy` from ``--current-front-pixels`` and ``--other-max-size``."""
    return ImagePolicy(
        pixels_option(current_front_pixels, "--current-front-pixels"),
        size_option(other_max_size, "--other-max-size"),
    )


def reader_options(stride_s: float, reader_opt: list[str] | None, max_image_pixels: str) -> ReaderOptions:
    """The :class:`ReaderOptions` of ``--stride-s``, ``--reader-opt`` and ``--max-image-pixels``."""
    return ReaderOptions(
        stride_s=stride_s,
        extra=parse_kv(reader_opt, "--reader-opt"),
        max_image_pixels=pixels_option(max_image_pixels, "--max-image-pixels"),
    )
