"""From a record's bytes to what the index and the frames need.

Two depths of parsing:

* :func:`summarize` (index time) reads only the start of a record, walking the raw wire format to
  ``frame.context.name`` and the first ``frame.images`` tag, then skips the ~2 MB of images and
  parses the small tail (``future_states``, ``past_states``, ``intent``, ``preference_trajectories``)
  with protobuf. Indexing a 3.6 GB shard therefore reads a few KB per record. Anything unusual (a
  different field order, a name past the first 16 KiB) falls back to reading and parsing the whole
  record, which is also where garbage is told apart from an ``E2EDFrame``.
* :func:`parse_record` (frame time) parses a whole, CRC-checked record into the images by camera
  name, the calibrations by camera name and the trajectories as float32 arrays, then drops the
  protobuf message so only the JPEG bytes stay in memory.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field

import numpy as np
from google.protobuf.message import DecodeError

from poutine_label.frames import CameraCalibration
from poutine_label.geometry import WaymoCamera
from poutine_label.images import DEFAULT_MAX_IMAGE_PIXELS, open_image
from poutine_label_wod_e2e import proto
from poutine_label_wod_e2e.tfrecord import RecordError, RecordHeader, pread_exact, read_data

HEAD_BYTES = 16 << 10  # name, calibrations and the first image tag sit in the first few KB


class _Fallback(Exception):
    """The fast path met something it does not handle; parse the whole record instead."""


@dataclass(frozen=True, slots=True)
class RecordSummary:
    """What the index keeps about a good record."""

    name: str
    seq_id: str
    frame_index: int
    has_future: bool
    has_preference: bool


def split_context_name(name: str) -> tuple[str, int]:
    """``"<sequence id>-<frame index>"`` -> (sequence id, index); raises ValueError otherwise."""
    seq_id, sep, index = name.rpartition("-")
    if not sep or not seq_id or not index.isdigit() or not all(c.isalnum() or c in "_.-" for c in seq_id):
        raise ValueError(f"context name {name!r} is not '<sequence id>-<frame index>'")
    return seq_id, int(index)


# ------------------------------------------------------------------------------- raw wire walking
def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise _Fallback
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _skip(buf: bytes, pos: int, wire_type: int) -> int:
    """Position after a field's value (the value itself may lie beyond ``buf``)."""
    if wire_type == 0:
        return _varint(buf, pos)[1]
    if wire_type == 1:
        return pos + 8
    if wire_type == 2:
        length, pos = _varint(buf, pos)
        return pos + length
    if wire_type == 5:
        return pos + 4
    raise _Fallback  # groups (3, 4) and invalid wire types


def _context_name(buf: bytes, pos: int, end: int) -> str:
    while pos < end:
        tag, pos = _varint(buf, pos)
        if tag == 0x0A:  # Context.name
            length, pos = _varint(buf, pos)
            if pos + length > len(buf):
                raise _Fallback
            try:
                return buf[pos : pos + length].decode("utf-8")
            except UnicodeDecodeError:
                raise _Fallback from None
        pos = _skip(buf, pos, tag & 7)
    raise _Fallback


def _fast_head(head: bytes, length: int) -> tuple[str, int]:
    """(context name, end of the ``frame`` field) from the first bytes of a well-ordered record."""
    tag, pos = _varint(head, 0)
    if tag != 0x0A:  # E2EDFrame.frame must come first (protobuf writes fields in number order)
        raise _Fallback
    frame_length, pos = _varint(head, pos)
    frame_end = pos + frame_length
    if frame_end > length:
        raise _Fallback
    name: str | None = None
    while pos < frame_end:
        tag, pos = _varint(head, pos)
        field_number, wire_type = tag >> 3, tag & 7
        if wire_type == 2 and field_number == 1:  # Frame.context
            ctx_length, ctx_start = _varint(head, pos)
            name = _context_name(head, ctx_start, ctx_start + ctx_length)
            pos = ctx_start + ctx_length
        elif wire_type == 2 and field_number == 4:  # Frame.images: there is at least one
            if name is None:
                raise _Fallback
            return name, frame_end
        else:
            pos = _skip(head, pos, wire_type)
    raise _Fallback  # no image tag seen in the head: let the full parse decide


