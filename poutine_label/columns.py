"""The values a frame puts in the store, as Pydantic models from which the store's Arrow schema derives.

One model, two uses:

* :func:`check_motion` and :func:`validate_frame_values` (called by every
  :class:`~poutine_label.frames.Frame` on construction, through ``frames.validate_frame``, so by
  every reader) and :func:`validate_job_columns` (called by the feeder once the images are
  prepared) check a frame *completely* before it reaches an engine: exact types (``1.7``, ``True``
  or ``"7"`` are not a frame index), ranges (a frame index fits the store's int32 column, a
  speed is at most :data:`MAX_SPEED_MPS`), finiteness (no NaN or infinity anywhere), text that is
  valid Unicode, image sizes within the pixel limit;
* ``poutine_label.store.tables`` builds the key and input columns of its Arrow schemas from the
  same models (:func:`arrow_fields`), so a value that passed validation converts to its column:
  nothing can fail later at a flush, after the GPU time was spent.

The limits are physical, generous and documented (docs/datasets.md, "Bad input"): a value beyond them is a
corrupt record, not a fast car.

This is the lowest floor: it imports nothing of the package, so ``frames``, ``images`` and the
store build on it (the frame key's pattern and the intents are defined here, once).
"""

from __future__ import annotations

import types
import typing
from collections.abc import Iterable, Mapping
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import numpy as np
import pyarrow as pa
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

INT32_MAX = 2**31 - 1
MAX_COORDINATE_M = 1_000.0  # a 5 s future at 200 m/s
MAX_SPEED_MPS = 100.0  # 360 km/h
MAX_ACCEL_MPS2 = 100.0
MAX_WINDOW_S = 60.0  # image times relative to the frame
MAX_SIDE_PX = 65_535
MAX_TEXT_CHARS = 10_000
# The largest image (width x height) a reader or decoder accepts by default: bigger is a
# decompression bomb or a wrong header, refused with a named reason. A reader holds its own limit
# (``ReaderOptions.max_image_pixels``, ``--max-image-pixels``) and passes it: no process-wide one.
# 8K video is 33 MP.
DEFAULT_MAX_IMAGE_PIXELS = 50_000_000
# A frame key's dataset, split and scenario id (``frames.FrameKey`` checks both on construction).
KEY_PATTERN = r"^[A-Za-z0-9_.\-]+$"
MAX_KEY_PART_CHARS = 200
# The 4 Hz trajectories: 16 past points (t = -3.75 ... 0 s) and 20 future ones (0.25 ... 5.0 s).
PAST_STEPS = 16
FUTURE_STEPS = 20
IntentName = Literal["UNKNOWN", "GO_STRAIGHT", "GO_LEFT", "GO_RIGHT"]
INTENTS: tuple[str, ...] = get_args(IntentName)


class Arrow:
    """Annotation metadata: the Arrow type of a scalar column."""

    def __init__(self, type_: pa.DataType) -> None:
        self.type = type_


def _unicode(value: str) -> str:
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("text holds a lone surrogate (not valid Unicode)") from None
    return value


Text = Annotated[
    str, Field(strict=True, max_length=MAX_TEXT_CHARS), AfterValidator(_unicode), Arrow(pa.string())
]
LongText = Annotated[str, Field(strict=True), AfterValidator(_unicode), Arrow(pa.string())]
KeyPart = Annotated[
    str, Field(strict=True, pattern=KEY_PATTERN, max_length=MAX_KEY_PART_CHARS), Arrow(pa.string())
]
Index = Annotated[int, Field(strict=True, ge=0, le=INT32_MAX), Arrow(pa.int32())]
Pixels = Annotated[int, Field(strict=True, ge=1, le=MAX_SIDE_PX), Arrow(pa.int32())]
Count = Annotated[int, Field(strict=True, ge=0, le=INT32_MAX), Arrow(pa.int32())]


def _finite(low: float, high: float) -> Any:
    """The constraints of a finite float in [low, high]. Each alias below spells out its ``Annotated[...]``
    (rather than this function returning it) so that type checkers read the alias as a type."""
    return Field(strict=True, allow_inf_nan=False, ge=low, le=high)


