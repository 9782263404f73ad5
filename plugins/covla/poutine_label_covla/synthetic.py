"""Writes synthetic CoVLA releases (Full and Mini layouts) from known smooth paths.

Used by the tests, the benchmark and ``poutine-label demo``. Each clip follows one known global
path (:class:`~poutine_label.synthetic.motion.GlobalPath`) and is written as CoVLA writes it:

* an H.264 video of 1928 x 1208 at 20 fps, every frame stamped with ``number_base + frame`` in
  the strip :func:`~poutine_label.synthetic.scene.read_number` reads back after lossy coding (the
  picture scrolls a little each frame, so the encoder and decoder do real work);
* a states record per frame with the 60-point (20 Hz, 0 ... 2.95 s) future in that frame's own
  ego frame (x forward, y left, z up; point 0 is the origin), ``trajectory_count`` shrinking over
  the clip's last 59 frames (``min(60, frames left)``), ``vEgo``/``aEgo`` from the path, and the
  tutorial's camera (K = [[2648, 0, 964], [0, 2648, 604], [0, 0, 1]], 1.22 m above the road, the
  tutorial's small yaw and pitch);
* captions, front_car and traffic_lights files, and the release's metadata files.

Full layout: ``videos/<16 hex>.mp4``, ``states|captions|front_car|traffic_lights/<id>.jsonl`` with one
``{"<frame>": {...}}`` per line, ``metadata.jsonl``. Mini layout: route-named scenes,
``states/<scene>.jsonl`` with ``frame_id``/``image_path`` and a nested ``ego_state``, captions
concatenated without newlines, ``metadata.json``, ``index.csv``, and per scene its frames as
``images/<scene>/NNNN.png``, ``images/<scene>.tar.gz`` or ``video_samples/<scene>.mp4``. PNGs are
slow to write at this size, so only the frames the annotation frames at the default stride show
are written unless ``all_images`` is set.

The returned :class:`CovlaTruth` holds, per clip, the expected annotation frames (1 Hz) with the
exact past, future, speed and acceleration, and the path to compute any other frame's.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import numpy as np
from PIL import Image

from poutine_label.frames import FUTURE_TIMES_S, PAST_TIMES_S
from poutine_label.synthetic.motion import GlobalPath, MotionProfile
from poutine_label.synthetic.scene import STRIP_BITS, render_scene, stamp_into, strip_geometry

FPS = 20
WIDTH, HEIGHT = 1928, 1208
INTRINSIC = [[2648.0, 0.0, 964.0], [0.0, 2648.0, 604.0], [0.0, 0.0, 1.0]]
CAMERA_HEIGHT_M = 1.22
TRAJECTORY_POINTS = 60
PAST_FRAMES, FUTURE_FRAMES, STRIDE_FRAMES = 75, 100, 20
FIRST_FRAME = 80  # the first multiple of the 1 Hz stride with 75 frames of past
DECIMALS = 6  # of the written trajectories (real files print more; 1e-6 m is far below 1 cm)
WHEELBASE_M, STEER_RATIO = 2.7, 15.0


@dataclass(frozen=True)
class KnotProfile(MotionProfile):
    """Speed and yaw rate linear between knots ``((t_s, value), ...)``: smooth paths with known rates."""

    speed_knots: tuple[tuple[float, float], ...] = ()
    yaw_knots: tuple[tuple[float, float], ...] = ((0.0, 0.0),)

    def speed(self, t: np.ndarray) -> np.ndarray:
        ts, vs = zip(*self.speed_knots, strict=True)
        return np.interp(t, ts, vs)

    def yaw_rate(self, t: np.ndarray) -> np.ndarray:
        ts, ws = zip(*self.yaw_knots, strict=True)
        return np.interp(t, ts, ws)

    def accel(self, t: float) -> float:
        ts, vs = zip(*self.speed_knots, strict=True)
        i = int(np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2))
        return float((vs[i + 1] - vs[i]) / (ts[i + 1] - ts[i]))


SCENARIOS: dict[str, KnotProfile] = {
    # 6 m/s, up to 12 m/s (+2 m/s^2), down to 7 m/s (-1.67 m/s^2), straight
    "straight_speed": KnotProfile(
        v0_mps=6.0, speed_knots=((0.0, 6.0), (2.0, 6.0), (5.0, 12.0), (7.0, 12.0), (10.0, 7.0), (60.0, 7.0))
    ),
    # a left curve: yaw rate ramps to 0.3 rad/s, holds, ramps back, while slowing from 10 to 8 m/s
    "curve_left": KnotProfile(
        v0_mps=10.0,
        speed_knots=((0.0, 10.0), (6.0, 8.0), (60.0, 8.0)),
        yaw_knots=((0.0, 0.0), (2.0, 0.0), (4.0, 0.3), (8.0, 0.3), (10.0, 0.0), (60.0, 0.0)),
    ),
    "curve_right": KnotProfile(
        v0_mps=9.0,
        speed_knots=((0.0, 9.0), (60.0, 9.0)),
        yaw_knots=((0.0, 0.0), (3.0, 0.0), (5.0, -0.25), (60.0, -0.25)),
    ),
}
EXPECTED_INTENT = {"straight_speed": "GO_STRAIGHT", "curve_left": "GO_LEFT", "curve_right": "GO_RIGHT"}


def tutorial_extrinsic(yaw_rad: float = 0.0113, pitch_rad: float = -0.0060) -> list[list[float]]:
    """Ego (x fwd, y left, z up) -> OpenCV camera (x right, y down, z fwd), camera 1.22 m up.

    A proper rotation close to the tutorial's printed matrix (row 0 ~ [-0.0113, -0.99994, ...]).
    """
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    cy, sy, cp, sp = math.cos(yaw_rad), math.sin(yaw_rad), math.cos(pitch_rad), math.sin(pitch_rad)
    yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    pitch = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rot = axes @ pitch @ yaw
    centre = np.array([0.0, 0.0, CAMERA_HEIGHT_M])
    ext = np.eye(4)
    ext[:3, :3] = rot
    ext[:3, 3] = -rot @ centre
    return np.round(ext, 8).tolist()


@dataclass(frozen=True)
class CovlaFrameTruth:
    past: np.ndarray  # 16 x 2
    future: np.ndarray  # 20 x 2
    speed_mps: float
    accel_mps2: float
    intent: str


@dataclass
class CovlaClipTruth:
    stem: str
    scenario: str
    n_frames: int
    number_base: int
    path: GlobalPath
    profile: KnotProfile
    source: str  # video | png | tar
    frames: dict[int, CovlaFrameTruth] = field(default_factory=dict)  # annotation frames at 1 Hz

    def number(self, frame: int) -> int:
        """What the strip of video frame ``frame`` encodes."""
        return self.number_base + frame

    def expected(self, t: int) -> CovlaFrameTruth:
        t_s = t / FPS
        return CovlaFrameTruth(
            past=self.path.ego_frame_positions(t_s, t_s + np.array(PAST_TIMES_S)),
            future=self.path.ego_frame_positions(t_s, t_s + np.array(FUTURE_TIMES_S)),
            speed_mps=_speed(self.path, t),
            accel_mps2=self.profile.accel(t_s),
            intent=EXPECTED_INTENT[self.scenario],
        )


@dataclass
class CovlaTruth:
    root: Path
    layout: str
    clips: list[CovlaClipTruth] = field(default_factory=list)

    def clip(self, stem: str) -> CovlaClipTruth:
        return next(c for c in self.clips if c.stem == stem)


def _speed(path: GlobalPath, frame: int) -> float:
    return round(path.speed_at(frame / FPS), DECIMALS)


def trajectory_points(path: GlobalPath, frame: int, n_frames: int) -> list[list[float]]:
    """Frame ``frame``'s ``trajectory``: ``min(60, frames left)`` points at 20 Hz in its ego frame."""
    count = min(TRAJECTORY_POINTS, n_frames - frame)
    t0 = frame / FPS
    xy = path.ego_frame_positions(t0, t0 + np.arange(count) / FPS)
    xyz = np.concatenate([np.round(xy, DECIMALS), np.zeros((count, 1))], axis=1)
    return xyz.tolist()


