"""The one data model every reader yields.

A :class:`Frame` carries everything the later stages need: a stable key, the image views of the
one-second window (lazily decoded), the 4 s past and 5 s future trajectories on the 4 Hz grid, the
intent, speed, scenario category, rated preference trajectories and camera calibrations.

Conventions (shared by every reader):

* ego frame at t = 0: +x forward, +y left, metres (WOD-E2E and CoVLA both use it natively);
* ``past_xy``: 16 x [x, y] at t = -3.75 ... 0 s (the last point is the origin);
* ``future_xy``: 20 x [x, y] at t = 0.25 ... 5.0 s, or ``None`` when the split has no ground truth;
* views: ``t_s`` is the image time relative to the frame (-1.0, -0.5, 0.0 for the paper's window).

Readers own their on-disk formats; nobody downstream parses them. A reader reports bad input as a
:class:`ReaderIssue` in its frame stream instead of raising, so the caller decides whether to skip
(the default) or stop (``--strict``). A frame checks all its values on construction
(``poutine_label.columns``: exact types, ranges, finiteness, image sizes), so a reader only has
to turn the ``ValueError`` of a bad frame into an issue naming its file and record.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from poutine_label.columns import (
    DEFAULT_MAX_IMAGE_PIXELS,
    FUTURE_STEPS,
    INTENTS,
    PAST_STEPS,
    check_key,
    check_motion,
    validate_frame_values,
)

if TYPE_CHECKING:
    from PIL import Image

    from poutine_label.geometry import CameraModel
    from poutine_label.images import Resize

TRAJECTORY_HZ = 4.0
PAST_TIMES_S: tuple[float, ...] = tuple(-(PAST_STEPS - 1 - i) / TRAJECTORY_HZ for i in range(PAST_STEPS))
FUTURE_TIMES_S: tuple[float, ...] = tuple((i + 1) / TRAJECTORY_HZ for i in range(FUTURE_STEPS))
IMAGE_WINDOW_S: tuple[float, ...] = (-1.0, -0.5, 0.0)


@dataclass(frozen=True, slots=True, order=True)
class FrameKey:
    """Stable identity of an annotation frame: ``<dataset>/<split>/<scenario_id>/<frame_index>``."""

    dataset: str
    split: str
    scenario_id: str
    frame_index: int

    def __post_init__(self) -> None:
        # the store's key columns' own rule (``columns.KeyPart``, ``columns.Index``), so a key that
        # exists can be stored
        check_key(self.dataset, self.split, self.scenario_id, self.frame_index)

    def __str__(self) -> str:
        return f"{self.dataset}/{self.split}/{self.scenario_id}/{self.frame_index}"

    def columns(self) -> dict[str, Any]:
        """The store's key columns (``columns.KeyColumns``) of this key."""
        return {
            "frame_key": str(self),
            "dataset": self.dataset,
            "split": self.split,
            "scenario_id": self.scenario_id,
            "frame_index": self.frame_index,
        }

    @classmethod
    def parse(cls, text: str) -> FrameKey:
        parts = text.strip().split("/")
        if len(parts) != 4 or not parts[3].isdigit():
            raise ValueError(f"not a frame key (dataset/split/scenario_id/frame_index): {text!r}")
        return cls(parts[0], parts[1], parts[2], int(parts[3]))


@runtime_checkable
class ImageSource(Protocol):
    """Lazily decodes one image. ``ref`` is a stable string the owning reader can resolve again."""

    @property
    def ref(self) -> str: ...

    def load(self, resize: Resize | None = None) -> Image.Image:
        """Decode (straight to the target size where the codec allows it) and return RGB."""
        ...


@dataclass(frozen=True, slots=True)
class View:
    """One camera image of the window: camera name, time offset and native size."""

    camera: str
    t_s: float
    width: int
    height: int
    source: ImageSource = field(compare=False, repr=False)

    @property
    def label(self) -> str:
        return f"t={self.t_s:+.1f} s, {self.camera}"

    def load(self, resize: Resize | None = None) -> Image.Image:
        return self.source.load(resize)