_FLOAT64 = Arrow(pa.float64())
Metres = Annotated[float, _finite(-MAX_COORDINATE_M, MAX_COORDINATE_M), _FLOAT64]
Speed = Annotated[float, _finite(-MAX_SPEED_MPS, MAX_SPEED_MPS), _FLOAT64]
Accel = Annotated[float, _finite(-MAX_ACCEL_MPS2, MAX_ACCEL_MPS2), _FLOAT64]
Seconds = Annotated[float, _finite(-MAX_WINDOW_S, MAX_WINDOW_S), _FLOAT64]
Score = Annotated[float, _finite(0.0, 10.0), _FLOAT64]
Number = Annotated[float, Field(strict=True, allow_inf_nan=False), Arrow(pa.float64())]
# An [x, y] point: Arrow's fixed-size list of two float64.
Point = Annotated[tuple[Metres, Metres], Arrow(pa.list_(pa.float64(), 2))]
Trajectory = Annotated[list[Point], Field(min_length=1, max_length=1_000)]
PastPoints = Annotated[list[Point], Field(min_length=PAST_STEPS, max_length=PAST_STEPS)]
FuturePoints = Annotated[list[Point], Field(min_length=FUTURE_STEPS, max_length=FUTURE_STEPS)]
Intent = Annotated[IntentName, Arrow(pa.string())]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# ---------------------------------------------------------------------------------- the store's columns
class KeyColumns(_Strict):
    frame_key: Text
    dataset: KeyPart
    split: KeyPart
    scenario_id: KeyPart
    frame_index: Index


class PreferenceColumns(_Strict):
    score: Score
    trajectory: Trajectory


class ImageColumns(_Strict):
    camera: Text
    t_s: Seconds
    ref: LongText
    native_width: Pixels
    native_height: Pixels
    width: Pixels
    height: Pixels
    tokens: Count


class FrameValues(_Strict):
    """The inputs a frame has before its images are prepared (checked at construction)."""

    intent: Intent
    speed_mps: Speed
    accel_mps2: Accel | None
    category: Text | None
    past: PastPoints
    future: FuturePoints | None
    preference: list[PreferenceColumns]
    front_camera: Text


class InputColumns(FrameValues):
    """The prompt inputs a caption row stores (``FrameValues`` plus the prepared images)."""

    images: Annotated[list[ImageColumns], Field(min_length=1)]
    calibrations_json: LongText


# ---------------------------------------------------------------------------------- frame-only checks
Matrix = list[Number] | list[list[Number]]


class ViewValues(_Strict):
    camera: Text
    t_s: Seconds
    width: Pixels
    height: Pixels


class CalibrationValues(_Strict):
    model_config = ConfigDict(extra="allow", frozen=True)

    camera: Text
    width: Pixels
    height: Pixels
    model: Text
    extrinsic: Matrix
    intrinsic: Matrix


# ---------------------------------------------------------------------------------- validation
class InvalidValue(ValueError):
    """A value that cannot be stored or shown to a model; the message names the field and the reason."""


_KEY_PART = TypeAdapter(KeyPart)
_INDEX = TypeAdapter(Index)


def check_key(dataset: Any, split: Any, scenario_id: Any, frame_index: Any) -> None:
    """Raise :class:`InvalidValue` unless the parts of a frame key fit the store's key columns
    (``frames.FrameKey`` checks itself with this on construction: one rule for both)."""
    for name, value in (("dataset", dataset), ("split", split), ("scenario_id", scenario_id)):
        try:
            _KEY_PART.validate_python(value)
        except ValidationError:
            raise InvalidValue(
                f"FrameKey.{name} must match [A-Za-z0-9_.-]+ (at most {MAX_KEY_PART_CHARS} characters),"
                f" got {repr(value)[:100]}"
            ) from None
    try:
        _INDEX.validate_python(frame_index)
    except ValidationError:
        raise InvalidValue(
            f"FrameKey.frame_index must be an int in [0, {INT32_MAX}], got {frame_index!r}"
        ) from None


def describe(exc: ValidationError, limit: int = 3) -> str:
    """One line from a Pydantic error: ``field.path: reason (got value)`` for the first few errors."""
    parts = []
    errors = exc.errors(include_url=False)
    for err in errors[:limit]:
        loc = ".".join(str(p) for p in err["loc"]) or "record"
        got = repr(err.get("input"))
        if len(got) > 60:
            got = got[:57] + "..."
        parts.append(f"{loc}: {err['msg']} (got {got})")
    more = f" (+{len(errors) - limit} more)" if len(errors) > limit else ""
    return "; ".join(parts) + more