def _state(
    path: GlobalPath, profile: KnotProfile, frame: int, n_frames: int, extrinsic: Any
) -> dict[str, Any]:
    t = frame / FPS
    speed = _speed(path, frame)
    accel = profile.accel(t)
    yaw_rate = float(profile.yaw_rate(np.array([t]))[0])
    steer = math.degrees(math.atan2(WHEELBASE_M * yaw_rate, max(speed, 0.1))) * STEER_RATIO
    ego = {
        "vEgo": speed,
        "vEgoRaw": speed,
        "aEgo": accel,
        "steeringAngleDeg": round(steer, 4),
        "steeringTorque": 0.0,
        "brake": 0.0,
        "brakePressed": accel < -0.5,
        "gas": round(max(accel, 0.0) / 4.0, 4),
        "gasPressed": accel > 0.1,
        "gearShifter": "drive",
        "leftBlinker": yaw_rate > 0.1,
        "rightBlinker": yaw_rate < -0.1,
        "timestamp": 1657779175000 + frame * 50,
    }
    traj = trajectory_points(path, frame, n_frames)
    return {
        "ego": ego,
        "trajectory": traj,
        "trajectory_count": len(traj),
        "extrinsic_matrix": extrinsic,
        "intrinsic_matrix": INTRINSIC,
    }


