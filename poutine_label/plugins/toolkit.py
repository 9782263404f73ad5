"""What every reader needs and none should write again: the time grids, poses and the ego frame,
the intent rule, resampling, the stride and the partition of ``iter_frames``.

A :class:`~poutine_label.frames.Frame` fixes the conventions (``poutine_label.frames``): the ego
frame at t = 0 (+x forward, +y left, metres), the 4 Hz grids (``past_xy`` at :data:`PAST_TIMES_S`,
16 points from -3.75 s to 0; ``future_xy`` at :data:`FUTURE_TIMES_S`, 20 points 0.25 ... 5.0 s)
and the image window (:data:`IMAGE_WINDOW_S`: -1.0, -0.5, 0 s). This module turns a log into
them:

* a recording at ``rate_hz`` reads the grids as frame offsets (:func:`grid_offsets`: CoVLA's
  20 Hz past is -75, -70, ..., 0), or resamples timed samples onto them (:func:`resample`);
* world poses become the ego frame of the frame's own pose (:func:`to_ego_frame`), and relative
  poses chain (:func:`compose`, :func:`invert`);
* a log without a route command derives its intent from the future's final heading
  (:func:`intent_from_future`, threshold :data:`TURN_THRESHOLD_RAD`);
* ``ReaderOptions.stride_s`` becomes a step in frames (:func:`stride_steps`) and a grid of frame
  indices (:func:`stride_grid`); ``iter_frames(split, scenarios)`` becomes a :class:`Partition`.

Everything here is pure (NumPy and the standard library): a reader that uses it stays testable
without a dataset.
"""

from __future__ import annotations

import math
from collections.abc import Container, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from poutine_label.columns import INTENTS, IntentName
from poutine_label.errors import ConfigError
from poutine_label.frames import (
    FUTURE_STEPS,
    FUTURE_TIMES_S,
    IMAGE_WINDOW_S,
    PAST_STEPS,
    PAST_TIMES_S,
    TRAJECTORY_HZ,
    FrameKey,
    ReaderIssue,
)

__all__ = [
    "FUTURE_STEPS",
    "FUTURE_TIMES_S",
    "IMAGE_WINDOW_S",
    "INTENTS",
    "MIN_SEGMENT_M",
    "MIN_TRAVEL_M",
    "PAST_STEPS",
    "PAST_TIMES_S",
    "TRAJECTORY_HZ",
    "TURN_THRESHOLD_RAD",
    "Partition",
    "Pose",
    "compose",
    "final_heading",
    "grid_offsets",
    "intent_from_future",
    "invert",
    "resample",
    "stride_grid",
    "stride_steps",
    "to_ego_frame",
]

_EXACT = 1e-6  # how far (in frames) a grid time may sit from a recorded frame


# ------------------------------------------------------------------------------- time grids
def grid_offsets(times_s: Sequence[float], rate_hz: float) -> tuple[int, ...]:
    """The frame offsets of a time grid in a recording at ``rate_hz``: CoVLA (20 Hz) reads the past
    as -75, -70, ..., 0 and the window as -20, -10, 0; WOD-E2E's window (10 Hz) is -10, -5, 0.

    A time that falls between two recorded frames is a ``ValueError``: resample instead.
    """
    offsets = []
    for t in times_s:
        steps = t * rate_hz
        if not math.isfinite(steps) or abs(steps - round(steps)) > _EXACT:
            raise ValueError(f"t = {t} s is not a frame of a {rate_hz:g} Hz recording: resample instead")
        offsets.append(round(steps))
    return tuple(offsets)


