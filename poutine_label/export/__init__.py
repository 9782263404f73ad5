"""Training data for a Poutine-style planner, in the shapes LLaMA-Factory, ms-swift, TRL and verl read.

* :func:`export_sft`: the paper's VLT pre-training mix. A selected frame with a caption becomes the
  four-turn chain of thought, any other selected frame a trajectory-only sample; per-scenario seeded
  selection of a fraction of frames with captions on a share of them; optionally without intent
  and past (the paper's initial phase).
* :func:`export_grpo`: the RL stage. Every frame with valid rated trajectories becomes a
  trajectory-only prompt with the RFS reward inputs (``rfs_trajectories`` K x 20 x 2 at 4 Hz,
  ``rfs_scores``, ``rfs_init_speed``) that :mod:`poutine_label.rewards` reads; whole scenarios can
  be held out.

Images (the current front cameras for WOD-E2E, the last second's front frames for CoVLA) are
shrunk to at most 512 x 512 px and written once, content-addressed, under ``images/`` of the
export folder; records reference them relative to it (and Parquet formats embed the bytes).

Module map: ``source`` (reader, splits, scenario groups), ``captions`` (one caption per frame),
``selection`` (seeded stratified choice), ``sft`` (prompt texts and turns), ``samples`` (neutral
records and their checks), ``images``, ``formats/`` (one module per trainer), ``exporter``.
"""

from __future__ import annotations

from poutine_label.export.exporter import Conditioning, export_grpo, export_sft
from poutine_label.export.images import EXPORT_MAX_SIZE, ImageWriter
from poutine_label.export.samples import ExportError, RaterReference, Sample
from poutine_label.export.source import DatasetSpec, resolve_dataset

__all__ = [
    "EXPORT_MAX_SIZE",
    "Conditioning",
    "DatasetSpec",
    "ExportError",
    "ImageWriter",
    "RaterReference",
    "Sample",
    "export_grpo",
    "export_sft",
    "resolve_dataset",
]
