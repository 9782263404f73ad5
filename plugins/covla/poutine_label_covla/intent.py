"""The route command CoVLA does not have, derived from the known future (GO_STRAIGHT/LEFT/RIGHT).

CoVLA records no navigation command, while the annotation prompt states one. This plugin derives
it from the reconstructed 5 s future, and the command is therefore *derived*, not recorded:

1. the travel over the 5 s (the length of the polyline origin -> 20 future points) is under
   :data:`MIN_TRAVEL_M` (2 m): the car (nearly) stands still, its heading says nothing -> GO_STRAIGHT;
2. otherwise the final heading ``psi`` is the direction of the last 0.25 s segment of the future that
   is at least :data:`MIN_SEGMENT_M` (0.1 m) long, unwrapped along the segments from the current
   heading 0 (so a car that stops before 5 s keeps the direction it stopped in, and a U-turn is
   +/- pi plus, not a wrapped small angle);
3. ``psi > +threshold`` -> GO_LEFT (+y is left), ``psi < -threshold`` -> GO_RIGHT, else GO_STRAIGHT.

The threshold defaults to 0.35 rad (20 degrees; ``--reader-opt turn_threshold_rad=...``). It sits
between what following the road does and what a turn does over 5 s: a lane change ends nearly
parallel to the lane (its largest heading is ~0.1 rad), and a 300 m radius bend at 15 m/s turns
75 m / 300 m = 0.25 rad, while an intersection turn reaches ~1.57 rad and a slow right-angle turn
passes 20 degrees within its first couple of seconds. Lateral offset alone is not used: it would
call lane changes turns.
"""

from __future__ import annotations

import numpy as np

TURN_THRESHOLD_RAD = 0.35
MIN_TRAVEL_M = 2.0
MIN_SEGMENT_M = 0.1


def final_heading(future_xy: np.ndarray) -> float | None:
    """Heading (rad, +left) at the end of the future; ``None`` if the car moves less than 2 m."""
    pts = np.vstack([[0.0, 0.0], np.asarray(future_xy, dtype=np.float64)])
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    if float(length.sum()) < MIN_TRAVEL_M:
        return None
    directions = np.arctan2(seg[:, 1], seg[:, 0])[length >= MIN_SEGMENT_M]
    return float(np.unwrap(np.concatenate([[0.0], directions]))[-1])


def derive_intent(future_xy: np.ndarray, threshold_rad: float = TURN_THRESHOLD_RAD) -> str:
    """GO_LEFT / GO_RIGHT / GO_STRAIGHT by the rule in the module docstring."""
    psi = final_heading(future_xy)
    if psi is None:
        return "GO_STRAIGHT"
    if psi > threshold_rad:
        return "GO_LEFT"
    if psi < -threshold_rad:
        return "GO_RIGHT"
    return "GO_STRAIGHT"