def resample(times_s: Sequence[float], xy: np.ndarray, grid_s: Sequence[float]) -> np.ndarray:
    """Positions ``xy`` (N x 2) sampled at increasing ``times_s``, linearly interpolated at ``grid_s``.

    A grid time outside the samples' span is a ``ValueError`` (no extrapolation: a frame whose
    past or future the log does not cover is bad input, not a guess).
    """
    t = np.asarray(times_s, dtype=np.float64)
    points = np.asarray(xy, dtype=np.float64)
    grid = np.asarray(grid_s, dtype=np.float64)
    if t.ndim != 1 or points.shape != (len(t), 2) or len(t) < 2:
        raise ValueError(f"expected N >= 2 times and N x 2 positions, got {t.shape} and {points.shape}")
    if not np.all(np.diff(t) > 0):
        raise ValueError("sample times must increase strictly")
    if grid.min() < t[0] - _EXACT or grid.max() > t[-1] + _EXACT:
        raise ValueError(
            f"the grid spans {grid.min():+.2f} ... {grid.max():+.2f} s, the samples only "
            f"{t[0]:+.2f} ... {t[-1]:+.2f} s"
        )
    return np.stack([np.interp(grid, t, points[:, 0]), np.interp(grid, t, points[:, 1])], axis=1)


# ------------------------------------------------------------------------------- poses
Pose = tuple[float, float, float]  # x, y (metres), yaw (rad, counter-clockwise: +y is left)


def compose(pose: Pose, x: float, y: float, yaw: float = 0.0) -> Pose:
    """``pose`` followed by the relative pose ``(x, y, yaw)`` given in ``pose``'s frame."""
    px, py, pyaw = pose
    c, s = math.cos(pyaw), math.sin(pyaw)
    return px + c * x - s * y, py + s * x + c * y, pyaw + yaw


def invert(x: float, y: float, yaw: float) -> Pose:
    """The pose of frame A in frame B, given the pose ``(x, y, yaw)`` of B in A."""
    c, s = math.cos(yaw), math.sin(yaw)
    return -(c * x + s * y), s * x - c * y, -yaw


def to_ego_frame(points_xy: np.ndarray, ego: Pose) -> np.ndarray:
    """World points (N x 2, any fixed x/y frame with counter-clockwise yaw) in the ego frame of
    the pose ``ego`` = (x, y, yaw): +x along the heading, +y to its left, the ego at the origin.

    A log of world poses (x_i, y_i, yaw_i) gives a frame's past and future as
    ``to_ego_frame(positions, pose_at_t0)``. A world frame whose yaw turns clockwise (NED, +y
    east) must flip y and yaw first.
    """
    pts = np.asarray(points_xy, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be N x 2, got {pts.shape}")
    x0, y0, yaw = ego
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = pts[:, 0] - x0, pts[:, 1] - y0
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)


# ------------------------------------------------------------------------------- the intent rule
# A turn ends more than 0.35 rad (20 degrees) off the current heading over the 5 s future; following
# the road does not: a lane change ends nearly parallel to its lane (~0.1 rad at most), a 300 m radius
# bend at 15 m/s turns 75 m / 300 m = 0.25 rad, while an intersection turn reaches ~1.57 rad and a slow
# right-angle turn passes 20 degrees within its first couple of seconds. Lateral offset alone is not
# used: it would call lane changes turns.
TURN_THRESHOLD_RAD = 0.35
MIN_TRAVEL_M = 2.0  # travel over the future below which the heading says nothing (standing still)
MIN_SEGMENT_M = 0.1  # the shortest 0.25 s step whose direction counts


def final_heading(future_xy: np.ndarray) -> float | None:
    """Heading (rad, +left) at the end of the future; ``None`` if the car moves under :data:`MIN_TRAVEL_M`.

    The direction of the last future step at least :data:`MIN_SEGMENT_M` long, unwrapped along
    the steps from the current heading 0: a car that stops before 5 s keeps the direction it
    stopped in, and a U-turn is +/- pi plus, not a wrapped small angle.
    """
    pts = np.vstack([[0.0, 0.0], np.asarray(future_xy, dtype=np.float64)])
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    if float(length.sum()) < MIN_TRAVEL_M:
        return None
    directions = np.arctan2(seg[:, 1], seg[:, 0])[length >= MIN_SEGMENT_M]
    return float(np.unwrap(np.concatenate([[0.0], directions]))[-1])


