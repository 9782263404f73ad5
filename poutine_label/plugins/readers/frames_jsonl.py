"""``frames-jsonl``: a generic reader for users' own data.

Folder layout (paths in records are relative to the folder)::

    ROOT/
      dataset.json     optional: {"name": "my_fleet", "front_camera": "FRONT", "prompt_variant": "default"}
      frames.jsonl     one JSON object per annotation frame
      images/...       the image files the records name (any format Pillow reads)

A frame record::

    {"split": "train", "scenario_id": "drive-0007", "frame_index": 40,
     "intent": "GO_STRAIGHT",                       # UNKNOWN | GO_STRAIGHT | GO_LEFT | GO_RIGHT
     "speed_mps": 8.4, "accel_mps2": -0.3,          # accel optional
     "category": "Pedestrian",                      # optional
     "past":   [[x, y], ...16],                      # t = -3.75 ... 0 s at 4 Hz, ego frame (+x fwd, +y left)
     "future": [[x, y], ...20] or null,              # t = 0.25 ... 5 s at 4 Hz
     "preference": [{"score": 8.0, "trajectory": [[x, y], ...20]}],   # optional
     "front_camera": "FRONT",                        # optional, else dataset.json, else "FRONT"
     "views": [{"camera": "FRONT", "t_s": 0.0, "path": "images/drive-0007/040_FRONT.jpg"}, ...],
     "calibrations": {"FRONT": {"model": "pinhole", "extrinsic": [[...]], "intrinsic": [[...]],
                                "width": 1920, "height": 1080}}}        # optional

Records are yielded in file order. Every record is checked against :class:`FrameRecord` (exact
types, ranges, finiteness; ``poutine_label.columns``) and its images' headers against the pixel
limit before it becomes a frame. A line that is not UTF-8 or not JSON, a record with a missing
image or a malformed field, and an empty file are each reported as a :class:`ReaderIssue` naming
the file, line and reason; the other lines are read as usual.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from poutine_label.columns import (
    Accel,
    FuturePoints,
    Index,
    Intent,
    KeyPart,
    Matrix,
    PastPoints,
    Pixels,
    Point,
    Score,
    Seconds,
    Speed,
    Text,
    describe,
)
from poutine_label.frames import (
    CameraCalibration,
    Frame,
    FrameKey,
    FrameOrIssue,
    RatedTrajectory,
    ReaderIssue,
    View,
)
from poutine_label.geometry import camera_from_json
from poutine_label.images import FileImage, open_image
from poutine_label.plugins import Reader
from poutine_label.plugins.options import NoOptions
from poutine_label.plugins.toolkit import Partition

FRAMES_FILE = "frames.jsonl"
META_FILE = "dataset.json"
RECENT_IMAGES = 256  # image files whose resolved path and size a reader remembers (see ``_image``)


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ViewRecord(_Record):
    camera: Text
    t_s: Seconds
    path: Annotated[str, Field(strict=True, min_length=1, max_length=4096)]
    width: Pixels | None = None
    height: Pixels | None = None


class PreferenceRecord(_Record):
    score: Score
    trajectory: Annotated[list[Point], Field(min_length=1, max_length=1_000)]


class CalibrationRecord(_Record):
    model_config = ConfigDict(extra="allow", frozen=True)  # model-specific fields travel along

    model: Text
    width: Pixels
    height: Pixels
    extrinsic: Matrix
    intrinsic: Matrix


class FrameRecord(_Record):
    """One line of ``frames.jsonl`` (see the module docstring); unknown fields are an error."""

    split: KeyPart
    scenario_id: KeyPart
    frame_index: Index
    intent: Intent = "UNKNOWN"
    speed_mps: Speed
    accel_mps2: Accel | None = None
    category: Text | None = None
    past: PastPoints
    future: FuturePoints | None = None
    preference: list[PreferenceRecord] = []
    front_camera: KeyPart | None = None
    prompt_variant: KeyPart | None = None
    views: Annotated[list[ViewRecord], Field(min_length=1, max_length=64)]
    calibrations: dict[KeyPart, CalibrationRecord] = {}


# Everything a dataset says about itself is in dataset.json and the records: no --reader-opt.
class FramesJsonlReader(Reader[NoOptions]):
    dataset_id = "frames_jsonl"
    description = "Your own data: frames.jsonl plus image files (documented layout)"

    def __init__(self, root: Path, options: Any = None) -> None:
        super().__init__(root, options)
        meta_path = self.root / META_FILE
        self.meta: dict[str, Any] = {}
        if meta_path.is_file():
            self.meta = json.loads(meta_path.read_text(encoding="utf-8"))
        self.dataset = str(self.meta.get("name", self.dataset_id))
        self.frames_path = self.root / FRAMES_FILE
        self._recent_images: OrderedDict[str, tuple[FileImage, int, int]] = OrderedDict()

    def _records(self) -> Iterator[tuple[int, dict[str, Any] | ReaderIssue]]:
        file = str(self.frames_path)
        if not self.frames_path.is_file():
            yield 0, ReaderIssue(file, "", "file not found (frames-jsonl needs ROOT/frames.jsonl)")
            return
        records = 0
        with self.frames_path.open("rb") as fh:  # bytes: one undecodable line costs that line only
            for lineno, raw in enumerate(fh, start=1):
                where = f"line {lineno}"
                try:
                    line = raw.decode("utf-8")
                except UnicodeDecodeError as exc:
                    yield (
                        lineno,
                        ReaderIssue(file, where, f"not UTF-8 text ({exc.reason} at byte {exc.start})"),
                    )
                    continue
                if not line.strip():
                    continue
                records += 1
                try:
                    record = json.loads(line)
                except (json.JSONDecodeError, RecursionError) as exc:
                    yield lineno, ReaderIssue(file, where, f"invalid JSON: {exc}")
                    continue
                if not isinstance(record, dict):
                    yield lineno, ReaderIssue(file, where, "a record must be a JSON object")
                    continue
                yield lineno, record
        if records == 0:
            yield 0, ReaderIssue(file, "", "the file holds no records: nothing to caption")

    def splits(self) -> list[str]:
        found: dict[str, None] = {}
        for _, rec in self._records():
            if isinstance(rec, dict) and isinstance(rec.get("split"), str):
                found.setdefault(rec["split"], None)
        return list(found)

    def count_frames(self, split: str | None = None) -> int | None:
        return sum(
            1
            for _, rec in self._records()
            if isinstance(rec, dict) and (split is None or rec.get("split") == split)
        )

    def scenarios(self, split: str | None = None) -> list[str] | None:
        found: dict[str, None] = {}
        for _, rec in self._records():
            if isinstance(rec, dict) and (split is None or rec.get("split") == split):
                found.setdefault(_scenario_name(rec), None)
        return list(found)

    def iter_frames(
        self, split: str | None = None, scenarios: Sequence[str] | None = None
    ) -> Iterator[FrameOrIssue]:
        part = Partition.of(scenarios)
        for lineno, rec in self._records():
            if isinstance(rec, ReaderIssue):  # a line with no readable scenario: the file's issue
                if part.owns_unscoped_issues:
                    yield rec
                continue
            if split is not None and rec.get("split") != split:
                continue
            if not part.reads(_scenario_name(rec)):
                continue  # another partition's record: its images are not even looked at
            try:
                yield self._frame(FrameRecord.model_validate(rec), lineno)
            except ValidationError as exc:
                yield self._issue(rec, lineno, describe(exc))
            except (KeyError, TypeError, ValueError, OSError) as exc:
                reason = f"missing field {exc}" if isinstance(exc, KeyError) else str(exc)
                yield self._issue(rec, lineno, reason)

    def _issue(self, rec: dict[str, Any], lineno: int, reason: str) -> ReaderIssue:
        return ReaderIssue(
            str(self.frames_path),
            f"line {lineno}",
            reason,
            key=_key_hint(self.dataset, rec),
        )

    def _frame(self, rec: FrameRecord, lineno: int) -> Frame:
        key = FrameKey(self.dataset, rec.split, rec.scenario_id, rec.frame_index)
        views = tuple(self._view(v) for v in rec.views)
        calibrations = {
            name: CameraCalibration(name, cal.width, cal.height, camera_from_json(cal.model_dump()))
            for name, cal in rec.calibrations.items()
        }
        preference = tuple(
            RatedTrajectory(p.score, np.asarray(p.trajectory, dtype=np.float64)) for p in rec.preference
        )
        return Frame(
            key=key,
            views=views,
            past_xy=np.asarray(rec.past, dtype=np.float64),
            future_xy=None if rec.future is None else np.asarray(rec.future, dtype=np.float64),
            intent=rec.intent,
            speed_mps=rec.speed_mps,
            accel_mps2=rec.accel_mps2,
            front_camera=rec.front_camera or str(self.meta.get("front_camera", "FRONT")),
            prompt_variant=rec.prompt_variant or str(self.meta.get("prompt_variant", "default")),
            category=rec.category,
            preference=preference,
            calibrations=calibrations,
            origin=(str(self.frames_path), f"line {lineno}"),
            max_image_pixels=self.max_image_pixels,
        )

    def _view(self, spec: ViewRecord) -> View:
        source, width, height = self._image(spec.path)
        if (spec.width is not None and spec.width != width) or (
            spec.height is not None and spec.height != height
        ):
            raise ValueError(
                f"image {spec.path!r} is {width} x {height} px, the record says {spec.width} x {spec.height}"
            )
        return View(camera=spec.camera, t_s=spec.t_s, width=width, height=height, source=source)

    def _image(self, ref: str) -> tuple[FileImage, int, int]:
        """The image file of ``ref`` and its header's size. Frames share files (a view that is t = 0
        of one frame and t = -1 s of the next), so the last few are remembered: each is resolved and
        its header read once per pass, not once per frame that names it."""
        found = self._recent_images.get(ref)
        if found is not None:
            self._recent_images.move_to_end(ref)
            return found
        source = self.resolve_image(ref)
        # The header is read even when the record gives a size: a declared size must not let an
        # oversized image reach the decoder, and a wrong one would mis-size the prompt.
        with open_image(source.path, max_pixels=self.max_image_pixels) as img:
            width, height = img.size
        self._recent_images[ref] = found = (source, width, height)
        if len(self._recent_images) > RECENT_IMAGES:
            self._recent_images.popitem(last=False)
        return found

    def resolve_image(self, ref: str) -> FileImage:
        path = (self.root / ref).resolve()
        if not path.is_relative_to(self.root.resolve()):
            raise ValueError(f"image path {ref!r} leaves the dataset folder")
        if not path.is_file():
            raise FileNotFoundError(f"image {ref!r} not found under {self.root}")
        return FileImage(path, ref, self.max_image_pixels)


def _scenario_name(rec: dict[str, Any]) -> str:
    return str(rec.get("scenario_id"))


def _key_hint(dataset: str, rec: dict[str, Any]) -> str | None:
    """The record's frame key when its key fields are well-formed (exactly: no coercion)."""
    try:
        return str(FrameKey(dataset, rec["split"], rec["scenario_id"], rec["frame_index"]))
    except (KeyError, TypeError, ValueError):
        return None
