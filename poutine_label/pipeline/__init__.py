"""Runs: a feeder of prepared frames, an engine stream, an answer writer of atomic parts, on an executor."""

from poutine_label.pipeline.config import RunConfig
from poutine_label.pipeline.executors import run
from poutine_label.pipeline.feeder import NO_FUTURE_REASON, Feeder, FeedSpec
from poutine_label.pipeline.jobs import Job, prepare_job
from poutine_label.pipeline.report import RunInterrupted, RunReport
from poutine_label.pipeline.runner import CaptionRun
from poutine_label.pipeline.sharding import Shard, resolve_shard
from poutine_label.pipeline.writing import AnswerWriter

__all__ = [
    "NO_FUTURE_REASON",
    "AnswerWriter",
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
