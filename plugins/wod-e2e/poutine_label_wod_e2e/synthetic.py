"""Writes a small WOD-E2E release in the real on-disk format, from known ground truth.

Used by the tests, the benchmark and ``poutine-label demo``. What it writes matches the real
release where a reader can go wrong:

* real shard names (``training_<stamp>_<stamp>.tfrecord-0000N-of-0000M``, ``val_<stamp>...``,
  ``test_<stamp>-<stamp>...``) in one flat folder, plus ``val_sequence_name_to_scenario_cluster.json``
  with the file's real spellings ("Interections", "Cut_ins", ...);
* TFRecord framing with masked CRC32C; one serialized ``E2EDFrame`` per record; records shuffled
  across and within the shards of a split;
* context names ``<32 hex>-<index:03d>`` at 10 Hz; one sequence does not start at index 0 and the
  test sequence starts at 8, like the real test split;
* 8 JPEG cameras per record at the real sizes (972 x 1079 for the five front and side cameras,
  972 x 587 for REAR_LEFT / REAR_RIGHT, 972 x 551 for REAR), each image's top strip encoding
  (sequence, frame index, camera) (:func:`image_number`); images and calibrations listed in
  different orders, so a reader that matches them by position gets them wrong;
* 16 past states with velocities and accelerations, 20 future states (none in test), intent;
* in val, one frame per sequence with 3 rated trajectories (two of 21 points, one of 11 scored
  0.0) and 3 placeholder trajectories scored -1 on every other frame; one sequence's rated frame
  lies off the 1 Hz grid.

Values are written as float32 (the proto's type) and the truth holds the same float32 values.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from poutine_label.frames import FUTURE_TIMES_S, IMAGE_WINDOW_S, PAST_TIMES_S
from poutine_label.synthetic.motion import SCENARIO_PROFILES, GlobalPath
from poutine_label.synthetic.scene import render_scene, stamp_number
from poutine_label_wod_e2e import proto
from poutine_label_wod_e2e.proto import CAMERAS, WINDOW
from poutine_label_wod_e2e.tfrecord import encode_record

SHARD_PREFIXES = {
    "training": "training_202504031202_202504151040.tfrecord",
    "val": "val_202504211843.tfrecord",
    "test": "test_202504211836-202504220845.tfrecord",
}
CLUSTER_FILE = "val_sequence_name_to_scenario_cluster.json"
CLUSTERS = (
    "Construction",
    "Interections",  # sic: the file's spelling
    "Pedestrian",
    "Cyclist",
    "Multi-Lane Maneuvers",
    "Single-Lane Maneuvers",
    "Cut_ins",
    "Foreign Object Debris",
    "Special Vehicles",
    "Spotlight",
    "Others",
)
CAMERA_SIZES: dict[str, tuple[int, int]] = {  # (width, height)
    "FRONT": (972, 1079),
    "FRONT_LEFT": (972, 1079),
    "FRONT_RIGHT": (972, 1079),
    "SIDE_LEFT": (972, 1079),
    "SIDE_RIGHT": (972, 1079),
    "REAR_LEFT": (972, 587),
    "REAR": (972, 551),
    "REAR_RIGHT": (972, 587),
}
_CAMERA_YAW_DEG = {
    "FRONT": 0,
    "FRONT_LEFT": 45,
    "FRONT_RIGHT": -45,
    "SIDE_LEFT": 90,
    "SIDE_RIGHT": -90,
    "REAR_LEFT": 135,
    "REAR": 180,
    "REAR_RIGHT": -135,
}
INTENT_FOR = {"left_turn": 2, "right_turn": 3}  # else GO_STRAIGHT (1)
RATED_SCORES = (10.0, 6.5, 0.0)


def image_number(sequence: int, frame_index: int, camera: int) -> int:
    """What an image's strip encodes: 8 bits sequence, 8 bits frame index, 4 bits camera."""
    return (sequence << 12) | (frame_index << 4) | camera


@dataclass(frozen=True)
class SequenceSpec:
    split: str
    profile: str
    first: int
    last: int
    rated: tuple[int, ...] = ()
    cluster: str | None = None


DEFAULT_SEQUENCES = (
    SequenceSpec("training", "straight", 0, 30),
    SequenceSpec("training", "left_turn", 0, 30),
    SequenceSpec("val", "decelerate", 0, 30, rated=(20,), cluster="Interections"),
    SequenceSpec("val", "right_turn", 3, 33, rated=(27,), cluster="Cut_ins"),
    SequenceSpec("test", "accelerate", 8, 29),
)


