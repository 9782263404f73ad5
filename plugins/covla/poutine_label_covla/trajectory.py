"""Past and future trajectories on the 4 Hz grids, rebuilt from CoVLA's per-frame 3 s futures.

Each state record of frame ``j`` carries ``trajectory_j``: the positions of frames ``j, j+1, ...,
j+n-1`` (20 Hz, ``n = trajectory_count <= 60``) in frame ``j``'s own ego frame (x forward, y left;
point 0 is the origin). The annotation frame ``t`` needs frames ``t-75 ... t+100`` (-3.75 ... +5 s)
in its ego frame, so poses of other frames relative to ``t`` are chained through *anchor* frames
about :data:`HOP` frames apart, forwards (``t, t+25, t+50``) and backwards (``t-25, t-50, t-75``).

The pose of anchor ``b`` in anchor ``a``'s frame (``a < b``, ``d = b - a``) is
``(trajectory_a[d], yaw_ab)``. The position is read directly. The heading change ``yaw_ab`` is not
stored anywhere; it is the rotation that maps ``trajectory_b`` (frames ``b ...`` in ``b``'s frame)
onto the same frames in ``trajectory_a`` (``trajectory_a[d:] - trajectory_a[d]``): the closed-form
2-D Procrustes angle over the whole overlap (``n - d`` points, 35 for a 25-frame hop). Why this
and not the path's tangent: the ego frame's x axis is the car's *orientation*; a tangent
(``atan2`` of finite differences) gives the *velocity direction*, which differs by the slip angle,
and its finite-difference error grows with curvature and speed change. The overlap fit measures
exactly the rotation between the two ego frames the data defines, and uses 35 points spread over
several metres. On the generator's clips (exact up to the 1e-6 m rounding of the files) the
rebuilt past and future match the known path to 3e-7 m on the straight with speed changes and
4e-6 m on the curves, at every frame (``plugins/covla/tests/test_covla_units.py``); a central-difference tangent
in its place gives 2.1 mm on the same curve, from the heading error alone. When the car stands still over an overlap there is no extent
to measure a rotation from; the hop then takes the direction in which the earlier frame's path
arrived (the tangent, with its slip-angle error), or no rotation if the car did not move at all.

Only the ground-plane (x, y) pose is chained: pitch and roll are ignored, which costs
``distance * (1 - cos(pitch change))`` (under 1 cm for a 1.5 degree pitch change at 30 m).

Points of the future that ``trajectory_t`` itself holds (t + 0.25 ... 2.75 s) are taken from it as
they are; the rest come from the chain. An anchor whose record is missing or too short is replaced
by the nearest frame that works, so one broken line does not cost its neighbours.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from poutine_label.plugins.toolkit import FUTURE_TIMES_S, PAST_TIMES_S, Pose, compose, grid_offsets, invert

FPS = 20
PAST_OFFSETS = grid_offsets(PAST_TIMES_S, FPS)  # -75, -70, ..., 0
FUTURE_OFFSETS = grid_offsets(FUTURE_TIMES_S, FPS)  # 5, 10, ..., 100
PAST_FRAMES = -PAST_OFFSETS[0]  # 75
FUTURE_FRAMES = FUTURE_OFFSETS[-1]  # 100
TRAJECTORY_POINTS = 60  # a full trajectory: 0 ... 2.95 s at 20 Hz
HOP = 25  # frames between anchors: 35 points of overlap with a full 60-point trajectory
MIN_OVERLAP = 10  # fewest shared points a hop's heading may be fitted from
MIN_SPREAD_M2 = 0.25  # sum of squared overlap distances below which the car counts as standing still
STILL_M = 0.5  # shortest stretch of path whose direction stands in for a standing car's heading


def usable_trajectory(record: Mapping[str, object]) -> np.ndarray | None:
    """The record's trajectory as n x 2 (x, y), cut to ``trajectory_count``; ``None`` if unusable."""
    raw = record.get("trajectory")
    if not isinstance(raw, list) or not raw:
        return None
    try:
        arr = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.ndim != 2 or arr.shape[1] < 2 or not np.all(np.isfinite(arr[:, :2])):
        return None
    count = record.get("trajectory_count")
    if isinstance(count, int) and not isinstance(count, bool) and 0 <= count < len(arr):
        arr = arr[:count]
    return arr[:, :2] if len(arr) >= 2 else None