@dataclass(frozen=True, slots=True)
class RatedTrajectory:
    """A rater-scored future (WOD-E2E validation): 20 x [x, y] at 4 Hz and its score in [0, 10]."""

    score: float
    trajectory_xy: np.ndarray

    def __post_init__(self) -> None:
        arr = np.asarray(self.trajectory_xy, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 2 or not np.all(np.isfinite(arr)):
            raise ValueError(f"a rated trajectory must be N x 2 finite values, got shape {arr.shape}")
        object.__setattr__(self, "trajectory_xy", arr)
        object.__setattr__(self, "score", float(self.score))


@dataclass(frozen=True, slots=True)
class CameraCalibration:
    """A camera's native image size and projection model (ego-frame points to pixels)."""

    camera: str
    width: int
    height: int
    model: CameraModel

    def to_json(self) -> dict[str, Any]:
        return {"camera": self.camera, "width": self.width, "height": self.height, **self.model.to_json()}


@dataclass(slots=True)
class Frame:
    """An annotation frame. Arrays are float64; see the module docstring for the conventions."""

    key: FrameKey
    views: tuple[View, ...]
    past_xy: np.ndarray
    future_xy: np.ndarray | None
    intent: str
    speed_mps: float
    front_camera: str
    prompt_variant: str = "default"
    accel_mps2: float | None = None
    category: str | None = None
    preference: tuple[RatedTrajectory, ...] = ()
    calibrations: Mapping[str, CameraCalibration] = field(default_factory=dict)
    extras: dict[str, Any] = field(default_factory=dict)
    # Where the frame was read (file, record), so that a later stage can name it in an issue.
    origin: tuple[str, str] | None = None
    # The most pixels one view may have: the reader's limit (``Reader.max_image_pixels``), checked
    # on construction; passed by the reader, never read from the process.
    max_image_pixels: int = field(default=DEFAULT_MAX_IMAGE_PIXELS, compare=False, repr=False)

    def __post_init__(self) -> None:
        self.past_xy = _as_xy(self.past_xy, PAST_STEPS, "past_xy", self.key)
        if self.future_xy is not None:
            self.future_xy = _as_xy(self.future_xy, FUTURE_STEPS, "future_xy", self.key)
        if self.intent not in INTENTS:
            raise ValueError(f"{self.key}: intent must be one of {INTENTS}, got {self.intent!r}")
        if not self.views:
            raise ValueError(f"{self.key}: a frame needs at least one view")
        if not any(v.camera == self.front_camera and v.t_s == 0.0 for v in self.views):
            raise ValueError(f"{self.key}: no current ({self.front_camera}, t=0) view")
        # Every value, against the store's column model: what passes here cannot fail at a flush.
        validate_frame(self)

    @property
    def current_front(self) -> View:
        return next(v for v in self.views if v.camera == self.front_camera and v.t_s == 0.0)

    def where(self) -> tuple[str, str]:
        """(file, record) for an issue about this frame: its origin, else its key."""
        return self.origin if self.origin is not None else (str(self.key), "")

    def view_order(self) -> list[View]:
        """Views in prompt order: oldest first, then by the reader's camera order."""
        return sorted(self.views, key=lambda v: v.t_s)


def _as_xy(value: Any, steps: int, name: str, key: FrameKey) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (steps, 2):
        raise ValueError(f"{key}: {name} must have shape ({steps}, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{key}: {name} holds non-finite values")
    return arr


@dataclass(frozen=True, slots=True)
class ReaderIssue:
    """Bad input found by a reader: where it is and why it was skipped."""

    file: str
    record: str
    reason: str
    key: str | None = None
    # The scenario the issue belongs to, when the reader knows it and cannot list its scenarios
    # (``Reader.scenarios`` returns None): each partition then reads the whole dataset, and only
    # the owner of this scenario reports the issue. Readers that list their scenarios need not set it.
    scenario_id: str | None = None

    def __str__(self) -> str:
        where = f"{self.file} [{self.record}]" if self.record else self.file
        return f"{where}: {self.reason}"


FrameOrIssue = Frame | ReaderIssue


def xy_list(arr: np.ndarray | None) -> list[list[float]] | None:
    """JSON-friendly copy of an N x 2 array (``None`` stays ``None``)."""
    if arr is None:
        return None
    return [[float(x), float(y)] for x, y in np.asarray(arr, dtype=np.float64)]


def frame_values(frame: Frame) -> dict[str, Any]:
    """The values of a frame that the store keeps as they are (``columns.FrameValues``), as plain data:
    the part of a caption row's inputs (``pipeline.jobs``) and of :func:`frame_inputs` they share."""
    return {
        "intent": frame.intent,
        "speed_mps": float(frame.speed_mps),
        "accel_mps2": None if frame.accel_mps2 is None else float(frame.accel_mps2),
        "past": xy_list(frame.past_xy),
        "future": xy_list(frame.future_xy),
        "category": frame.category,
        "preference": [
            {"score": float(p.score), "trajectory": xy_list(p.trajectory_xy)} for p in frame.preference
        ],
        "front_camera": frame.front_camera,
    }


def calibrations_json(frame: Frame) -> dict[str, Any]:
    """The frame's camera calibrations as JSON data, by camera name (sorted)."""
    return {name: cal.to_json() for name, cal in sorted(frame.calibrations.items())}


def frame_inputs(frame: Frame) -> dict[str, Any]:
    """The prompt inputs of a frame as plain JSON data: what a trainer needs beside the caption."""
    key = frame.key.columns()
    return {
        "key": key.pop("frame_key"),
        **key,
        **frame_values(frame),
        "views": [
            {
                "camera": v.camera,
                "t_s": float(v.t_s),
                "width": v.width,
                "height": v.height,
                "ref": v.source.ref,
            }
            for v in frame.view_order()
        ],
        "calibrations": calibrations_json(frame),
    }


def validate_frame(frame: Frame, pixel_limit: int | None = None) -> None:
    """Raise ``columns.InvalidValue`` unless every value of ``frame`` fits the store and the prompt.

    ``pixel_limit`` defaults to the frame's own (``Frame.max_image_pixels``, the reader's).
    """
    check_motion(frame.speed_mps, frame.accel_mps2)  # before frame_inputs() turns them into floats
    views = [{"camera": v.camera, "t_s": v.t_s, "width": v.width, "height": v.height} for v in frame.views]
    limit = frame.max_image_pixels if pixel_limit is None else pixel_limit
    validate_frame_values(frame_inputs(frame), views, limit)