@dataclass
class TruthFrame:
    """What the reader must yield for one annotation frame (float32-exact values as float64)."""

    key: str
    split: str
    seq_id: str
    frame_index: int
    intent: str
    speed_mps: float
    accel_mps2: float
    past: np.ndarray
    future: np.ndarray | None
    preference: list[tuple[float, np.ndarray]]
    category: str | None
    camera_sizes: dict[str, tuple[int, int]]
    numbers: dict[tuple[str, float], int]  # (camera, t_s) -> image_number
    calibrations: dict[str, dict[str, Any]]


@dataclass(frozen=True)
class RecordTruth:
    name: str
    split: str
    shard: str
    offset: int
    length: int


@dataclass
class WodE2ETruth:
    root: Path
    frames: list[TruthFrame] = field(default_factory=list)
    records: dict[str, RecordTruth] = field(default_factory=dict)
    shards: list[Path] = field(default_factory=list)
    sequences: dict[str, SequenceSpec] = field(default_factory=dict)  # seq id -> spec

    def frame(self, key: str) -> TruthFrame:
        return next(f for f in self.frames if f.key == key)


def _f32(values: Iterable[float] | np.ndarray) -> np.ndarray:
    return np.asarray(values, dtype=np.float32)


def _rot(h: float) -> np.ndarray:
    c, s = np.cos(h), np.sin(h)
    return np.array([[c, s], [-s, c]])  # global -> ego frame at heading h


def calibration_truth(camera: str) -> dict[str, Any]:
    """Distinct, plausible calibration per camera: camera -> vehicle extrinsic, 9 intrinsics."""
    ci = CAMERAS.index(camera)
    w, h = CAMERA_SIZES[camera]
    yaw = np.deg2rad(_CAMERA_YAW_DEG[camera])
    c, s = np.cos(yaw), np.sin(yaw)
    extrinsic = [
        [c, -s, 0.0, 1.5 + 0.1 * ci],
        [s, c, 0.0, 0.05 * (ci - 4)],
        [0.0, 0.0, 1.0, 2.0 + 0.01 * ci],
        [0.0, 0.0, 0.0, 1.0],
    ]
    intrinsic = [
        1000.0 + 10 * ci,
        1001.0 + 10 * ci,
        w / 2 + ci,
        h / 2 - ci,
        -0.02 * (ci + 1),
        0.001,
        0.0005,
        -0.0003,
        0.0001,
    ]
    return {"width": w, "height": h, "extrinsic": extrinsic, "intrinsic": intrinsic}


class _Sequence:
    """Ground-truth motion of one sequence and the records it becomes."""

    def __init__(self, number: int, seq_id: str, spec: SequenceSpec) -> None:
        self.number, self.seq_id, self.spec = number, seq_id, spec
        self.profile = SCENARIO_PROFILES[spec.profile]
        self.path = GlobalPath(self.profile, -5.0, spec.last / 10 + 6.0)

    def states(self, index: int) -> dict[str, Any]:
        t = index / 10
        past_t = t + np.array(PAST_TIMES_S)
        past = self.path.ego_frame_positions(t, past_t)
        _, _, h0 = self.path.pose(t)
        _, _, heading = self.path.pose(past_t)
        speed = self.path.profile.speed(past_t)
        vel = np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=1) @ _rot(float(h0)).T
        along = np.where(speed > 0, self.profile.accel_mps2, 0.0)
        across = speed * self.profile.yaw_rate(past_t)
        acc_global = np.stack(
            [
                along * np.cos(heading) - across * np.sin(heading),
                along * np.sin(heading) + across * np.cos(heading),
            ],
            axis=1,
        )
        acc = acc_global @ _rot(float(h0)).T
        out: dict[str, Any] = {
            "past": _f32(past),
            "vel": _f32(vel),
            "acc": _f32(acc),
            "future": None,
            "rated": [],
        }
        if self.spec.split != "test":
            out["future"] = _f32(self.path.ego_frame_positions(t, t + np.array(FUTURE_TIMES_S)))
        if index in self.spec.rated:
            long = _f32(self.path.ego_frame_positions(t, t + 0.25 * np.arange(1, 22)))
            shifted = long + _f32(np.stack([np.zeros(21), 0.5 * np.arange(1, 22) / 21], axis=1))
            out["rated"] = [
                (RATED_SCORES[0], long),
                (RATED_SCORES[1], shifted),
                (RATED_SCORES[2], long[:11] * 0.9),
            ]
        return out


