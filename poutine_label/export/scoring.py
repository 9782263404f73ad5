"""Scoring a planner's predictions on the rated frames: RFS and ADE, per scenario category and overall.

It reads the same rated frames, through the same reader and :func:`rater_reference`, as the GRPO
export, so a model trained on ``export grpo`` is evaluated on exactly the references its reward
used. A prediction is one JSON object per line naming its frame by ``key``
(``wod_e2e/val/<sequence>/<frame index>``), by ``frame_name`` (the WOD-E2E context name
``<sequence>-<frame index:03d>``) or by ``scenario_id`` + ``frame_index``, and giving either
``trajectory`` (20 x [x, y] at 4 Hz, or 5 x [x, y] at 1 Hz) or ``text`` (the model's raw answer,
parsed as the GRPO format reward parses it). 1 Hz points are upsampled to 4 Hz with the metrics'
cubic spline through the origin.

The dataset is the one named, else the only installed reader whose frames carry rated trajectories
(``Reader.rated_trajectories``: WOD-E2E's); the core names none.

The overall RFS is the unweighted mean of the per-category means, the challenge's ranking number;
the plain mean over frames is reported beside it (see :mod:`poutine_label.metrics.aggregate`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from poutine_label.errors import ConfigError, DatasetError
from poutine_label.export.images import EXPORT_MAX_SIZE
from poutine_label.export.samples import RaterReference, rater_reference
from poutine_label.export.source import DatasetSpec, WalkStats, choose_splits, scenario_groups
from poutine_label.frames import FUTURE_STEPS
from poutine_label.metrics import (
    ade_at_horizons,
    aggregate_by_category,
    parse_trajectory_text,
    rater_feedback_score,
    upsample_1hz_to_4hz,
)
from poutine_label.metrics.aggregate import UNCATEGORISED
from poutine_label.plugins import READERS_GROUP, iter_plugins


@dataclass(frozen=True)
class RatedFrame:
    key: str
    scenario_id: str
    frame_index: int
    category: str | None
    reference: RaterReference


def rated_dataset(dataset: str | None) -> str:
    """The reader to score on: ``dataset`` when given, else the only installed reader whose frames
    carry rated trajectories (``Reader.rated_trajectories``); a :class:`ConfigError` when none or
    several do."""
    if dataset:
        return dataset
    rated = [
        info.name for info in iter_plugins(READERS_GROUP) if getattr(info.load(), "rated_trajectories", False)
    ]
    if len(rated) == 1:
        return rated[0]
    which = (
        f"readers {', '.join(rated)} all have rated trajectories"
        if rated
        else "no installed reader has rated trajectories"
    )
    raise ConfigError(
        f"score: {which}; name the dataset", hint="--dataset NAME (poutine-label datasets list)"
    )


def rated_frames(spec: DatasetSpec, splits: Sequence[str] | None = None) -> dict[str, RatedFrame]:
    """Every frame with valid rated trajectories, by frame key."""
    reader = spec.open(EXPORT_MAX_SIZE)
    out: dict[str, RatedFrame] = {}
    for _, frames in scenario_groups(reader, choose_splits(reader, splits, None), WalkStats()):
        for f in frames:
            ref = rater_reference(f)
            if ref is not None:
                k = f.key
                out[str(k)] = RatedFrame(str(k), k.scenario_id, k.frame_index, f.category, ref)
    return out


def prediction_trajectory(record: dict[str, Any]) -> np.ndarray | None:
    """20 x 2 at 4 Hz from ``trajectory`` (4 Hz or 1 Hz) or ``text``; None when it does not parse."""
    if record.get("trajectory") is not None:
        try:
            arr = np.asarray(record["trajectory"], dtype=np.float64)
        except (TypeError, ValueError):
            return None
        if arr.shape == (5, 2):
            arr = upsample_1hz_to_4hz(arr)
        if arr.shape != (FUTURE_STEPS, 2) or not np.all(np.isfinite(arr)):
            return None
        return arr
    text = record.get("text")
    points = parse_trajectory_text(text) if isinstance(text, str) else None
    return None if points is None else upsample_1hz_to_4hz(points)


def _lookup_key(record: dict[str, Any], by_name: dict[tuple[str, int], str]) -> str | None:
    if isinstance(record.get("key"), str):
        return record["key"]
    name = record.get("frame_name")
    if isinstance(name, str) and "-" in name:
        seq, _, index = name.rpartition("-")
        if index.isdigit():
            return by_name.get((seq, int(index)))
    if isinstance(record.get("scenario_id"), str) and isinstance(record.get("frame_index"), int):
        return by_name.get((record["scenario_id"], record["frame_index"]))
    return None


@dataclass
class ScoreReport:
    """Per-frame scores and their summaries (``to_json`` is what ``poutine-label score`` prints)."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    predictions: int = 0
    invalid: list[str] = field(default_factory=list)  # where: line numbers or keys
    unmatched: list[str] = field(default_factory=list)
    duplicates: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        if not self.rows:
            return {}
        cats = [r["category"] for r in self.rows]
        out: dict[str, Any] = {}
        for metric in ("rfs", "ade_3s", "ade_5s"):
            s = aggregate_by_category([r[metric] for r in self.rows], cats)
            out[metric] = s
        return out

    def to_json(self) -> dict[str, Any]:
        summaries = self.summary()
        result: dict[str, Any] = {
            "predictions": self.predictions,
            "scored": len(self.rows),
            "invalid": len(self.invalid),
            "unmatched": len(self.unmatched),
            "duplicates": len(self.duplicates),
            "missing": len(self.missing),
            "within_trust_region": (
                float(np.mean([r["within_trust_region"] for r in self.rows])) if self.rows else None
            ),
        }
        if summaries:
            rfs = summaries["rfs"]
            result["overall"] = {
                "rfs": rfs.overall,
                "rfs_frame_mean": rfs.frame_mean,
                "ade_3s": summaries["ade_3s"].frame_mean,
                "ade_5s": summaries["ade_5s"].frame_mean,
                "ade_3s_category_mean": summaries["ade_3s"].overall,
                "ade_5s_category_mean": summaries["ade_5s"].overall,
            }
            result["per_category"] = {
                name: {
                    "frames": rfs.counts[name],
                    "rfs": rfs.per_category[name],
                    "ade_3s": summaries["ade_3s"].per_category[name],
                    "ade_5s": summaries["ade_5s"].per_category[name],
                }
                for name in rfs.per_category
            }
        result["problems"] = {
            "invalid": self.invalid[:20],
            "unmatched": self.unmatched[:20],
            "duplicates": self.duplicates[:20],
            "missing": self.missing[:20],
        }
        return result


