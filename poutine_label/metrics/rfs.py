"""The WOD-E2E Rater Feedback Score (RFS), faithful to the official ``rater_feedback_utils.py``.

The challenge ranks planners by this score, and the GRPO stage trains on it, so the numbers must match
the organisers' code exactly (its golden vectors are reproduced in ``tests/test_metrics.py``). The
official code is re-expressed here, not imported, because it ships inside the ``waymo-open-dataset``
wheel with a TensorFlow dependency. Everything is promoted to float64 first: the official code follows
its inputs' dtype and differs at about the 7th decimal on float32 proto values.

The steps, for each frame (official source: ``waymo-research/waymo-open-dataset``,
``src/waymo_open_dataset/metrics/python/rater_feedback_utils.py`` at ``e378e5b``):

1. The rater set is normalised to ``default_num_of_rater_specified_trajectories`` (3) trajectories of
   ``length_seconds * frequency`` (20) waypoints: longer trajectories keep their first waypoints, shorter
   ones repeat their last waypoint; a short set repeats its last trajectory *with its label*.
2. Each rater waypoint gets a longitudinal unit vector (the displacement from the previous waypoint, the
   origin before the first) and a lateral one (rotated 90° counter-clockwise). A zero displacement
   reuses the previous waypoint's direction, and (1, 0) at the first waypoint (the ego heading).
3. At 3 s and 5 s (waypoint indices ``3 * frequency - 1`` and ``5 * frequency - 1``) the absolute
   longitudinal and lateral offsets of the prediction are divided by speed-scaled thresholds; the larger
   ratio ``n`` is the normalised distance and ``n <= 1`` is the trust region.
4. The score against rater ``p`` at a horizon is ``label_p * decay ** max(n - 1, 0)``; the best rater is
   taken per horizon, the two horizons are averaged, and a prediction that is not inside one rater's
   region at *both* horizons is floored at 4.0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

THRESHOLD_TIME_SECONDS = np.array([3, 5], dtype=np.int64)
BASE_THRESHOLDS = np.array([1.0, 1.8], dtype=np.float64)
MINIMUM_SCORE_OUTSIDE_TRUST_REGION = 4.0
LAT_LNG_THRESHOLD_MULTIPLIERS = (1.0, 4.0)
DECAY_FACTOR = 0.1
FREQUENCY_HZ = 4
LENGTH_SECONDS = 5
NUM_RATER_TRAJECTORIES = 3


@dataclass(frozen=True)
class RFSResult:
    """One frame's score, and whether the prediction is inside one rater's region at 3 s and 5 s."""

    score: float
    within_trust_region: bool


@dataclass(frozen=True)
class BatchRFSResult:
    """Scores of a batch: ``scores`` [B] (probability-weighted over candidates), per candidate [B, I]."""

    scores: np.ndarray
    candidate_scores: np.ndarray
    within_trust_region: np.ndarray


def speed_scale(init_speed: ArrayLike) -> np.ndarray:
    """Trust-region size factor: 0.5 at or below 1.4 m/s, 1.0 at or above 11 m/s, linear in between."""
    v = np.asarray(init_speed, dtype=np.float64)
    return np.clip(0.5 + 0.5 * (v - 1.4) / (11 - 1.4), 0.5, 1.0)


def lat_lng_thresholds(
    init_speed: ArrayLike, lat_lng_threshold_multipliers: tuple[float, float] = LAT_LNG_THRESHOLD_MULTIPLIERS
) -> tuple[np.ndarray, np.ndarray]:
    """Lateral and longitudinal half-widths [..., 2] of the trust region at (3 s, 5 s), in metres."""
    lat_mult, lng_mult = lat_lng_threshold_multipliers
    scale = speed_scale(init_speed)[..., None]
    return scale * (BASE_THRESHOLDS * lat_mult), scale * (BASE_THRESHOLDS * lng_mult)


def normalise_rater_set(
    trajectories: Sequence[ArrayLike],
    scores: ArrayLike,
    num_waypoints: int = FREQUENCY_HZ * LENGTH_SECONDS,
    num_trajectories: int = NUM_RATER_TRAJECTORIES,
) -> tuple[np.ndarray, np.ndarray]:
    """Truncate or pad one frame's rater set to [num_trajectories, num_waypoints, 2] and its labels.

    The official code does not handle unrated frames (labels of -1, or no trajectories), so they are
    rejected here rather than silently scored: the caller must skip them.
    """
    labels = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(trajectories) == 0:
        raise ValueError("a frame needs at least one rated trajectory (skip unrated frames)")
    if len(trajectories) != len(labels):
        raise ValueError(f"{len(trajectories)} rater trajectories but {len(labels)} scores")
    if np.any(~np.isfinite(labels)) or np.any(labels < 0):
        raise ValueError(f"rater scores must be finite and >= 0 (skip unrated frames), got {labels.tolist()}")
    fixed = []
    for traj in trajectories[:num_trajectories]:
        arr = np.asarray(traj, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0:
            raise ValueError(f"a rater trajectory must have shape [T, 2] with T >= 1, got {arr.shape}")
        if arr.shape[0] >= num_waypoints:
            arr = arr[:num_waypoints]
        else:
            arr = np.concatenate([arr, np.repeat(arr[-1:], num_waypoints - arr.shape[0], axis=0)])
        fixed.append(arr)
    labels = labels[:num_trajectories]
    missing = num_trajectories - len(fixed)
    fixed += [fixed[-1]] * missing
    labels = np.concatenate([labels, np.repeat(labels[-1:], missing)])
    return np.stack(fixed), labels


def _unit_directions(raters: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitudinal and lateral unit vectors [B, P, T, 2] along each rater trajectory.

    The official loop carries a direction forward over zero displacements; the index of the last
    non-zero displacement (a running maximum) gives the same vectors without a Python loop.
    """
    padded = np.pad(raters, ((0, 0), (0, 0), (1, 0), (0, 0)), constant_values=0)
    lng = padded[..., 1:, :] - padded[..., :-1, :]
    moving = np.linalg.norm(lng, axis=-1) != 0
    lng[..., 0, :] = np.where(moving[..., 0, None], lng[..., 0, :], np.array([1.0, 0.0]))
    moving[..., 0] = True
    steps = np.arange(lng.shape[-2])
    last_moving = np.maximum.accumulate(np.where(moving, steps, 0), axis=-1)
    lng = np.take_along_axis(lng, last_moving[..., None], axis=-2)
    lat = np.stack([lng[..., 1] * -1, lng[..., 0]], axis=-1)
    lng = lng / np.linalg.norm(lng, axis=-1, keepdims=True)
    lat = lat / np.linalg.norm(lat, axis=-1, keepdims=True)
    return lng, lat


