"""The executors a run can take (``run --executor``), and :func:`run`, which picks one.

An executor is an :class:`~poutine_label.pipeline.base.Executor`: ``execute(config, progress)``
runs a configured run to its report. ``local`` (:class:`~poutine_label.pipeline.runner.LocalExecutor`:
feeder, answering and writer in this process) and ``ray``
(:class:`~poutine_label.pipeline.ray_executor.RayExecutor`: the same stages as a Ray Data pipeline)
are the two in :data:`EXECUTORS`. This module sits above both; they share the run frame of
``base.py`` and the answer writer of ``writing.py``, and neither imports the other (Ray itself is
imported only when a Ray run starts).
"""

from __future__ import annotations

from poutine_label.errors import ConfigError
from poutine_label.pipeline.base import Executor
from poutine_label.pipeline.config import RunConfig
from poutine_label.pipeline.ray_executor import RayExecutor
from poutine_label.pipeline.report import ProgressCallback, RunReport
from poutine_label.pipeline.runner import LocalExecutor
from poutine_label.plugins import get_engine, get_reader

__all__ = ["EXECUTORS", "Executor", "check_plugin_options", "run"]

EXECUTORS: dict[str, Executor] = {executor.name: executor for executor in (LocalExecutor(), RayExecutor())}


def check_plugin_options(config: RunConfig) -> None:
    """Convert the engine's and the reader's options through their declared models before the
    run touches the store: a bad option stops it at once, even when every frame is done already
    (the engine is only built for the first frame to caption)."""
    get_engine(config.engine).parse_options(config.engine_options)
    get_reader(config.dataset).parse_options(config.reader_options.extra)


def run(config: RunConfig, *, progress: ProgressCallback | None = None) -> RunReport:
    """Run captioning as configured, on the executor ``config.executor`` names."""
    check_plugin_options(config)
    executor = EXECUTORS.get(str(config.executor))
    if executor is None:
        raise ConfigError(
            f"--executor must be one of {', '.join(sorted(EXECUTORS))}, got {config.executor!r}"
        )
    return executor.execute(config, progress)