def hop_yaw(traj_a: np.ndarray, traj_b: np.ndarray, d: int) -> float | None:
    """Heading of frame ``a + d`` in frame ``a``, fitted over the overlap of the two trajectories."""
    n = min(len(traj_a) - d, len(traj_b))
    if d <= 0 or n < MIN_OVERLAP:
        return None
    p = traj_a[d : d + n] - traj_a[d]
    q = traj_b[:n]
    if float(np.sum(q * q)) >= MIN_SPREAD_M2:
        cross = float(np.sum(q[:, 0] * p[:, 1] - q[:, 1] * p[:, 0]))
        dot = float(np.sum(q[:, 0] * p[:, 0] + q[:, 1] * p[:, 1]))
        return math.atan2(cross, dot)
    # the car stands (nearly) still over the overlap, which then shows no rotation: take the
    # direction in which a's path arrived at frame b, or no change if it did not move at all
    for k in range(d - 1, -1, -1):
        step = traj_a[d] - traj_a[k]
        if math.hypot(*step) >= STILL_M:
            return math.atan2(step[1], step[0])
    return 0.0


def _near(target: int, lo: int, hi: int) -> Iterable[int]:
    """Frames in [lo, hi], nearest to ``target`` first (ties: the later frame)."""
    for step in range(max(target - lo, hi - target) + 1):
        for c in (target + step, target - step) if step else (target,):
            if lo <= c <= hi:
                yield c


@dataclass(frozen=True)
class Reconstruction:
    past_xy: np.ndarray  # 16 x 2, t = -3.75 ... 0 s
    future_xy: np.ndarray  # 20 x 2, t = 0.25 ... 5 s
    anchors: tuple[int, ...]  # the frames whose trajectories were chained, for provenance


class ChainError(ValueError):
    """The trajectories around a frame cannot be chained; the message says which frames failed."""


def reconstruct(trajectories: Mapping[int, np.ndarray], t: int, n_frames: int) -> Reconstruction:
    """Past and future of frame ``t`` in its own ego frame. Raises :class:`ChainError`."""
    first, last = t - PAST_FRAMES, t + FUTURE_FRAMES
    if first < 0 or last > n_frames - 1:
        raise ChainError(f"needs frames {first} ... {last}, the clip has 0 ... {n_frames - 1}")
    if t not in trajectories:
        raise ChainError(f"frame {t} has no usable trajectory")

    # forward: anchors t = c0 < c1 < ... until the last one's trajectory reaches t + 100
    fwd: list[tuple[int, Pose]] = [(t, (0.0, 0.0, 0.0))]
    while fwd[-1][0] + len(trajectories[fwd[-1][0]]) - 1 < last:
        a, pose_a = fwd[-1]
        traj_a = trajectories[a]
        found = None
        for b in _near(a + HOP, a + 1, min(a + len(traj_a) - MIN_OVERLAP, n_frames - 1)):
            if b in trajectories and (yaw := hop_yaw(traj_a, trajectories[b], b - a)) is not None:
                x, y = traj_a[b - a]
                found = b, compose(pose_a, x, y, yaw)
                break
        if found is None:
            raise ChainError(f"no frame after {a} chains to it (missing or short trajectories)")
        fwd.append(found)

    # backward: anchors t = a0 > a1 > ... until one is at or before t - 75
    bwd: list[tuple[int, Pose]] = [(t, (0.0, 0.0, 0.0))]
    while bwd[-1][0] > first:
        b, pose_b = bwd[-1]
        found = None
        target = max(b - HOP, first)
        for a in _near(target, max(0, b - (TRAJECTORY_POINTS - MIN_OVERLAP)), b - 1):
            if a not in trajectories or b - a >= len(trajectories[a]):
                continue
            traj_a = trajectories[a]
            if (yaw := hop_yaw(traj_a, trajectories[b], b - a)) is not None:
                x, y = traj_a[b - a]
                found = a, compose(pose_b, *invert(x, y, yaw))
                break
        if found is None:
            raise ChainError(f"no frame before {b} chains to it (missing or short trajectories)")
        bwd.append(found)

    def position(f: int) -> tuple[float, float]:
        # fewest hops: forward anchors ascend from t and backward ones descend from t, so the first
        # anchor whose trajectory holds frame f is the one nearest to t
        for a, pose in fwd if f >= t else bwd:
            k = f - a
            if 0 <= k < len(trajectories[a]):
                x, y, _ = compose(pose, *trajectories[a][k])
                return x, y
        raise ChainError(f"frame {f} is not covered by the chained trajectories")

    past = np.array([position(t + o) for o in PAST_OFFSETS])
    future = np.array([position(t + o) for o in FUTURE_OFFSETS])
    past[-1] = 0.0  # the current pose, exactly
    anchors = tuple(sorted({a for a, _ in fwd} | {a for a, _ in bwd}))
    return Reconstruction(past, future, anchors)