def rater_feedback_score_batch(
    predictions: ArrayLike,
    rater_trajectories: Sequence[Sequence[ArrayLike]],
    rater_scores: Sequence[ArrayLike],
    init_speed: ArrayLike,
    probs: ArrayLike | None = None,
    *,
    lat_lng_threshold_multipliers: tuple[float, float] = LAT_LNG_THRESHOLD_MULTIPLIERS,
    decay_factor: float = DECAY_FACTOR,
    frequency: int = FREQUENCY_HZ,
    length_seconds: int = LENGTH_SECONDS,
    num_rater_trajectories: int = NUM_RATER_TRAJECTORIES,
    minimum_score_outside_trust_region: float = MINIMUM_SCORE_OUTSIDE_TRUST_REGION,
) -> BatchRFSResult:
    """RFS of a batch: predictions [B, T, 2] (one candidate) or [B, I, T, 2] with ``probs`` [B, I].

    ``rater_trajectories[b]`` is a list of [T_p, 2] arrays and ``rater_scores[b]`` their labels (0-10);
    ``init_speed`` [B] is the ego speed at t = 0 in m/s. ``T`` must equal ``frequency * length_seconds``
    and reach 5 s, as the official code requires.
    """
    pred = np.asarray(predictions, dtype=np.float64)
    if pred.ndim == 3:
        pred = pred[:, None]
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"predictions must have shape [B, T, 2] or [B, I, T, 2], got {pred.shape}")
    batch, num_cand, steps = pred.shape[:3]
    num_waypoints = length_seconds * frequency
    if steps != num_waypoints:
        raise ValueError(
            f"predictions need {num_waypoints} waypoints ({length_seconds} s at {frequency} Hz), got {steps}"
        )
    if steps < THRESHOLD_TIME_SECONDS.max() * frequency:
        raise ValueError(f"predictions must reach {THRESHOLD_TIME_SECONDS.max()} s")
    if len(rater_trajectories) != batch or len(rater_scores) != batch:
        raise ValueError("rater_trajectories and rater_scores need one entry per prediction")
    weights = np.ones((batch, num_cand)) if probs is None else np.asarray(probs, dtype=np.float64)
    speed = np.broadcast_to(np.asarray(init_speed, dtype=np.float64), (batch,))

    sets = [
        normalise_rater_set(t, s, num_waypoints, num_rater_trajectories)
        for t, s in zip(rater_trajectories, rater_scores, strict=True)
    ]
    raters = np.stack([t for t, _ in sets])  # [B, P, T, 2]
    labels = np.stack([s for _, s in sets])  # [B, P]

    horizons = THRESHOLD_TIME_SECONDS * frequency - 1
    lng_dir, lat_dir = _unit_directions(raters)
    offsets = pred[:, None, :, horizons] - raters[:, :, None, horizons]  # [B, P, I, 2, 2]
    lng_dist = np.abs(np.sum(lng_dir[:, :, None, horizons] * offsets, axis=-1))  # [B, P, I, 2]
    lat_dist = np.abs(np.sum(lat_dir[:, :, None, horizons] * offsets, axis=-1))

    lat_thr, lng_thr = lat_lng_thresholds(speed, lat_lng_threshold_multipliers)  # [B, 2]
    distance = np.maximum(lng_dist / lng_thr[:, None, None], lat_dist / lat_thr[:, None, None])
    within = np.any(np.all(distance <= 1.0, axis=3), axis=1)  # [B, I]

    pairwise = labels[..., None, None] * decay_factor ** np.maximum(distance - 1.0, 0.0)
    # best rater per horizon, then mean (annotated: np.mean of an untyped array is Any, and np.where's
    # one-argument overload would then win)
    per_candidate: np.ndarray = np.mean(np.amax(pairwise, axis=1), axis=-1)
    per_candidate = np.where(
        within, per_candidate, np.maximum(minimum_score_outside_trust_region, per_candidate)
    )
    return BatchRFSResult(np.sum(per_candidate * weights, axis=-1), per_candidate, within)


