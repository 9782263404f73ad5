"""Audit rules: does a caption agree with the inputs it was asked to explain?

The paper keeps its machine captions without post-hoc checks. Every rule here is a pure function
of one caption row (the store's columns ``past``, ``future``, ``speed_mps``, ``intent``,
``explanation``, ``yes_classes``, ``speed``, ``command``) and returns a :class:`Check`: ``pass``,
``flag`` (with a detail naming what was measured and what the caption said) or ``skip`` (the rule
cannot decide, e.g. the label is ``other``). Rules flag clear contradictions only: each label is
accepted within a margin around the threshold that would pick it, so a borderline trajectory
never flags a reasonable caption.

Measurements (ego frame at t = 0, +x forward, +y left; future at 4 Hz, t = 0.25 ... 5 s):

* ``v0``: the recorded ``speed_mps`` (the last past step's speed when it is missing);
  ``v_end``: the path length covered in the last second of the future (t = 4 ... 5 s);
  one-second window speeds ``w_0 .. w_4`` along the future;
* ``heading_end``: the unwrapped direction of travel over the last second (+ = left);
* ``lateral``: the end point's lateral offset beyond what a turn by ``heading_end`` can explain:
  a path that turns by ``h`` ends between ``0`` (a late turn) and ``x_end * tan(h)`` (an early
  one) to the side; ``lateral`` is ``y_end``'s distance outside that interval (so a curving road
  is not a lane change, and on a straight road it is ``y_end``);
* stopped: less than ``STOPPED_PATH_M`` of travel in 5 s; reversing: the first move points
  backwards and the end point is more than ``REVERSE_M`` behind the start (a U-turn that ends
  behind the start is not reversing).

Rules and thresholds (the table in docs/audit.md, "Rules", is this list):

=================  ========  ====================================================================
rule               severity  flags when
=================  ========  ====================================================================
``speed``          error     ``accelerate``/``decelerate`` is chosen although the speed changed
                             by less than half the threshold (``SPEED_DELTA_MPS`` / 2 and
                             ``SPEED_REL`` / 2), or ``keep`` although it changed by more than
                             ``SPEED_DELTA_MPS`` (1.0 m/s) and ``SPEED_REL`` (15 %). A dip (or
                             peak) of the window speeds below (above) both ends by the same
                             margins also supports ``decelerate`` (``accelerate``); when stopped
                             throughout, ``keep`` and ``decelerate`` both fit
``command``        error     a turn although ``|heading_end|`` <= ``TURN_MIN_RAD`` (0.175 rad);
                             ``straight``/``lane_follow`` although ``|heading_end|`` >
                             ``TURN_RAD`` (0.35 rad) or ``|lateral|`` > ``LANE_CHANGE_M`` (2.5 m);
                             a lane change although ``y_end`` is not beyond
                             ``LANE_CHANGE_MIN_M`` (1.25 m) on its side or ``|heading_end|`` >
                             ``TURN_RAD``; ``reverse`` without backwards motion,
                             or anything else with it; ``yield`` without deceleration, a stop or
                             an end speed below ``YIELD_SLOW_MPS``. When stopped: ``yield``,
                             ``straight``, ``lane_follow`` (and the turn the intent names) fit
``unmarked_class`` error     the explanation mentions a class marked "no" (lexicon in
                             :mod:`poutine_label.audit.lexicon`; negated mentions do not count)
``missing_class``  error     a class marked "yes" is not mentioned at least once
``length``         warning   the explanation has fewer than ``MIN_WORDS`` (50) or more than
                             ``MAX_WORDS`` (150) words (the prompt asks for about 100)
``other``          warning   ``speed`` or ``command`` is ``other`` (the prompt: "sparingly")
=================  ========  ====================================================================

``RULES_HASH`` covers the rules version, every threshold and the lexicon: captions audited under
another hash count as not audited (``poutine-label inspect audit`` re-audits them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np

from poutine_label.audit.lexicon import VEHICLE_CLASSES, find_mentions, lexicon_json
from poutine_label.hashing import content_hash
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES

RULES_VERSION = 1

STEP_S = 0.25  # the 4 Hz trajectory grid
MIN_SEGMENT_M = 0.05  # shorter 0.25 s steps carry no direction
SPEED_DELTA_MPS = 1.0
SPEED_REL = 0.15
SPEED_FLOOR_MPS = 1.0  # relative changes are taken against at least this speed
STOPPED_MPS = 0.5
STOPPED_PATH_M = 2.0
REVERSE_M = 1.0
TURN_RAD = 0.35
TURN_MIN_RAD = 0.175
LANE_CHANGE_M = 2.5
LANE_CHANGE_MIN_M = 1.25
YIELD_SLOW_MPS = 2.0
MIN_WORDS = 50
MAX_WORDS = 150

THRESHOLDS: dict[str, float] = {
    "SPEED_DELTA_MPS": SPEED_DELTA_MPS,
    "SPEED_REL": SPEED_REL,
    "SPEED_FLOOR_MPS": SPEED_FLOOR_MPS,
    "STOPPED_MPS": STOPPED_MPS,
    "STOPPED_PATH_M": STOPPED_PATH_M,
    "REVERSE_M": REVERSE_M,
    "TURN_RAD": TURN_RAD,
    "TURN_MIN_RAD": TURN_MIN_RAD,
    "LANE_CHANGE_M": LANE_CHANGE_M,
    "LANE_CHANGE_MIN_M": LANE_CHANGE_MIN_M,
    "YIELD_SLOW_MPS": YIELD_SLOW_MPS,
    "MIN_WORDS": MIN_WORDS,
    "MAX_WORDS": MAX_WORDS,
}
RULES: tuple[str, ...] = ("speed", "command", "unmarked_class", "missing_class", "length", "other")
SEVERITY: dict[str, str] = {
    "speed": "error",
    "command": "error",
    "unmarked_class": "error",
    "missing_class": "error",
    "length": "warning",
    "other": "warning",
}
RULES_HASH = content_hash({"version": RULES_VERSION, "thresholds": THRESHOLDS, "lexicon": lexicon_json()})

Status = Literal["pass", "flag", "skip"]


@dataclass(frozen=True)
class Check:
    """The outcome of one rule on one caption."""

    rule: str
    status: Status
    detail: str = ""
    evidence: dict[str, Any] = field(default_factory=dict)

    @property
    def severity(self) -> str:
        return SEVERITY[self.rule]

    @property
    def flagged(self) -> bool:
        return self.status == "flag"


# ----------------------------------------------------------------------------------- measurements
@dataclass(frozen=True)
class Motion:
    """What the expert future does, measured once for the speed and command rules."""

    v0: float
    v_end: float
    windows: tuple[float, ...]  # mean speed of each second of the future
    x_end: float
    y_end: float
    heading_end: float | None  # None when the ego does not move enough to tell
    lateral: float | None
    path_m: float
    starts_backwards: bool = False  # the first move points behind the ego

    @property
    def stopped(self) -> bool:
        return self.path_m < STOPPED_PATH_M

    @property
    def reversing(self) -> bool:
        return self.starts_backwards and self.x_end < -REVERSE_M

    def speed_change(self, a: float, b: float) -> tuple[float, float]:
        """Absolute and relative change from speed ``a`` to ``b``."""
        return b - a, (b - a) / max(a, SPEED_FLOOR_MPS)

    def to_json(self) -> dict[str, Any]:
        return dict(self.json_fields)

    @cached_property
    def json_fields(self) -> dict[str, Any]:
        """What :meth:`to_json` returns, rounded once per motion (not to be modified)."""

        def r(v: float | None) -> float | None:
            return None if v is None else round(float(v), 3)

        return {
            "v0_mps": r(self.v0),
            "v_end_mps": r(self.v_end),
            "window_speeds_mps": [r(w) for w in self.windows],
            "x_end_m": r(self.x_end),
            "y_end_m": r(self.y_end),
            "heading_end_rad": r(self.heading_end),
            "lateral_m": r(self.lateral),
            "path_m": r(self.path_m),
        }


def measure(row: Mapping[str, Any]) -> Motion | None:
    """The motion of a caption's expert future; None when there is no (valid) future."""
    future = row.get("future")
    if future is None:
        return None
    fut = np.asarray(future, dtype=np.float64).reshape(-1, 2)
    if len(fut) < 8 or len(fut) % 4 or not np.all(np.isfinite(fut)):
        return None
    pts = np.vstack([[0.0, 0.0], fut])
    seg = np.diff(pts, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    windows = tuple(float(w) for w in seg_len.reshape(-1, 4).sum(axis=1))  # 4 steps = 1 s
    speed = row.get("speed_mps")
    if speed is None or not math.isfinite(float(speed)):
        past = np.asarray(row.get("past") or [[0.0, 0.0], [0.0, 0.0]], dtype=np.float64).reshape(-1, 2)
        speed = float(np.hypot(*(past[-1] - past[-2]))) / STEP_S
    heading = _heading_end(seg, seg_len)
    moving = seg_len >= MIN_SEGMENT_M
    x_end, y_end = float(fut[-1, 0]), float(fut[-1, 1])
    lateral = None
    if heading is not None and abs(heading) < math.pi / 2:
        lo, hi = sorted((0.0, max(x_end, 0.0) * math.tan(heading)))  # where a turn by h can end
        lateral = y_end - hi if y_end > hi else y_end - lo if y_end < lo else 0.0
    return Motion(
        v0=abs(float(speed)),
        v_end=windows[-1],
        windows=windows,
        x_end=x_end,
        y_end=y_end,
        heading_end=heading,
        lateral=lateral,
        path_m=float(seg_len.sum()),
        starts_backwards=bool(moving.any() and seg[np.argmax(moving), 0] < 0),
    )


def _heading_end(seg: np.ndarray, seg_len: np.ndarray) -> float | None:
    """Direction of travel over the last second, unwrapped from the start (a U-turn is ~ +-pi)."""
    moving = seg_len >= MIN_SEGMENT_M
    if moving.sum() < 2 or seg_len.sum() < STOPPED_PATH_M:
        return None
    angles = np.unwrap(np.arctan2(seg[moving, 1], seg[moving, 0]))
    return float(np.mean(angles[-4:]))


# ----------------------------------------------------------------------------------- trajectory rules
def _weak(delta: float, rel: float, sign: int) -> bool:
    return sign * delta > SPEED_DELTA_MPS / 2 and sign * rel > SPEED_REL / 2


def _clear(delta: float, rel: float, sign: int) -> bool:
    return sign * delta > SPEED_DELTA_MPS and sign * rel > SPEED_REL


def speed_fits(m: Motion) -> tuple[set[str], str]:
    """Speed labels the trajectory supports, and the one the thresholds pick."""
    if m.v0 < STOPPED_MPS and max(m.windows) < STOPPED_MPS:
        return {"keep", "decelerate"}, "keep"
    delta, rel = m.speed_change(m.v0, m.v_end)
    fits: set[str] = set()
    expected = "keep"
    for label, sign in (("accelerate", 1), ("decelerate", -1)):
        if _clear(delta, rel, sign):
            expected = label
            fits.add(label)
        elif _weak(delta, rel, sign):
            fits |= {label, "keep"}
    low, high = min(m.v0, m.v_end), max(m.v0, m.v_end)
    if _clear(*m.speed_change(low, min(m.windows)), -1):
        fits.add("decelerate")  # slows down, then picks up again
    if _clear(*m.speed_change(high, max(m.windows)), 1):
        fits.add("accelerate")
    if expected == "keep":
        fits.add("keep")
    return fits, expected


_MEASURE: Any = object()  # "not measured yet": None already means "no valid future"


def _label_check(
    rule: str, label: Any, m: Motion | None, fits_expected: tuple[set[str], str]
) -> tuple[Check | None, dict[str, Any]]:
    """The shared part of the speed and command rules: skip, pass, or (None, evidence) to flag."""
    if m is None:
        return Check(rule, "skip", "no future trajectory"), {}
    if label == "other":
        return Check(rule, "skip", f"{rule} is 'other' (see the other rule)", m.to_json()), {}
    fits, expected = fits_expected
    evidence = {**m.to_json(), "expected": expected, "fits": sorted(fits)}
    if label in fits:
        return Check(rule, "pass", "", evidence), evidence
    return None, evidence


def check_speed(row: Mapping[str, Any], m: Motion | None = _MEASURE) -> Check:
    m = measure(row) if m is _MEASURE else m
    label = row.get("speed")
    done, evidence = _label_check("speed", label, m, speed_fits(m) if m is not None else (set(), ""))
    if done is not None:
        return done
    assert m is not None  # _label_check skips a missing future
    expected = evidence["expected"]
    delta, rel = m.speed_change(m.v0, m.v_end)
    return Check(
        "speed",
        "flag",
        f"speed is {label!r} but the expert goes from {m.v0:.1f} to {m.v_end:.1f} m/s "
        f"({delta:+.1f} m/s, {rel:+.0%}) over 5 s: expected {expected!r}",
        evidence,
    )


def command_fits(m: Motion, intent: str | None = None) -> tuple[set[str], str]:
    """Command labels the trajectory supports, and the one the thresholds pick."""
    if m.reversing:
        return {"reverse"}, "reverse"
    slowing = any(_weak(*m.speed_change(m.v0, w), -1) for w in m.windows)
    yield_ok = m.stopped or slowing or m.v_end < YIELD_SLOW_MPS
    if m.stopped or m.heading_end is None:
        fits = {"yield", "straight", "lane_follow"}
        fits |= {"left_turn"} if intent == "GO_LEFT" else set()
        fits |= {"right_turn"} if intent == "GO_RIGHT" else set()
        return fits, "yield"
    h, lat = m.heading_end, m.lateral
    fits = set()
    if h > TURN_MIN_RAD:
        fits.add("left_turn")
    if h < -TURN_MIN_RAD:
        fits.add("right_turn")
    if abs(h) <= TURN_RAD and (lat is None or abs(lat) <= LANE_CHANGE_M):
        fits |= {"straight", "lane_follow"}
    if abs(h) <= TURN_RAD and m.y_end > LANE_CHANGE_MIN_M:
        fits.add("lane_change_left")
    if abs(h) <= TURN_RAD and m.y_end < -LANE_CHANGE_MIN_M:
        fits.add("lane_change_right")
    if yield_ok:
        fits.add("yield")
    if h > TURN_RAD:
        expected = "left_turn"
    elif h < -TURN_RAD:
        expected = "right_turn"
    elif lat is not None and lat > LANE_CHANGE_M:
        expected = "lane_change_left"
    elif lat is not None and lat < -LANE_CHANGE_M:
        expected = "lane_change_right"
    else:
        expected = "lane_follow"
    return fits, expected


def check_command(row: Mapping[str, Any], m: Motion | None = _MEASURE) -> Check:
    m = measure(row) if m is _MEASURE else m
    label = row.get("command")
    fits_expected = command_fits(m, row.get("intent")) if m is not None else (set(), "")
    done, evidence = _label_check("command", label, m, fits_expected)
    if done is not None:
        return done
    assert m is not None  # _label_check skips a missing future
    expected = evidence["expected"]
    what = (
        "moves backwards"
        if m.reversing
        else "is nearly stopped"
        if m.stopped or m.heading_end is None
        else f"ends with heading {m.heading_end:+.2f} rad and lateral offset {m.lateral or 0.0:+.1f} m"
    )
    return Check(
        "command",
        "flag",
        f"command is {label!r} but the expert future {what} "
        f"({m.x_end:.1f} m ahead, {m.y_end:+.1f} m left): expected {expected!r}",
        evidence,
    )


# ----------------------------------------------------------------------------------- text rules
def yes_classes(row: Mapping[str, Any]) -> list[str]:
    listed = row.get("yes_classes")
    if listed is not None:
        return [str(c) for c in listed]
    return [c for c in CRITICAL_OBJECT_CLASSES if row.get(f"critical_{c}")]


def check_classes(row: Mapping[str, Any]) -> tuple[Check, Check]:
    """``unmarked_class`` and ``missing_class`` from one pass over the explanation."""
    yes = set(yes_classes(row))
    mentions = [m for m in find_mentions(row.get("explanation") or "") if m.classes and not m.negated]
    unmarked: dict[str, list[str]] = {}
    described: set[str] = set()
    for mention in mentions:
        allowed = set(mention.classes) | (set(VEHICLE_CLASSES) if mention.generic_vehicle else set())
        described |= set(mention.classes) & yes
        if not allowed & yes:
            for cls in mention.classes:
                unmarked.setdefault(cls, []).append(mention.text.lower())
    missing = sorted(yes - described, key=CRITICAL_OBJECT_CLASSES.index)
    words = {cls: sorted(set(ws)) for cls, ws in unmarked.items()}
    if words:
        listed = "; ".join(f"{cls} ({', '.join(ws)})" for cls, ws in words.items())
        first = Check("unmarked_class", "flag", f"mentions classes marked 'no': {listed}", {"words": words})
    else:
        first = Check("unmarked_class", "pass")
    if missing:
        second = Check(
            "missing_class",
            "flag",
            f"classes marked 'yes' but never mentioned: {', '.join(missing)}",
            {"missing": missing},
        )
    else:
        second = Check("missing_class", "pass")
    return first, second


def word_count(text: str) -> int:
    return len((text or "").split())


def check_length(row: Mapping[str, Any]) -> Check:
    words = word_count(row.get("explanation") or "")
    evidence = {"words": words, "min": MIN_WORDS, "max": MAX_WORDS}
    if MIN_WORDS <= words <= MAX_WORDS:
        return Check("length", "pass", "", evidence)
    side = "fewer" if words < MIN_WORDS else "more"
    bound = MIN_WORDS if words < MIN_WORDS else MAX_WORDS
    return Check(
        "length",
        "flag",
        f"explanation has {words} words, {side} than {bound} (the prompt asks for about 100)",
        evidence,
    )


def check_other(row: Mapping[str, Any], m: Motion | None = _MEASURE) -> Check:
    used = [k for k in ("speed", "command") if row.get(k) == "other"]
    if not used:
        return Check("other", "pass")
    m = measure(row) if m is _MEASURE else m
    expected = {}
    if m is not None:
        expected = {"speed": speed_fits(m)[1], "command": command_fits(m, row.get("intent"))[1]}
    hint = ", ".join(f"{k} looks like {expected[k]!r}" for k in used if k in expected)
    return Check(
        "other",
        "flag",
        f"{' and '.join(used)} {'is' if len(used) == 1 else 'are'} 'other'" + (f" ({hint})" if hint else ""),
        {"labels": used, "expected": expected},
    )


# the captions columns the rules read (inspect audit selects them)
AUDIT_COLUMNS = (
    "caption_id",
    "frame_key",
    "dataset",
    "split",
    "past",
    "future",
    "speed_mps",
    "intent",
    "explanation",
    "yes_classes",
    "speed",
    "command",
)


def audit_caption(row: Mapping[str, Any]) -> list[Check]:
    """Every rule's outcome for one caption row, in :data:`RULES` order."""
    return checks_given(row, measure(row))  # measured once per caption: three rules read the motion


def checks_given(row: Mapping[str, Any], m: Motion | None) -> list[Check]:
    """Every rule's outcome for one caption row whose trajectories measure ``m``, in :data:`RULES` order."""
    unmarked, missing = check_classes(row)
    return [
        check_speed(row, m),
        check_command(row, m),
        unmarked,
        missing,
        check_length(row),
        check_other(row, m),
    ]


def flags_of(row: Mapping[str, Any]) -> list[Check]:
    """Only the rules that flag (``Flag(rule, severity, detail)`` in the issue's words)."""
    return [c for c in audit_caption(row) if c.flagged]