def _check_frame(msg: proto.E2EDFrameMessage) -> str:
    frame = msg.frame
    if not frame.context.name:
        raise ValueError("not an E2EDFrame: no frame.context.name")
    if not len(frame.images):
        raise ValueError("not an E2EDFrame: frame.images is empty")
    return frame.context.name


def _parse(data: bytes) -> proto.E2EDFrameMessage:
    try:
        return proto.E2EDFrame.FromString(data)
    except DecodeError as exc:
        raise ValueError(f"not an E2EDFrame: protobuf decoding failed ({exc})") from None


def _has_preference(msg: proto.E2EDFrameMessage) -> bool:
    prefs = msg.preference_trajectories
    return any(p.HasField("preference_score") and p.preference_score >= 0 and len(p.pos_x) for p in prefs)


def _summary(name: str, tail: proto.E2EDFrameMessage) -> RecordSummary:
    seq_id, index = split_context_name(name)
    return RecordSummary(name, seq_id, index, bool(len(tail.future_states.pos_x)), _has_preference(tail))


def summarize(fd: int, header: RecordHeader) -> RecordSummary:
    """Index facts about one record; raises :class:`RecordError` when it is not a usable ``E2EDFrame``."""
    try:
        head = pread_exact(fd, min(header.length, HEAD_BYTES), header.data_offset)
        try:
            name, frame_end = _fast_head(head, header.length)
            tail = proto.E2EDFrame.FromString(
                pread_exact(fd, header.length - frame_end, header.data_offset + frame_end)
            )
            if tail.HasField("frame"):
                raise _Fallback
            return _summary(name, tail)
        except (_Fallback, DecodeError):
            msg = _parse(read_data(fd, header))
            return _summary(_check_frame(msg), msg)
    except RecordError:
        raise
    except ValueError as exc:
        raise RecordError(header.offset, str(exc), length=header.length) from None


def name_hint(fd: int, offset: int, available: int) -> str | None:
    """The context name of a (possibly truncated) record, if its first bytes still show it."""
    head = pread_exact(fd, min(available, HEAD_BYTES), offset)
    try:
        return _fast_head(head, 1 << 62)[0]
    except _Fallback:
        return None


# ------------------------------------------------------------------------------- full records
@dataclass(frozen=True, slots=True)
class States:
    """One ``EgoTrajectoryStates`` as float32 arrays (the proto's precision)."""

    pos_x: np.ndarray
    pos_y: np.ndarray
    vel_x: np.ndarray
    vel_y: np.ndarray
    accel_x: np.ndarray
    score: float | None

    @classmethod
    def of(cls, msg: proto.EgoTrajectoryStatesMessage) -> States:
        def arr(name: str) -> np.ndarray:
            return np.asarray(list(getattr(msg, name)), dtype=np.float32)

        score = float(msg.preference_score) if msg.HasField("preference_score") else None
        return cls(arr("pos_x"), arr("pos_y"), arr("vel_x"), arr("vel_y"), arr("accel_x"), score)

    def xy(self, limit: int | None = None) -> np.ndarray:
        n = min(len(self.pos_x), len(self.pos_y))
        if limit is not None:
            n = min(n, limit)
        return np.stack([self.pos_x[:n], self.pos_y[:n]], axis=1).astype(np.float64)


@dataclass(frozen=True, slots=True)
class RawCalibration:
    """A calibration copied out of the protobuf message (so the message, and its arena, can go)."""

    extrinsic: tuple[float, ...]  # 4 x 4 row-major, camera -> vehicle
    intrinsic: tuple[float, ...]  # f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3
    width: int
    height: int