def intent_from_future(future_xy: np.ndarray, threshold_rad: float = TURN_THRESHOLD_RAD) -> IntentName:
    """The route command a log without one implies: ``GO_LEFT`` when the final heading
    (:func:`final_heading`) is over ``+threshold_rad``, ``GO_RIGHT`` under ``-threshold_rad``, else
    ``GO_STRAIGHT`` (standing still included). The intent is then *derived*, not recorded."""
    psi = final_heading(future_xy)
    if psi is None:
        return "GO_STRAIGHT"
    if psi > threshold_rad:
        return "GO_LEFT"
    if psi < -threshold_rad:
        return "GO_RIGHT"
    return "GO_STRAIGHT"


# ------------------------------------------------------------------------------- stride and partitions
def stride_steps(stride_s: float, rate_hz: float, dataset: str) -> int:
    """``ReaderOptions.stride_s`` as a step in frames of a ``rate_hz`` recording; a stride that is
    not a positive multiple of the frame period is a :class:`~poutine_label.errors.ConfigError`
    naming ``dataset``."""
    steps = stride_s * rate_hz
    if not math.isfinite(steps) or steps < 1 - _EXACT or abs(steps - round(steps)) > _EXACT:
        period = 1.0 / rate_hz
        raise ConfigError(
            f"--stride-s {stride_s}: {dataset} frames are {period:g} s apart; the stride must be a "
            f"multiple of {period:g} s",
            hint="for example --stride-s 1.0 (the paper's 1 Hz)",
        )
    return round(steps)


def stride_grid(first: int, last: int, step: int, origin: int | None = None) -> range:
    """Frame indices ``origin + k * step`` within ``[first, last]`` (``origin`` defaults to ``first``):
    the frames a reader yields every ``stride_s``, from the first one with a full window
    (``first``: e.g. the first frame with 3.75 s of past) to the last one with a full future."""
    if step < 1:
        raise ValueError(f"the step must be at least one frame, got {step}")
    base = first if origin is None else origin
    start = base + math.ceil((first - base) / step) * step
    return range(start, last + 1, step)


@dataclass(frozen=True)
class Partition:
    """What one ``iter_frames(split, scenarios)`` call covers (see ``Reader.iter_frames``).

    ``scenarios=None``: the whole split, every issue; a list: only those scenarios, and the issues
    that belong to them; ``()``: no scenario, only the issues that belong to none (an unreadable
    index or side file). A reader asks :meth:`reads` before it reads a scenario and
    :meth:`reports` before it yields an issue.
    """

    wanted: frozenset[str] | None

    @classmethod
    def of(cls, scenarios: Iterable[str] | None) -> Partition:
        return cls(None if scenarios is None else frozenset(scenarios))

    def reads(self, scenario_id: str) -> bool:
        """Whether this call reads ``scenario_id`` (another partition's is skipped unread)."""
        return self.wanted is None or scenario_id in self.wanted

    @property
    def owns_unscoped_issues(self) -> bool:
        """Whether this call yields the issues of no scenario: the whole split, or ``()``."""
        return not self.wanted

    def reports(self, issue: ReaderIssue, listed: Container[str] | None = None) -> bool:
        """Whether this call yields ``issue``: one naming a scenario (``issue.scenario_id``, else the
        scenario of ``issue.key``) goes with that scenario when it is one of ``listed`` (what
        ``Reader.scenarios`` lists; ``None``: any), every other issue with ``()``."""
        if self.wanted is None:
            return True
        scenario = issue.scenario_id or _key_scenario(issue.key)
        if scenario is not None and (listed is None or scenario in listed):
            return scenario in self.wanted
        return not self.wanted


def _key_scenario(key: str | None) -> str | None:
    try:
        return FrameKey.parse(key).scenario_id if key else None
    except ValueError:
        return None
