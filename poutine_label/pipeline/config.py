"""A run's configuration (:class:`RunConfig`): what ``poutine-label run`` was asked, as the
executors read it and the run record keeps it (``to_json``, one key per field).

The command's options are declared in ``pipeline/options.py`` (:class:`RunOptions`), which builds
this; a caller from Python builds it directly.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields
from enum import StrEnum
from pathlib import Path
from typing import Any

from poutine_label.answers import RetryPolicy
from poutine_label.images import ImagePolicy
from poutine_label.pipeline.sharding import Shard
from poutine_label.pipeline.stopping import DEFAULT_GRACE_S
from poutine_label.plugins import ReaderOptions, SamplingParams
from poutine_label.schemas import answer_token_budget

__all__ = ["ExecutorName", "RunConfig"]


class ExecutorName(StrEnum):
    """Where a run's stages run (``run --executor``; ``pipeline/executors.py``)."""

    local = "local"  # this process and its feeder workers
    ray = "ray"  # a Ray Data pipeline on a Ray cluster


def _option_text(value: Any) -> str:
    """An engine option as the run record keeps it: as the user wrote it on the command line (a
    list or dict given from Python as JSON, which the engine's options model reads back)."""
    if isinstance(value, list | tuple | dict):
        return json.dumps(list(value) if isinstance(value, tuple) else value)
    return str(value)


_RAY = {"ray_only": True}


@dataclass
class RunConfig:
    dataset: str
    root: Path
    store: Path
    engine: str = "transformers"
    model: str = ""
    model_revision: str | None = None
    split: str | None = None
    limit: int | None = None
    strict: bool = False
    engine_options: dict[str, Any] = field(default_factory=dict)
    reader_options: ReaderOptions = field(default_factory=ReaderOptions)
    sampling: SamplingParams = field(default_factory=lambda: SamplingParams(max_tokens=answer_token_budget()))
    retry: RetryPolicy = field(default_factory=RetryPolicy)
    image_policy: ImagePolicy = field(default_factory=ImagePolicy)
    max_in_flight: int | None = None  # None: the engine's default_in_flight()
    flush_rows: int = 256
    flush_seconds: float = 30.0
    redo: frozenset[str] = frozenset()
    shard: Shard = field(default_factory=Shard)
    workers: int = 0
    queue_size: int = 64
    grace_s: float | None = DEFAULT_GRACE_S  # after a stop signal, drain for at most this long
    executor: str = ExecutorName.local  # an ExecutorName; a plain "local" or "ray" reads the same
    # run --executor ray (pipeline/ray_executor.py); the local executor ignores these, and the
    # record keeps them only for a Ray run
    # None: RAY_ADDRESS, else a running local cluster, else a new one
    ray_address: str | None = field(default=None, metadata=_RAY)
    engine_actors: int = field(default=1, metadata=_RAY)
    ray_partitions: int | None = field(default=None, metadata=_RAY)  # None: the cluster's CPUs
    ray_batch_size: int | None = field(default=None, metadata=_RAY)  # None: max_in_flight, else 64
    # None: from the engine, and 1 CPU (ray_executor.engine_resources)
    gpus_per_actor: float | None = field(default=None, metadata=_RAY)
    cpus_per_actor: float | None = field(default=None, metadata=_RAY)

    def to_json(self) -> dict[str, Any]:
        """The run record's ``config``: every field by its name, as JSON."""
        return {
            f.name: _json_value(getattr(self, f.name))
            for f in fields(self)
            if not f.metadata.get("ray_only") or self.executor == ExecutorName.ray
        }


def _json_value(value: Any) -> Any:
    if hasattr(value, "to_json"):  # ReaderOptions, SamplingParams, RetryPolicy, ImagePolicy
        return value.to_json()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):  # the shard
        return dataclasses.asdict(value)
    if isinstance(value, StrEnum | Path):
        return str(value)
    if isinstance(value, frozenset):
        return sorted(value)
    if isinstance(value, dict):  # the engine options
        return {k: _option_text(v) for k, v in value.items()}
    return value