def read_predictions(path: Path) -> Iterable[tuple[int, dict[str, Any]]]:
    """(line number, record) of a predictions JSONL file; a line that is not an object is an error."""
    with Path(path).open(encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as exc:
                raise DatasetError(str(path), f"line {n}", f"not JSON ({exc.msg})") from None
            if not isinstance(record, dict):
                raise DatasetError(str(path), f"line {n}", "expected a JSON object")
            yield n, record


def score_predictions(
    frames: dict[str, RatedFrame], predictions: Iterable[tuple[int, dict[str, Any]]]
) -> ScoreReport:
    """RFS, ADE@3s and ADE@5s of every prediction that names a rated frame."""
    by_name = {(f.scenario_id, f.frame_index): k for k, f in frames.items()}
    report = ScoreReport()
    seen: set[str] = set()
    for line, record in predictions:
        report.predictions += 1
        key = _lookup_key(record, by_name)
        if key is None or key not in frames:
            report.unmatched.append(f"line {line}" + (f" ({key})" if key else ""))
            continue
        if key in seen:
            report.duplicates.append(key)
            continue
        seen.add(key)
        traj = prediction_trajectory(record)
        if traj is None:
            report.invalid.append(key)
            continue
        ref = frames[key].reference
        rfs = rater_feedback_score(traj, ref.trajectories, ref.scores, ref.init_speed)
        ade = ade_at_horizons(traj, ref.trajectories, ref.scores)
        report.rows.append(
            {
                "key": key,
                "category": frames[key].category or UNCATEGORISED,
                "rfs": rfs.score,
                "within_trust_region": rfs.within_trust_region,
                "ade_3s": ade.ade_3s,
                "ade_5s": ade.ade_5s,
            }
        )
    report.missing = sorted(set(frames) - seen)
    if report.predictions and not report.rows and not report.invalid:
        raise ConfigError(
            "no prediction names a rated frame of the dataset",
            hint="give each line a key (e.g. wod_e2e/val/<sequence>/<index>), frame_name, or scenario_id + frame_index",
        )
    return report