def _caption(scenario: str, frame: int, speed: float) -> dict[str, Any]:
    motion = {
        "straight_speed": "moving straight",
        "curve_left": "turning left",
        "curve_right": "turning right",
    }
    plain = (
        f"The ego vehicle is {motion[scenario]} at {speed:.1f} m/s. There is no traffic light in the scene."
    )
    return {
        "plain_caption": plain,
        "rich_caption": plain + " It is sunny. The road is wide.",
        "risk": "to keep a safe distance from the vehicles ahead",
        "risk_correct": True,
        "risk_yes_rate": 0.61,
        "weather": "sunny",
        "weather_rate": 0.9,
        "road": "wide road",
        "road_rate": 0.8,
        "is_tunnel": False,
        "is_tunnel_yes_rate": 0.01,
        "is_highway": False,
        "is_highway_yes_rate": 0.1,
        "has_pedestrian": False,
        "has_pedestrian_yes_rate": 0.02,
        "has_carrier_car": False,
    }


# --------------------------------------------------------------------------------------------- pictures
class _Frames:
    """Frame ``i`` of a clip: one rendered background, scrolled and stamped (fast at 1928 x 1208)."""

    def __init__(self, seed: int, number_base: int) -> None:
        self.number_base = number_base
        self.background = render_scene(WIDTH, HEIGHT, 0, seed=seed)
        yuv = av.VideoFrame.from_image(self.background).reformat(format="yuv420p").to_ndarray()
        self.yuv = np.ascontiguousarray(yuv)
        self.strip_h, self.block_w = strip_geometry(WIDTH, HEIGHT)

    def _shift(self, i: int) -> int:
        return (i * 4) % WIDTH

    def yuv420p(self, i: int) -> np.ndarray:
        """The frame as PyAV's yuv420p ndarray: Y rows, then U and V packed two rows per row."""
        shift = self._shift(i)
        out = self.yuv.copy()
        out[:HEIGHT] = np.roll(self.yuv[:HEIGHT], shift, axis=1)
        half = (HEIGHT // 2, WIDTH // 2)
        u = out[HEIGHT : HEIGHT + HEIGHT // 4].reshape(half)
        v = out[HEIGHT + HEIGHT // 4 :].reshape(half)
        u[:] = np.roll(self.yuv[HEIGHT : HEIGHT + HEIGHT // 4].reshape(half), shift // 2, axis=1)
        v[:] = np.roll(self.yuv[HEIGHT + HEIGHT // 4 :].reshape(half), shift // 2, axis=1)
        number = self.number_base + i
        for bit in range(STRIP_BITS):
            on = (number >> (STRIP_BITS - 1 - bit)) & 1
            x0, x1 = round(bit * self.block_w), round((bit + 1) * self.block_w)
            out[: self.strip_h, x0:x1] = 235 if on else 16
        rows = (self.strip_h + 1) // 2
        u[:rows] = 128
        v[:rows] = 128
        return out

    def rgb(self, i: int) -> Image.Image:
        arr = (
            np.roll(np.asarray(self.background), self._shift(i), axis=1) if i else np.asarray(self.background)
        )
        img = Image.fromarray(np.ascontiguousarray(arr))
        stamp_into(img, self.number_base + i)
        return img


def write_video(path: Path, frames: _Frames, n_frames: int, *, gop: int = 40) -> None:
    """H.264 (libx264, ultrafast), 20 fps, index at the front (``faststart``) like streamed MP4s."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", options={"movflags": "faststart"}) as container:
        stream = container.add_stream("libx264", rate=FPS, options={"preset": "ultrafast", "crf": "23"})
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        stream.codec_context.gop_size = gop
        for i in range(n_frames):
            frame = av.VideoFrame.from_ndarray(frames.yuv420p(i), format="yuv420p")
            frame.pts = i
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _shown_frames(n_frames: int) -> list[int]:
    """The frames the 1 Hz annotation frames show (t - 20, t - 10, t)."""
    shown: set[int] = set()
    for t in range(FIRST_FRAME, n_frames - FUTURE_FRAMES, STRIDE_FRAMES):
        shown.update((t - 20, t - 10, t))
    return sorted(shown)


def _png_bytes(img: Image.Image) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


# --------------------------------------------------------------------------------------------- files
def _jsonl(path: Path, objects: list[Any], *, concatenated: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    sep = "" if concatenated else "\n"
    path.write_text(sep.join(json.dumps(o, separators=(",", ":")) for o in objects) + sep, encoding="utf-8")


def _full_stem(seed: int, index: int, scenario: str) -> str:
    return hashlib.sha256(f"covla-{seed}-{index}-{scenario}".encode()).hexdigest()[:16]


def _mini_stem(index: int) -> str:
    return f"2022-07-{14 + index:02d}--14-32-55--{10 + index}_first"


def write_covla_dataset(
    root: Path,
    *,
    layout: str = "full",
    scenarios: tuple[str, ...] = ("straight_speed", "curve_left"),
    duration_s: float = 12.0,
    mini_sources: tuple[str, ...] = ("png", "video"),
    all_images: bool = False,
    seed: int = 0,
) -> CovlaTruth:
    """Write a synthetic CoVLA release under ``root``; returns the ground truth.

    ``layout``: ``full`` or ``mini``. ``mini_sources`` gives each Mini scene's frames in turn
    (``png``, ``tar`` or ``video``). A clip needs at least 9.05 s (181 frames) for one annotation
    frame, and at most 4095 frames fit the frame numbers.
    """
    if layout not in ("full", "mini"):
        raise ValueError(f"layout must be 'full' or 'mini', got {layout!r}")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    truth = CovlaTruth(root, layout)
    n_frames = round(duration_s * FPS)
    if not PAST_FRAMES < n_frames < 4096:
        raise ValueError(f"a clip of {duration_s} s ({n_frames} frames) is outside 75 ... 4095 frames")
    extrinsic = tutorial_extrinsic()
    meta_rows: list[dict[str, Any]] = []
    for index, scenario in enumerate(scenarios):
        profile = SCENARIOS[scenario]
        path = GlobalPath(profile, 0.0, n_frames / FPS + 0.5)
        stem = _full_stem(seed, index, scenario) if layout == "full" else _mini_stem(index)
        source = "video" if layout == "full" else mini_sources[index % len(mini_sources)]
        clip = CovlaClipTruth(stem, scenario, n_frames, (index + 1) << 12, path, profile, source)
        for t in range(FIRST_FRAME, n_frames - FUTURE_FRAMES, STRIDE_FRAMES):
            clip.frames[t] = clip.expected(t)
        truth.clips.append(clip)
        states = [_state(path, profile, f, n_frames, extrinsic) for f in range(n_frames)]
        captions = [_caption(scenario, f, states[f]["ego"]["vEgo"]) for f in range(n_frames)]
        front_car = [
            {
                "has_lead": False,
                "lead_prob": 0.02,
                "lead_x": None,
                "lead_y": None,
                "lead_speed_kmh": None,
                "lead_a": None,
            }
            for _ in range(n_frames)
        ]
        frames = _Frames(seed + 31 * index, clip.number_base)
        if layout == "full":
            write_video(root / "videos" / f"{stem}.mp4", frames, n_frames)
            _jsonl(root / "states" / f"{stem}.jsonl", [{str(f): _flat(s)} for f, s in enumerate(states)])
            _jsonl(root / "captions" / f"{stem}.jsonl", [{str(f): c} for f, c in enumerate(captions)])
            _jsonl(root / "front_car" / f"{stem}.jsonl", [{str(f): c} for f, c in enumerate(front_car)])
            _jsonl(root / "traffic_lights" / f"{stem}.jsonl", [{str(f): []} for f in range(n_frames)])
            meta_rows.append({"video_id": stem, "file_name": f"videos/{stem}.mp4"})
            continue
        image_path = lambda f, s=stem: f"images/{s}/{f:04d}.png"  # noqa: E731
        records = [{"frame_id": f, "image_path": image_path(f), **_nested(s)} for f, s in enumerate(states)]
        _jsonl(root / "states" / f"{stem}.jsonl", records)
        _jsonl(
            root / "captions" / f"{stem}.jsonl",
            [{"frame_id": f, **c} for f, c in enumerate(captions)],
            concatenated=True,
        )
        _jsonl(
            root / "front_car" / f"{stem}.jsonl", [[{"frame_id": f, **c}] for f, c in enumerate(front_car)]
        )
        _jsonl(root / "traffic_lights" / f"{stem}.jsonl", [[] for _ in range(n_frames)])
        shown = range(n_frames) if all_images else _shown_frames(n_frames)
        if source == "video":
            write_video(root / "video_samples" / f"{stem}.mp4", frames, n_frames)
        elif source == "png":
            for f in shown:
                out = root / image_path(f)
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_bytes(_png_bytes(frames.rgb(f)))
        elif source == "tar":
            (root / "images").mkdir(parents=True, exist_ok=True)
            with tarfile.open(root / "images" / f"{stem}.tar.gz", "w:gz", compresslevel=1) as archive:
                for f in shown:
                    data = _png_bytes(frames.rgb(f))
                    info = tarfile.TarInfo(image_path(f))
                    info.size = len(data)
                    archive.addfile(info, io.BytesIO(data))
        else:
            raise ValueError(f"mini source must be png, tar or video, got {source!r}")
        meta_rows.extend({"video_id": stem, "frame_id": f} for f in range(n_frames))
    if layout == "full":
        _jsonl(root / "metadata.jsonl", meta_rows)
    else:
        meta = {"image_size": [WIDTH, HEIGHT], "frequency": FPS}
        (root / "metadata.json").write_text(json.dumps(meta) + "\n", encoding="utf-8")
        lines = ["video_id,frame_id"] + [f"{r['video_id']},{r['frame_id']}" for r in meta_rows]
        (root / "index.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return truth


def _flat(state: dict[str, Any]) -> dict[str, Any]:
    """The Full release's record: ego fields at the top level next to the trajectory."""
    return {**state["ego"], **{k: v for k, v in state.items() if k != "ego"}}


def _nested(state: dict[str, Any]) -> dict[str, Any]:
    """The Mini release's record: ego fields under ``ego_state``."""
    return {"ego_state": state["ego"], **{k: v for k, v in state.items() if k != "ego"}}
