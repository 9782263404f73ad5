"""Runs: a feeder of prepared frames, an engine answering in chunks, a writer of atomic parts."""

from poutine_label.pipeline.executors import run
from poutine_label.pipeline.feeder import NO_FUTURE_REASON, Feeder, FeedSpec
from poutine_label.pipeline.jobs import Job, prepare_job
from poutine_label.pipeline.runner import CaptionRun, RunConfig, RunInterrupted, RunReport
from poutine_label.pipeline.sharding import Shard, resolve_shard

__all__ = [
    "NO_FUTURE_REASON",
    "CaptionRun",
    "FeedSpec",
    "Feeder",
    "Job",
    "RunConfig",
    "RunInterrupted",
    "RunReport",
    "Shard",
    "prepare_job",
    "resolve_shard",
    "run",
]