def _check(model: type[BaseModel], data: Mapping[str, Any], what: str) -> None:
    try:
        model.model_validate(data)
    except ValidationError as exc:
        raise InvalidValue(f"{what}: {describe(exc)}") from None


def check_pixels(width: int, height: int, limit: int, what: str = "image") -> None:
    """Refuse an image over ``limit`` pixels (a decompression bomb, or a wrong header)."""
    if width * height > limit:
        raise InvalidValue(
            f"{what} is {width} x {height} px = {width * height:,} px, over the limit of {limit:,} px "
            "(--max-image-pixels)"
        )


_SPEED = TypeAdapter(Speed)
_ACCEL = TypeAdapter(Accel | None)


def _number(value: Any) -> Any:
    """A NumPy or Python number as a float; anything else unchanged (validation then names it)."""
    if isinstance(value, bool):
        return value
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    return value


def check_motion(speed_mps: Any, accel_mps2: Any) -> None:
    """Raise :class:`InvalidValue` unless the speed and acceleration a reader gave are numbers in range.

    Checked before anything turns them into floats (``float("7")`` or ``float(True)`` would pass).
    """
    for name, value, adapter in (
        ("speed_mps", speed_mps, _SPEED),
        ("accel_mps2", accel_mps2, _ACCEL),
    ):
        try:
            adapter.validate_python(_number(value))
        except ValidationError as exc:
            raise InvalidValue(f"values: {name}: {exc.errors()[0]['msg']} (got {value!r})") from None


def validate_frame_values(
    inputs: Mapping[str, Any], views: Iterable[Mapping[str, Any]], pixel_limit: int
) -> None:
    """Raise :class:`InvalidValue` unless a frame's values fit the store and the prompt.

    ``inputs`` is the frame as plain data (``poutine_label.frames.frame_inputs``); ``views`` are the
    views' camera, ``t_s``, width and height as the reader gave them; ``pixel_limit`` is the most
    pixels one view may have (``--max-image-pixels``).
    """
    _check(
        KeyColumns,
        {"frame_key": inputs["key"], **{k: inputs[k] for k in KeyColumns.model_fields if k != "frame_key"}},
        "key",
    )
    _check(FrameValues, {k: inputs[k] for k in FrameValues.model_fields}, "values")
    for view in views:
        _check(ViewValues, view, "view")
        check_pixels(
            view["width"], view["height"], pixel_limit, f"view {view['camera']} t={view['t_s']:+.1f} s"
        )
    for name, cal in inputs["calibrations"].items():
        _check(CalibrationValues, cal, f"calibration {name}")


def validate_job_columns(key: Mapping[str, Any], inputs: Mapping[str, Any]) -> None:
    """The columns a caption row will hold for a prepared frame (see ``pipeline.jobs``)."""
    _check(KeyColumns, key, "key")
    _check(InputColumns, inputs, "inputs")


# ---------------------------------------------------------------------------------- Arrow
def arrow_type(annotation: Any) -> pa.DataType:
    """The Arrow type of a field annotation: ``Arrow`` metadata, lists, optionals, nested models."""
    if get_origin(annotation) is Annotated:
        base, *meta = get_args(annotation)
        for m in meta:
            if isinstance(m, Arrow):
                return m.type
        return arrow_type(base)
    origin = get_origin(annotation)
    if origin in (Union, types.UnionType):
        options = [a for a in get_args(annotation) if a is not type(None)]
        if len(options) != 1:
            raise TypeError(f"no single Arrow type for {annotation!r}")
        return arrow_type(options[0])
    if origin is list:
        (item,) = get_args(annotation)
        return pa.list_(arrow_type(item))
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return pa.struct(arrow_fields(annotation))
    raise TypeError(f"no Arrow type for {annotation!r}")


def arrow_fields(model: type[BaseModel]) -> list[tuple[str, pa.DataType]]:
    """``(name, type)`` of a model's fields, in declaration order."""
    hints = typing.get_type_hints(model, include_extras=True)
    return [(name, arrow_type(hints[name])) for name in model.model_fields]