@dataclass(slots=True)
class ParsedRecord:
    """A whole record, parsed. Images stay JPEG bytes; their sizes come from the JPEG header."""

    name: str
    images: dict[str, bytes]
    duplicate_cameras: tuple[str, ...]
    calibrations: dict[str, RawCalibration]
    past: States
    future: States
    intent: int
    preference: tuple[States, ...]
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS  # the reader's limit, for an image Pillow must size
    _sizes: dict[str, tuple[int, int]] = field(default_factory=dict)

    @property
    def nbytes(self) -> int:
        return sum(len(b) for b in self.images.values())

    def image_size(self, camera: str) -> tuple[int, int]:
        """(width, height) from the JPEG header, without decoding pixels."""
        if camera not in self._sizes:
            data = self.images[camera]
            size = jpeg_size(data)
            if size is None:  # not a baseline/progressive JPEG header we can read: ask Pillow
                try:
                    with open_image(data, max_pixels=self.max_pixels) as img:
                        size = img.size
                except (OSError, ValueError) as exc:
                    raise ValueError(f"{camera} image is not a readable JPEG ({exc})") from None
            self._sizes[camera] = size
        return self._sizes[camera]

    def calibration(self, camera: str) -> CameraCalibration:
        """The calibration whose ``name`` is this camera (never the one at the image's list position)."""
        cal = self.calibrations.get(camera)
        if cal is None:
            raise ValueError(f"no camera calibration for {camera}")
        if len(cal.extrinsic) != 16 or len(cal.intrinsic) != 9:
            raise ValueError(
                f"calibration of {camera} has {len(cal.extrinsic)} extrinsic and {len(cal.intrinsic)} intrinsic "
                "values (expected 16 and 9)"
            )
        width, height = cal.width, cal.height
        if width <= 0 or height <= 0:
            width, height = self.image_size(camera)
        model = WaymoCamera(np.reshape(cal.extrinsic, (4, 4)), np.asarray(cal.intrinsic))
        return CameraCalibration(camera, width, height, model)


_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame, not DHT / JPG / DAC


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame marker; None if the bytes are not such a JPEG.

    A few microseconds, against ~0.1 ms for opening the image with Pillow (which parses every
    marker in Python); this runs for 24 images per frame.
    """
    if not data.startswith(b"\xff\xd8"):
        return None
    pos, end = 2, len(data)
    while pos + 4 <= end:
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if marker in _SOF_MARKERS:
            if pos + 9 > end:
                return None
            height, width = struct.unpack_from(">HH", data, pos + 5)
            return (width, height) if width and height else None
        if marker == 0xDA:  # start of scan before any frame header
            return None
        pos += 2 + length
    return None


def parse_record(data: bytes, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> ParsedRecord:
    """Parse a CRC-checked record; raises ValueError when it is not an ``E2EDFrame``. ``max_pixels``
    is the reader's pixel limit for its images."""
    msg = _parse(data)
    name = _check_frame(msg)
    images: dict[str, bytes] = {}
    duplicates = []
    for image in msg.frame.images:
        camera = proto.camera_name(image.name)
        if camera in images:
            duplicates.append(camera)
        images[camera] = image.image
    calibrations = {
        proto.camera_name(c.name): RawCalibration(
            tuple(c.extrinsic.transform), tuple(c.intrinsic), c.width, c.height
        )
        for c in msg.frame.context.camera_calibrations
    }
    return ParsedRecord(
        name=name,
        images=images,
        duplicate_cameras=tuple(duplicates),
        calibrations=calibrations,
        past=States.of(msg.past_states),
        future=States.of(msg.future_states),
        intent=int(msg.intent),
        preference=tuple(States.of(p) for p in msg.preference_trajectories),
        max_pixels=max_pixels,
    )


def file_size(fd: int) -> int:
    return os.fstat(fd).st_size