def rater_feedback_score(
    prediction: ArrayLike,
    rater_trajectories: Sequence[ArrayLike],
    rater_scores: ArrayLike,
    init_speed: float,
    *,
    lat_lng_threshold_multipliers: tuple[float, float] = LAT_LNG_THRESHOLD_MULTIPLIERS,
    decay_factor: float = DECAY_FACTOR,
    frequency: int = FREQUENCY_HZ,
    length_seconds: int = LENGTH_SECONDS,
    num_rater_trajectories: int = NUM_RATER_TRAJECTORIES,
    minimum_score_outside_trust_region: float = MINIMUM_SCORE_OUTSIDE_TRUST_REGION,
) -> RFSResult:
    """RFS of one prediction [T, 2] (20 x [x, y] at 4 Hz by default) against one frame's rater set."""
    result = rater_feedback_score_batch(
        np.asarray(prediction, dtype=np.float64)[None],
        [rater_trajectories],
        [rater_scores],
        np.array([init_speed], dtype=np.float64),
        lat_lng_threshold_multipliers=lat_lng_threshold_multipliers,
        decay_factor=decay_factor,
        frequency=frequency,
        length_seconds=length_seconds,
        num_rater_trajectories=num_rater_trajectories,
        minimum_score_outside_trust_region=minimum_score_outside_trust_region,
    )
    return RFSResult(float(result.scores[0]), bool(result.within_trust_region[0, 0]))
