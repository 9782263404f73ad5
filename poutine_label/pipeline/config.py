"""A run's configuration (:class:`RunConfig`): what ``poutine-label run`` was asked, as the
executors read it and the run record keeps it (``to_json``)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from poutine_label.answers import RetryPolicy
from poutine_label.images import ImagePolicy
from poutine_label.pipeline.sharding import Shard
from poutine_label.pipeline.stopping import DEFAULT_GRACE_S
from poutine_label.plugins import ReaderOptions, SamplingParams
from poutine_label.schemas import answer_token_budget

__all__ = ["RunConfig"]


def _option_text(value: Any) -> str:
    """An engine option as the run record keeps it: as the user wrote it on the command line (a
    list or dict given from Python as JSON, which the engine's options model reads back)."""
    if isinstance(value, list | tuple | dict):
        return json.dumps(list(value) if isinstance(value, tuple) else value)
    return str(value)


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
    # run --executor ray (pipeline/ray_executor.py); the local executor ignores these
    executor: str = "local"  # local | ray
    ray_address: str | None = None  # None: RAY_ADDRESS, else a running local cluster, else a new one
    engine_actors: int = 1
    ray_partitions: int | None = None  # None: the cluster's CPUs
    ray_batch_size: int | None = None  # None: max_in_flight, else 64
    gpus_per_actor: float | None = None  # None: from the engine (ray_executor.engine_resources)
    cpus_per_actor: float | None = None  # None: 1 (ray_executor.engine_resources)

    def to_json(self) -> dict[str, Any]:
        return {
            "dataset": self.dataset,
            "root": str(self.root),
            "store": str(self.store),
            "engine": self.engine,
            "model": self.model,
            "model_revision": self.model_revision,
            "split": self.split,
            "limit": self.limit,
            "strict": self.strict,
            "engine_options": {k: _option_text(v) for k, v in self.engine_options.items()},
            "reader_options": self.reader_options.to_json(),
            "sampling": self.sampling.to_json(),
            "retry": self.retry.to_json(),
            "image_policy": self.image_policy.to_json(),
            "max_in_flight": self.max_in_flight,
            "redo": sorted(self.redo),
            "shard": {"index": self.shard.index, "count": self.shard.count},
            "workers": self.workers,
            "grace_s": self.grace_s,
            "executor": self.executor,
            **(
                {
                    "ray_address": self.ray_address,
                    "engine_actors": self.engine_actors,
                    "ray_partitions": self.ray_partitions,
                    "ray_batch_size": self.ray_batch_size,
                    "gpus_per_actor": self.gpus_per_actor,
                    "cpus_per_actor": self.cpus_per_actor,
                }
                if self.executor == "ray"
                else {}
            ),
        }
