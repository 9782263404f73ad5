"""Trajectory text parsing, 1 Hz to 4 Hz upsampling, and ADE against the top-rated trajectory.

A Poutine-style model writes its plan as five ``[x, y]`` waypoints at 1 Hz (t = 1 ... 5 s, ego frame at
t = 0), while the RFS and the submission want 20 waypoints at 4 Hz (t = 0.25 ... 5 s). Only a strictly
formatted answer is accepted, because the GRPO format reward must not pay for text that merely
contains numbers. The upsampling is a cubic spline through the origin at t = 0 and the five points.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import CubicSpline

from poutine_label.metrics.rfs import FREQUENCY_HZ, LENGTH_SECONDS, normalise_rater_set

_NUMBER = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_PAIR = re.compile(rf"\[\s*({_NUMBER})\s*,\s*({_NUMBER})\s*\]|\(\s*({_NUMBER})\s*,\s*({_NUMBER})\s*\)")
_SEPARATOR = re.compile(r"\s*,?\s*")
_PREFIX = re.compile(r"\s*(?:future\s+trajectory\s*:)?\s*", re.IGNORECASE)
_TRAILER = re.compile(r"\s*\.?\s*")


def _match_end(pattern: re.Pattern[str], text: str, pos: int) -> int:
    """Where ``pattern``, which also matches the empty string, stops matching from ``pos``."""
    match = pattern.match(text, pos)
    assert match is not None, pattern.pattern  # every such pattern matches at any position
    return match.end()


# 'not-a-knot' (scipy's default) reproduces any cubic exactly, so constant-velocity and
# constant-acceleration motion come back unchanged; 'natural' would force zero acceleration at
# t = 0 and t = 5 s and bend an accelerating or braking trajectory.
SPLINE_BOUNDARY = "not-a-knot"


def parse_trajectory_text(text: str, n: int = 5) -> np.ndarray | None:
    """Parse ``[x, y], [x, y], ...`` (or ``(x, y)`` pairs) into an [n, 2] float64 array, else None.

    Accepted: an optional ``Future trajectory:`` prefix (any case), pairs separated by commas and/or
    white space, an optional final full stop. Rejected (None): any other text, a pair with more or
    fewer than two numbers, a count other than ``n``, non-finite values.
    """
    if not isinstance(text, str):
        return None
    pos = _match_end(_PREFIX, text, 0)
    values: list[tuple[str, str]] = []
    while (pair := _PAIR.match(text, pos)) is not None:
        values.append(
            (pair.group(1), pair.group(2)) if pair.group(1) is not None else (pair.group(3), pair.group(4))
        )
        pos = pair.end()
        after = _match_end(_SEPARATOR, text, pos)
        if _PAIR.match(text, after) is None:
            break
        pos = after
    if len(values) != n or not _TRAILER.fullmatch(text, pos):
        return None
    arr = np.array(values, dtype=np.float64)
    return arr if np.all(np.isfinite(arr)) else None


def spline_1hz(points: ArrayLike, bc_type: str = SPLINE_BOUNDARY) -> CubicSpline:
    """The cubic spline x(t), y(t) through (0, 0) at t = 0 and ``points[k]`` at t = k + 1 seconds."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1:
        raise ValueError(f"points must have shape [N, 2] with N >= 1, got {pts.shape}")
    knots = np.concatenate([np.zeros((1, 2)), pts])
    return CubicSpline(np.arange(knots.shape[0], dtype=np.float64), knots, axis=0, bc_type=bc_type)


def upsample_1hz_to_4hz(points: ArrayLike, bc_type: str = SPLINE_BOUNDARY) -> np.ndarray:
    """[N, 2] waypoints at t = 1 ... N s to [4N, 2] at t = 0.25 ... N s (5 x 2 to 20 x 2).

    The waypoints at whole seconds (indices 3, 7, 11, ...) are the input points, up to rounding.
    Unlike the Poutine co-author's zero-filled placement at indices 3, 7, 11, 15, 19, the quarter-second
    waypoints are meaningful, so ADE and any 4 Hz consumer see a plausible path.
    """
    spline = spline_1hz(points, bc_type)
    n = np.asarray(points).shape[0]
    return spline(np.arange(1, 4 * n + 1, dtype=np.float64) / 4.0)


@dataclass(frozen=True)
class ADEResult:
    """Average displacement error (m) over the first 3 s and the full 5 s."""

    ade_3s: float
    ade_5s: float


def top_rated_trajectory(
    rater_trajectories: Sequence[ArrayLike],
    rater_scores: ArrayLike,
    num_waypoints: int = FREQUENCY_HZ * LENGTH_SECONDS,
) -> np.ndarray:
    """The highest-scored rater trajectory (the first on ties), truncated or padded as the RFS does."""
    raters, scores = normalise_rater_set(
        rater_trajectories, rater_scores, num_waypoints, len(rater_trajectories)
    )
    return raters[int(np.argmax(scores))]


def average_displacement_error(prediction: ArrayLike, reference: ArrayLike, num_waypoints: int) -> float:
    """Mean Euclidean distance over the first ``num_waypoints`` waypoints."""
    pred = np.asarray(prediction, dtype=np.float64)[:num_waypoints]
    ref = np.asarray(reference, dtype=np.float64)[:num_waypoints]
    if pred.shape != (num_waypoints, 2) or ref.shape != (num_waypoints, 2):
        raise ValueError(f"need {num_waypoints} waypoints of [x, y], got {pred.shape} and {ref.shape}")
    return float(np.mean(np.linalg.norm(pred - ref, axis=-1)))


def ade_at_horizons(
    prediction: ArrayLike,
    rater_trajectories: Sequence[ArrayLike],
    rater_scores: ArrayLike,
    frequency: int = FREQUENCY_HZ,
    length_seconds: int = LENGTH_SECONDS,
) -> ADEResult:
    """ADE@3s and ADE@5s against the top-rated trajectory (``E2EDMetrics.ade_at_{three,five}_sec``).

    The averaging window (the first 12 and the first 20 waypoints at 4 Hz) follows the published
    third-party port; the server code is not public.
    """
    reference = top_rated_trajectory(rater_trajectories, rater_scores, frequency * length_seconds)
    return ADEResult(
        average_displacement_error(prediction, reference, 3 * frequency),
        average_displacement_error(prediction, reference, 5 * frequency),
    )