def _encode_jpeg(img: Image.Image, quality: int) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _trajectory(msg: Any, xy: np.ndarray, *, z: bool = False) -> None:
    msg.pos_x.extend(float(v) for v in xy[:, 0])
    msg.pos_y.extend(float(v) for v in xy[:, 1])
    if z:
        msg.pos_z.extend([0.0] * len(xy))


def _base_scenes(seq: _Sequence, seed: int, texture: float) -> dict[str, Image.Image]:
    scenes = {}
    rng = np.random.default_rng(seed * 7919 + seq.number)
    for ci, camera in enumerate(CAMERAS):
        w, h = CAMERA_SIZES[camera]
        img = render_scene(w, h, 0, seed=seed * 1000 + seq.number * 16 + ci, tint=ci * 20)
        if texture > 0:
            img = _textured(img, texture, rng)
        scenes[camera] = img
    return scenes


def _textured(img: Image.Image, amount: float, rng: np.random.Generator) -> Image.Image:
    """Camera-like detail (smooth texture at 1/4 scale plus fine grain), so that JPEG sizes and decode
    times resemble real frames instead of the flat synthetic drawing."""
    w, h = img.size
    coarse = rng.normal(0.0, amount, size=(h // 4 + 1, w // 4 + 1, 3)).astype(np.float32)
    smooth = np.stack(
        [
            np.asarray(Image.fromarray(coarse[..., c]).resize((w, h), Image.Resampling.BICUBIC))
            for c in range(3)
        ],
        axis=-1,
    )
    arr = (
        np.asarray(img, dtype=np.float32)
        + smooth
        + rng.normal(0.0, amount / 10, size=(h, w, 3)).astype(np.float32)
    )
    return Image.fromarray(np.clip(arr, 0, 255).astype(np.uint8))


def _record(
    seq: _Sequence, index: int, scenes: dict[str, Image.Image], rng: np.random.Generator, quality: int
) -> tuple[bytes, dict[str, Any]]:
    st = seq.states(index)
    msg = proto.E2EDFrame()
    frame = msg.frame
    frame.context.name = f"{seq.seq_id}-{index:03d}"
    frame.timestamp_micros = 0  # zero in the real release
    image_order = list(rng.permutation(len(CAMERAS)))
    calib_order = image_order[3:] + image_order[:3]  # never the images' order
    for ci in calib_order:
        camera = CAMERAS[ci]
        truth = calibration_truth(camera)
        cal = frame.context.camera_calibrations.add()
        cal.name = proto.CAMERA_VALUES[camera]
        cal.intrinsic.extend(truth["intrinsic"])
        cal.extrinsic.transform.extend(float(v) for row in truth["extrinsic"] for v in row)
        cal.width, cal.height = truth["width"], truth["height"]
        cal.rolling_shutter_direction = 2  # LEFT_TO_RIGHT
    for ci in image_order:
        camera = CAMERAS[ci]
        image = frame.images.add()
        image.name = proto.CAMERA_VALUES[camera]
        image.image = _encode_jpeg(stamp_number(scenes[camera], image_number(seq.number, index, ci)), quality)
        image.pose.transform.extend([1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0])
    _trajectory(msg.past_states, st["past"])
    msg.past_states.vel_x.extend(float(v) for v in st["vel"][:, 0])
    msg.past_states.vel_y.extend(float(v) for v in st["vel"][:, 1])
    msg.past_states.accel_x.extend(float(v) for v in st["acc"][:, 0])
    msg.past_states.accel_y.extend(float(v) for v in st["acc"][:, 1])
    if st["future"] is not None:
        _trajectory(msg.future_states, st["future"], z=True)
    msg.intent = INTENT_FOR.get(seq.spec.profile, 1)
    if st["rated"]:
        for score, xy in st["rated"]:
            pref = msg.preference_trajectories.add()
            _trajectory(pref, xy)
            pref.preference_score = score
    elif seq.spec.split == "val":
        for _ in range(3):  # placeholders: invalid, score -1
            pref = msg.preference_trajectories.add()
            _trajectory(pref, np.zeros((21, 2), dtype=np.float32))
            pref.preference_score = -1.0
    return msg.SerializeToString(), st


def annotation_indices(spec: SequenceSpec, stride_frames: int = 10, rated_frames: bool = True) -> list[int]:
    """The reader's rule: the stride grid from the first full window, plus rated frames."""
    targets = set(range(spec.first - WINDOW[0][1], spec.last + 1, stride_frames))
    if rated_frames:
        targets |= set(spec.rated)
    return sorted(targets)


def write_wod_e2e_dataset(
    root: Path,
    *,
    sequences: tuple[SequenceSpec, ...] = DEFAULT_SEQUENCES,
    shards_per_split: dict[str, int] | None = None,
    seed: int = 0,
    quality: int = 75,
    texture: float = 0.0,
    stride_frames: int = 10,
) -> WodE2ETruth:
    """Write the shards and the cluster file under ``root``; return the ground truth.

    ``texture`` (grey levels of added detail; ~20 with ``quality=90`` gives ~280 KB per 972 x 1079
    JPEG, about the real release's 2.27 MB per 8-camera frame) makes the JPEGs as large and as slow
    to decode as real camera frames; the tests leave it at 0 to stay fast.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    shards_per_split = shards_per_split or {"training": 2, "val": 2, "test": 1}
    rng = np.random.default_rng(seed)
    truth = WodE2ETruth(root)
    seqs = []
    for number, spec in enumerate(sequences):
        seq_id = "".join(f"{b:02x}" for b in rng.integers(0, 256, size=16))
        seqs.append(_Sequence(number, seq_id, spec))
        truth.sequences[seq_id] = spec
    payloads: dict[str, list[tuple[str, bytes]]] = {split: [] for split in SHARD_PREFIXES}
    states: dict[tuple[str, int], dict[str, Any]] = {}
    for seq in seqs:
        scenes = _base_scenes(seq, seed, texture)
        for index in range(seq.spec.first, seq.spec.last + 1):
            data, st = _record(seq, index, scenes, rng, quality)
            payloads[seq.spec.split].append((f"{seq.seq_id}-{index:03d}", data))
            states[(seq.seq_id, index)] = st
    for split, records in payloads.items():
        count = shards_per_split.get(split, 1)
        if not records:
            continue
        order = rng.permutation(len(records))  # shuffled across and within shards
        for shard_no, chunk in enumerate(np.array_split(order, count)):
            path = root / f"{SHARD_PREFIXES[split]}-{shard_no:05d}-of-{count:05d}"
            offset = 0
            with path.open("wb") as fh:
                for i in chunk:
                    name, data = records[int(i)]
                    framed = encode_record(data)
                    fh.write(framed)
                    truth.records[name] = RecordTruth(name, split, path.name, offset, len(data))
                    offset += len(framed)
            truth.shards.append(path)
    clusters = {seq.seq_id: {"scenario_cluster": seq.spec.cluster} for seq in seqs if seq.spec.cluster}
    clusters["00000000000000000000000000000000"] = {"scenario_cluster": "Spotlight"}  # not in this download
    (root / CLUSTER_FILE).write_text(json.dumps(clusters, indent=2) + "\n", encoding="utf-8")
    for split in SHARD_PREFIXES:
        for seq in sorted((s for s in seqs if s.spec.split == split), key=lambda s: s.seq_id):
            for index in annotation_indices(seq.spec, stride_frames):
                truth.frames.append(_truth_frame(seq, index, states))
    return truth


def _truth_frame(seq: _Sequence, index: int, states: dict[tuple[str, int], dict[str, Any]]) -> TruthFrame:
    st = states[(seq.seq_id, index)]
    vel, acc = st["vel"][-1].astype(np.float64), st["acc"][-1].astype(np.float64)
    return TruthFrame(
        key=f"wod_e2e/{seq.spec.split}/{seq.seq_id}/{index}",
        split=seq.spec.split,
        seq_id=seq.seq_id,
        frame_index=index,
        intent={1: "GO_STRAIGHT", 2: "GO_LEFT", 3: "GO_RIGHT"}[INTENT_FOR.get(seq.spec.profile, 1)],
        speed_mps=math.hypot(float(vel[0]), float(vel[1])),
        accel_mps2=float(acc[0]),
        past=st["past"].astype(np.float64),
        future=None if st["future"] is None else st["future"].astype(np.float64),
        preference=[(score, xy[:20].astype(np.float64)) for score, xy in st["rated"]],
        category=seq.spec.cluster,
        camera_sizes=dict(CAMERA_SIZES),
        numbers={
            (camera, t_s): image_number(seq.number, index + delta, ci)
            for ci, camera in enumerate(CAMERAS)
            for t_s, delta in zip(IMAGE_WINDOW_S, (d for _, d in WINDOW), strict=True)
        },
        calibrations={camera: calibration_truth(camera) for camera in CAMERAS},
    )
