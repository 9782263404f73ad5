"""The executors a run can take (``run --executor``), and :func:`run`, which picks one.

An executor is a callable that runs a configured run to its report. ``local``
(:class:`~poutine_label.pipeline.runner.CaptionRun`: feeder, answering and writer in this process)
and ``ray`` (:class:`~poutine_label.pipeline.ray_executor.RayCaptionRun`: the same stages as a Ray
Data pipeline) are the two in :data:`EXECUTORS`. This module sits above both: the runner knows no
executor but its own, and the Ray executor builds on the runner one way (Ray itself is imported
only when a Ray run starts).
"""

from __future__ import annotations

from collections.abc import Callable

from poutine_label.errors import ConfigError
from poutine_label.pipeline.ray_executor import RayCaptionRun
from poutine_label.pipeline.runner import CaptionRun, ProgressCallback, RunConfig, RunReport
from poutine_label.plugins import get_engine, get_reader

Executor = Callable[[RunConfig, ProgressCallback | None], RunReport]


def _local(config: RunConfig, progress: ProgressCallback | None) -> RunReport:
    return CaptionRun(config, progress=progress).execute()


def _ray(config: RunConfig, progress: ProgressCallback | None) -> RunReport:
    return RayCaptionRun(config, progress=progress).execute()


EXECUTORS: dict[str, Executor] = {"local": _local, "ray": _ray}


def check_plugin_options(config: RunConfig) -> None:
    """Convert the engine's and the reader's options through their declared models before the
    run touches the store: a bad option stops it at once, even when every frame is done already
    (the engine is only built for the first frame to caption)."""
    get_engine(config.engine).parse_options(config.engine_options)
    get_reader(config.dataset).parse_options(config.reader_options.extra)


def run(config: RunConfig, *, progress: ProgressCallback | None = None) -> RunReport:
    """Run captioning as configured, on the executor ``config.executor`` names."""
    check_plugin_options(config)
    executor = EXECUTORS.get(config.executor)
    if executor is None:
        raise ConfigError(
            f"--executor must be one of {', '.join(sorted(EXECUTORS))}, got {config.executor!r}"
        )
    return executor(config, progress)
