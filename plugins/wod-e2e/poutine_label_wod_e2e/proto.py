"""The trimmed, wire-compatible WOD-E2E messages, declared at import time (no generated code).

Only the fields the reader needs are declared, with the official names and field numbers of
``end_to_end_driving_data.proto`` and ``dataset.proto`` (package ``waymo.open_dataset``); every other
field is skipped as an unknown field. ``e2e_trimmed.proto`` next to this module is the same
declaration as a ``.proto`` file, and a test compiles it with protoc and compares.

Why not checked-in ``_pb2.py``: generated code from a newer protoc refuses older protobuf runtimes,
while a ``FileDescriptorProto`` built here loads on protobuf 4.25 through 7.x. The messages live in a
private descriptor pool, so they never clash with a ``waymo_open_dataset`` package the user may have
installed.

Enum-typed fields (camera name, intent, rolling shutter direction) are declared ``int32``: the same
varint on the wire, but a camera value the declaration does not know (6-8 in old ``dataset.proto``,
or a future 9) stays its number instead of collapsing to ``UNKNOWN``. Repeated scalars keep the
official packing (trajectory floats packed, intrinsics and transforms unpacked); protobuf parsers
accept both encodings whatever the declaration says.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "waymo.open_dataset"
FILE_NAME = "poutine_label/wod_e2e/e2e_trimmed.proto"

CAMERA_NAMES: dict[int, str] = {
    0: "UNKNOWN",
    1: "FRONT",
    2: "FRONT_LEFT",
    3: "FRONT_RIGHT",
    4: "SIDE_LEFT",
    5: "SIDE_RIGHT",
    6: "REAR_LEFT",
    7: "REAR",
    8: "REAR_RIGHT",
}
# The eight cameras in the order the reader and the synthetic writer list them (reader and writer
# both take them from here: the format, not either side, owns them).
CAMERAS = ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT", "REAR_LEFT", "REAR", "REAR_RIGHT")
# The image window: (time in s, frame index offset at 10 Hz) of each image a frame carries.
WINDOW: tuple[tuple[float, int], ...] = ((-1.0, -10), (-0.5, -5), (0.0, 0))  # (t_s, frame index offset)
CAMERA_VALUES: dict[str, int] = {name: value for value, name in CAMERA_NAMES.items()}
INTENT_NAMES: dict[int, str] = {0: "UNKNOWN", 1: "GO_STRAIGHT", 2: "GO_LEFT", 3: "GO_RIGHT"}

_F = descriptor_pb2.FieldDescriptorProto
_OPTIONAL, _REPEATED = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_TYPES = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "int32": _F.TYPE_INT32,
    "int64": _F.TYPE_INT64,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}

# message -> [(field name, number, label, type or message name, packed)]
MESSAGES: dict[str, list[tuple[str, int, int, str, bool]]] = {
    # dataset.proto
    "Transform": [("transform", 1, _REPEATED, "double", False)],
    "CameraCalibration": [
        ("name", 1, _OPTIONAL, "int32", False),  # CameraName.Name
        ("intrinsic", 2, _REPEATED, "double", False),  # f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3
        ("extrinsic", 3, _OPTIONAL, "Transform", False),  # camera -> vehicle
        ("width", 4, _OPTIONAL, "int32", False),
        ("height", 5, _OPTIONAL, "int32", False),
        ("rolling_shutter_direction", 6, _OPTIONAL, "int32", False),  # RollingShutterReadOutDirection
    ],
    "CameraImage": [
        ("name", 1, _OPTIONAL, "int32", False),  # CameraName.Name
        ("image", 2, _OPTIONAL, "bytes", False),  # JPEG
        ("pose", 3, _OPTIONAL, "Transform", False),  # identity in WOD-E2E
    ],
    "Context": [
        ("name", 1, _OPTIONAL, "string", False),  # "<sequence id>-<frame index>"
        ("camera_calibrations", 2, _REPEATED, "CameraCalibration", False),
    ],
    "Frame": [
        ("context", 1, _OPTIONAL, "Context", False),
        ("timestamp_micros", 2, _OPTIONAL, "int64", False),  # zero in WOD-E2E
        ("images", 4, _REPEATED, "CameraImage", False),
    ],
    # end_to_end_driving_data.proto
    "EgoTrajectoryStates": [
        ("pos_x", 1, _REPEATED, "float", True),
        ("pos_y", 2, _REPEATED, "float", True),
        ("pos_z", 3, _REPEATED, "float", True),
        ("vel_x", 4, _REPEATED, "float", True),
        ("vel_y", 5, _REPEATED, "float", True),
        ("accel_x", 6, _REPEATED, "float", True),
        ("accel_y", 7, _REPEATED, "float", True),
        ("preference_score", 8, _OPTIONAL, "float", False),
    ],
    "E2EDFrame": [
        ("frame", 1, _OPTIONAL, "Frame", False),
        ("future_states", 5, _OPTIONAL, "EgoTrajectoryStates", False),
        ("past_states", 6, _OPTIONAL, "EgoTrajectoryStates", False),
        ("intent", 7, _OPTIONAL, "int32", False),  # EgoIntent.Intent
        ("preference_trajectories", 8, _REPEATED, "EgoTrajectoryStates", False),
    ],
}


def file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    """The declaration as a ``FileDescriptorProto`` (also what the protoc comparison test checks)."""
    fdp = descriptor_pb2.FileDescriptorProto(name=FILE_NAME, package=PACKAGE, syntax="proto2")
    for message, fields in MESSAGES.items():
        msg = fdp.message_type.add(name=message)
        for name, number, label, type_name, packed in fields:
            field = msg.field.add(name=name, number=number, label=label)
            if type_name in _TYPES:
                field.type = _TYPES[type_name]
            else:
                field.type = _F.TYPE_MESSAGE
                field.type_name = f".{PACKAGE}.{type_name}"
            if packed:
                field.options.packed = True
    return fdp


def _message_classes() -> dict[str, Any]:
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file_descriptor())
    get_class = getattr(message_factory, "GetMessageClass", None)
    classes = {}
    for name in MESSAGES:
        desc = pool.FindMessageTypeByName(f"{PACKAGE}.{name}")
        classes[name] = (
            get_class(desc) if get_class else message_factory.MessageFactory(pool).GetPrototype(desc)
        )
    return classes


_CLASSES = _message_classes()
E2EDFrame: Any = _CLASSES["E2EDFrame"]
EgoTrajectoryStates: Any = _CLASSES["EgoTrajectoryStates"]
Frame: Any = _CLASSES["Frame"]
Context: Any = _CLASSES["Context"]
CameraImage: Any = _CLASSES["CameraImage"]
CameraCalibration: Any = _CLASSES["CameraCalibration"]
Transform: Any = _CLASSES["Transform"]


# The read side of the messages above, for type checkers: the classes are built at run time from the
# descriptor, so nothing declares their attributes. Only the fields the reader reads are listed.
class _Message(Protocol):
    def HasField(self, field_name: str, /) -> bool: ...


class TransformMessage(_Message, Protocol):
    @property
    def transform(self) -> Sequence[float]: ...


class CameraCalibrationMessage(_Message, Protocol):
    @property
    def name(self) -> int: ...
    @property
    def intrinsic(self) -> Sequence[float]: ...
    @property
    def extrinsic(self) -> TransformMessage: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...


class CameraImageMessage(_Message, Protocol):
    @property
    def name(self) -> int: ...
    @property
    def image(self) -> bytes: ...


class ContextMessage(_Message, Protocol):
    @property
    def name(self) -> str: ...
    @property
    def camera_calibrations(self) -> Sequence[CameraCalibrationMessage]: ...


class FrameMessage(_Message, Protocol):
    @property
    def context(self) -> ContextMessage: ...
    @property
    def images(self) -> Sequence[CameraImageMessage]: ...


class EgoTrajectoryStatesMessage(_Message, Protocol):
    @property
    def pos_x(self) -> Sequence[float]: ...
    @property
    def pos_y(self) -> Sequence[float]: ...
    @property
    def vel_x(self) -> Sequence[float]: ...
    @property
    def vel_y(self) -> Sequence[float]: ...
    @property
    def accel_x(self) -> Sequence[float]: ...
    @property
    def preference_score(self) -> float: ...


class E2EDFrameMessage(_Message, Protocol):
    @property
    def frame(self) -> FrameMessage: ...
    @property
    def future_states(self) -> EgoTrajectoryStatesMessage: ...
    @property
    def past_states(self) -> EgoTrajectoryStatesMessage: ...
    @property
    def intent(self) -> int: ...
    @property
    def preference_trajectories(self) -> Sequence[EgoTrajectoryStatesMessage]: ...


def camera_name(value: int) -> str:
    """``FRONT`` ... ``REAR_RIGHT``; a value this module does not know keeps its number (``CAMERA_9``)."""
    return CAMERA_NAMES.get(value) or f"CAMERA_{value}"
