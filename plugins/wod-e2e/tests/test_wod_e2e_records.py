"""WOD-E2E building blocks: TFRecord framing and CRCs, the trimmed protobuf declaration, projection."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest
from poutine_label_wod_e2e import proto, records, tfrecord
from poutine_label_wod_e2e.tfrecord import RecordError, encode_record, masked_crc32c

from poutine_label.geometry import WaymoCamera, camera_from_json

# ------------------------------------------------------------------------------- TFRecord framing


def test_crc32c_check_value_and_the_reference_hello_record():
    assert tfrecord.crc32c(b"123456789") == 0xE3069283
    assert encode_record(b"hello").hex() == "0500000000000000eab2043e68656c6c6fbb1f1c19"


def test_masked_crc_is_rotate_right_15_plus_delta():
    crc = tfrecord.crc32c(b"abc")
    assert masked_crc32c(b"abc") == ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def _file(tmp_path: Path, raw: bytes) -> tuple[int, int]:
    path = tmp_path / "shard.tfrecord"
    path.write_bytes(raw)
    return os.open(path, os.O_RDONLY), len(raw)


def test_records_are_read_back_by_offset(tmp_path):
    raw = encode_record(b"first") + encode_record(b"") + encode_record(b"third record")
    fd, size = _file(tmp_path, raw)
    try:
        header, data = tfrecord.read_record(fd, 0, size)
        assert data == b"first" and header.end == 12 + 5 + 4
        header2, data2 = tfrecord.read_record(fd, header.end, size)
        assert data2 == b"" and header2.length == 0
        assert tfrecord.read_record(fd, header2.end, size)[1] == b"third record"
    finally:
        os.close(fd)


@pytest.mark.parametrize(
    ("damage", "kind", "reason"),
    [
        (lambda raw: raw[:8] + bytes([raw[8] ^ 1]) + raw[9:], "length_crc", "length CRC mismatch"),
        (lambda raw: raw[:14] + bytes([raw[14] ^ 1]) + raw[15:], "data_crc", "data CRC mismatch"),
        (lambda raw: raw[:-1], "truncated", "truncated record"),
        (lambda raw: raw[:7], "truncated", "7 of 12 header bytes"),
    ],
    ids=["length-crc", "data-crc", "truncated-data", "truncated-header"],
)
def test_damaged_records_raise_with_offset_and_reason(tmp_path, damage, kind, reason):
    fd, size = _file(tmp_path, damage(encode_record(b"payload bytes")))
    try:
        with pytest.raises(RecordError) as info:
            tfrecord.read_record(fd, 0, size)
    finally:
        os.close(fd)
    assert info.value.kind == kind and reason in info.value.reason and info.value.offset == 0
    assert str(info.value).startswith("offset 0: ")


def test_a_damaged_length_is_skipped_by_searching_for_the_next_valid_record(tmp_path):
    records_ = [encode_record(bytes([i]) * (100 + i)) for i in range(4)]
    raw = bytearray(b"".join(records_))
    second = len(records_[0])
    raw[second + 1] ^= 0x40  # the length of record 1 (its CRC no longer matches)
    fd, size = _file(tmp_path, bytes(raw))
    try:
        with pytest.raises(RecordError) as info:
            tfrecord.read_header(fd, second, size)
        assert info.value.kind == "length_crc"
        assert tfrecord.resync_offset(fd, info.value, size) == second + len(records_[1])
        # only the CRC bytes damaged: the claimed length is confirmed by the data CRC
        raw2 = bytearray(b"".join(records_))
        raw2[second + 9] ^= 0x01
        os.close(fd)
        fd, size = _file(tmp_path, bytes(raw2))
        with pytest.raises(RecordError) as info2:
            tfrecord.read_header(fd, second, size)
        assert tfrecord.resync_offset(fd, info2.value, size) == second + len(records_[1])
    finally:
        os.close(fd)


# ------------------------------------------------------------------------------- protobuf declaration


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _ld(tag: int, payload: bytes) -> bytes:
    return bytes([tag]) + _varint(len(payload)) + payload


def _floats(values) -> bytes:
    return struct.pack(f"<{len(values)}f", *values)


def _hand_encoded_frame() -> bytes:
    """An E2EDFrame written from the field numbers of the reference (§1.11), not from proto.py."""
    transform = b"".join(b"\x09" + struct.pack("<d", v) for v in range(16))  # unpacked doubles
    calib = (
        b"\x08"
        + _varint(8)  # name = REAR_RIGHT
        + _ld(0x12, struct.pack("<9d", *range(1, 10)))  # intrinsic, packed this time
        + _ld(0x1A, transform)  # extrinsic
        + b"\x20"
        + _varint(972)
        + b"\x28"
        + _varint(587)
        + b"\x30"
        + _varint(5)
    )
    calib9 = b"\x08" + _varint(9) + b"".join(b"\x11" + struct.pack("<d", v) for v in range(9))  # unpacked
    context = (
        _ld(0x0A, b"0123abcd-042") + _ld(0x12, calib) + _ld(0x12, calib9) + _ld(0x1A, b"\x08\x01")
    )  # + unknown
    image6 = b"\x08" + _varint(6) + _ld(0x12, b"\xff\xd8jpeg") + _ld(0x1A, transform)
    image9 = b"\x08" + _varint(9) + _ld(0x12, b"nine")
    frame = (
        _ld(0x0A, context)
        + b"\x10"
        + _varint(0)
        + _ld(0x22, image6)
        + _ld(0x22, image9)
        + _ld(0x2A, b"\x08\x01")
    )
    future = _ld(0x0A, _floats([1.0, 2.0])) + _ld(0x12, _floats([0.5, -0.5])) + _ld(0x1A, _floats([0, 0]))
    past = (
        b"\x0d"
        + _floats([-3.0])
        + b"\x0d"
        + _floats([0.0])  # pos_x unpacked
        + _ld(0x12, _floats([0.25, 0.0]))
        + _ld(0x22, _floats([7.0, 7.5]))
        + _ld(0x2A, _floats([0.0, 0.1]))
        + _ld(0x32, _floats([0.3, 0.4]))
        + _ld(0x3A, _floats([0.0, 0.0]))
    )
    pref = _ld(0x0A, _floats([1.0])) + _ld(0x12, _floats([2.0])) + b"\x45" + _floats([8.5])
    return (
        _ld(0x0A, frame)
        + _ld(0x2A, future)
        + _ld(0x32, past)
        + b"\x38"
        + _varint(3)
        + _ld(0x42, pref)
        + _ld(0x42, pref)
    )


def test_hand_encoded_bytes_parse_with_official_numbers_and_unknown_cameras_kept():
    msg = proto.E2EDFrame.FromString(_hand_encoded_frame())
    assert msg.frame.context.name == "0123abcd-042"
    cals = list(msg.frame.context.camera_calibrations)
    assert [c.name for c in cals] == [8, 9]  # REAR_RIGHT and a camera no proto knows: never UNKNOWN (0)
    assert list(cals[0].intrinsic) == list(range(1, 10)) and list(cals[1].intrinsic) == list(range(9))
    assert list(cals[0].extrinsic.transform) == list(range(16))
    assert (cals[0].width, cals[0].height, cals[0].rolling_shutter_direction) == (972, 587, 5)
    assert [(i.name, i.image) for i in msg.frame.images] == [(6, b"\xff\xd8jpeg"), (9, b"nine")]
    assert proto.camera_name(6) == "REAR_LEFT" and proto.camera_name(9) == "CAMERA_9"
    assert list(msg.future_states.pos_x) == [1.0, 2.0] and list(msg.future_states.pos_y) == [0.5, -0.5]
    assert list(msg.past_states.pos_x) == [-3.0, 0.0]  # unpacked floats accepted
    assert list(msg.past_states.vel_x) == [7.0, 7.5] and msg.intent == 3
    assert [p.preference_score for p in msg.preference_trajectories] == [8.5, 8.5]


def test_our_serialization_uses_the_official_tags_and_packing():
    msg = proto.E2EDFrame()
    msg.frame.context.name = "x-001"
    msg.past_states.pos_x.extend([1.0, 2.0])
    msg.preference_trajectories.add().preference_score = 4.0
    cal = msg.frame.context.camera_calibrations.add()
    cal.intrinsic.extend([1.0, 2.0])
    data = msg.SerializeToString()
    assert data.startswith(b"\x0a")  # frame = 1
    assert _ld(0x32, _ld(0x0A, _floats([1.0, 2.0]))) in data  # past_states = 6, packed pos_x
    assert _ld(0x42, b"\x45" + _floats([4.0])) in data  # preference_trajectories = 8, score fixed32
    assert b"\x11" + struct.pack("<d", 1.0) + b"\x11" + struct.pack("<d", 2.0) in data  # intrinsic unpacked


def test_the_checked_in_proto_file_compiles_to_the_same_declaration(tmp_path):
    protoc = pytest.importorskip("grpc_tools.protoc")
    from google.protobuf import descriptor_pb2

    here = Path(proto.__file__).parent
    out = tmp_path / "set.pb"
    rc = protoc.main(["protoc", f"-I{here}", f"--descriptor_set_out={out}", str(here / "e2e_trimmed.proto")])
    assert rc == 0
    compiled = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file[0]
    ours = proto.file_descriptor()

    def fields(fdp):
        return {
            m.name: [(f.name, f.number, f.label, f.type, f.type_name, f.options.packed) for f in m.field]
            for m in fdp.message_type
        }

    assert compiled.package == ours.package == "waymo.open_dataset"
    assert fields(compiled) == fields(ours)


# ------------------------------------------------------------------------------- index-time summary


def test_the_index_summary_reads_no_image_data(tmp_path, monkeypatch):
    msg = proto.E2EDFrame()
    msg.frame.context.name = "abc123-007"
    for cam in (1, 2):
        msg.frame.context.camera_calibrations.add(name=cam).intrinsic.extend([1.0] * 9)
        msg.frame.images.add(name=cam, image=os.urandom(200_000))
    msg.future_states.pos_x.extend([1.0] * 20)
    msg.preference_trajectories.add(preference_score=-1.0).pos_x.append(0.0)
    msg.preference_trajectories.add(preference_score=0.0).pos_x.append(1.0)
    fd, size = _file(tmp_path, encode_record(msg.SerializeToString()))
    reads: list[int] = []
    real = tfrecord.pread_exact

    def counting(fd_, n, off):
        reads.append(n)
        return real(fd_, n, off)

    monkeypatch.setattr(records, "pread_exact", counting)
    monkeypatch.setattr(
        records, "read_data", lambda *a: pytest.fail("the fast path must not read the whole record")
    )
    try:
        summary = records.summarize(fd, tfrecord.read_header(fd, 0, size))
    finally:
        os.close(fd)
    assert (summary.seq_id, summary.frame_index, summary.has_future, summary.has_preference) == (
        "abc123",
        7,
        True,
        True,
    )
    assert sum(reads) < 20_000 < size


# ------------------------------------------------------------------------------- projection


def _cam(extrinsic=None, intrinsic=(1000.0, 1000.0, 500.0, 400.0, 0, 0, 0, 0, 0)) -> WaymoCamera:
    return WaymoCamera(np.eye(4) if extrinsic is None else np.asarray(extrinsic), np.asarray(intrinsic))


def test_projection_pinhole_by_hand():
    # camera at the vehicle origin looking +x: u = f_u * (-y/x) + c_u, v = f_v * (-z/x) + c_v
    uv, valid = _cam().project(np.array([[10.0, 2.0, 1.0], [10.0, -2.0, -1.0], [5.0, 0.0, 0.0]]))
    np.testing.assert_allclose(uv, [[300.0, 300.0], [700.0, 500.0], [500.0, 400.0]])
    assert valid.tolist() == [True, True, True]


def test_projection_applies_the_extrinsic_inverse():
    # camera 1.5 m ahead, 2 m up: the point (11.5, -1, 2) is 10 m straight ahead and 1 m right
    ext = np.eye(4)
    ext[:3, 3] = [1.5, 0.0, 2.0]
    uv, valid = _cam(ext).project(np.array([[11.5, -1.0, 2.0]]))
    np.testing.assert_allclose(uv, [[600.0, 400.0]])
    # camera yawed +90 deg (looking left, +y): a point 10 m to the left lands on the principal point,
    # one 1 m further back lands left of it (camera y = +1 -> u_n = -0.1)
    yaw = np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    uv, valid = _cam(yaw).project(np.array([[0.0, 10.0, 0.0], [-1.0, 10.0, 0.0]]))
    np.testing.assert_allclose(uv, [[500.0, 400.0], [400.0, 400.0]], atol=1e-9)
    assert valid.all()


def test_projection_with_distortion_by_hand():
    cam = _cam(intrinsic=(1000.0, 1000.0, 500.0, 400.0, 0.1, 0.0, 0.01, 0.02, 0.0))
    # u_n = -0.2, v_n = -0.1, r2 = 0.05, radial = 1 + 0.1 * 0.05 = 1.005
    # u_nd = -0.2 * 1.005 + 2 * 0.01 * 0.02 + 0.02 * (0.05 + 2 * 0.04) = -0.201 + 0.0004 + 0.0026 = -0.198
    # v_nd = -0.1 * 1.005 + 0.01 * (0.05 + 2 * 0.01) + 2 * 0.02 * 0.02 = -0.1005 + 0.0007 + 0.0008 = -0.099
    uv, valid = cam.project(np.array([[10.0, 2.0, 1.0]]))
    np.testing.assert_allclose(uv, [[302.0, 301.0]], rtol=0, atol=1e-9)
    assert valid.tolist() == [True]


def test_points_behind_the_camera_or_beyond_the_distortion_bound_are_dropped():
    _, valid = _cam().project(np.array([[-5.0, 0.0, 0.0], [0.0, 1.0, 0.0], [10.0, 0.0, 0.0]]))
    assert valid.tolist() == [False, False, True]
    strong = _cam(intrinsic=(1000.0, 1000.0, 500.0, 400.0, 1.0, 0, 0, 0, 0))
    _, valid = strong.project(np.array([[1.0, 1.0, 0.0], [10.0, 1.0, 0.0]]))  # radial 2.0, then 1.01
    assert valid.tolist() == [False, True]


def test_camera_json_round_trip():
    cam = _cam(intrinsic=(1000.0, 1001.0, 486.0, 539.5, -0.02, 0.001, 0.0005, -0.0003, 0.0001))
    again = camera_from_json(cam.to_json())
    pts = np.array([[12.0, 1.0, 0.5]])
    np.testing.assert_array_equal(again.project(pts)[0], cam.project(pts)[0])
