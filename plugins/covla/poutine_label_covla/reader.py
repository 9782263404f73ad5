"""``covla``: the CoVLA release as downloaded (Full or Mini) as annotation frames.

For each scene (sorted by id) the reader parses the states file (and the captions, if present),
checks its record count against the video's header, picks the annotation frames, rebuilds their
4 Hz past and future (:mod:`.trajectory`), derives the intent (the core's rule:
``poutine_label.plugins.toolkit.intent_from_future``) and yields the
clip's frames. Their views share the clip's :class:`~.clip.ClipFrames`: the first image looked at
decodes the clip in one pass (:mod:`.video`), keeping only the frames the clip's annotation
frames show, so whatever never looks at pixels (dump without images, prompt, dry runs, resumed
runs, other workers' clips) decodes nothing, and memory holds one clip's kept frames at a time.

Annotation frames: every ``stride_s`` (1 s = 20 frames by default), aligned to frame 0, that have
the whole -3.75 ... +5 s span inside the clip (frames ``t-75 ... t+100``) and trajectories that
chain over it. Each has three views of the front camera, t = -1.0, -0.5, 0 s (video frames t-20,
t-10, t), the ``covla`` prompt variant (shipped here: ``PROMPT_VARIANTS``), ``speed_mps = vEgo`` and ``accel_mps2 = aEgo`` of frame t,
the front camera's calibration from frame t's record, and CoVLA's own caption record (when
present) in ``extras["covla_caption"]``. Keys are ``covla/train/<scene id>/<frame>``: CoVLA has
no official split, so every frame is in ``train``.

Reader options (``--reader-opt``): ``layout=full|mini`` (default: detected),
``mini_source=png|tar|video`` (default: the first present), ``turn_threshold_rad`` (intent rule).

Bad input is yielded as a :class:`~poutine_label.frames.ReaderIssue`: a missing states file or
video, a video that does not open (garbage, truncated before its index), a states file whose
record count differs from the video header's frame count (the whole clip is skipped: the
alignment is in doubt); a malformed or frame-less JSON record (only that record is lost); an
annotation frame without a state record, a speed, a chainable trajectory or a PNG (only that frame
is lost). What only decoding shows is reported per annotation frame: a video truncated after its
index or damaged part way (a corrupt packet, a decoder error, fewer decoded frames than the states
file has) keeps the frames before the damage, and every annotation frame whose window reaches a
frame after it is named with the video, that frame and "the video ends at frame N (...)". Until
the clip has been read (the first image load), its frames are yielded and a lost frame's image
load fails with an ``OSError`` saying the same, which the pipeline and ``datasets dump --images``
report as that frame's bad input; after it, the reader yields a ``ReaderIssue`` instead of the
frame. With ``purpose="training"`` (``export sft``, which writes the images anyway) the clip is
read before its first frame is yielded, so every lost frame is a ``ReaderIssue``. A clip that
decodes to more frames than the states file has fails every image load (the alignment is in doubt).
"""

from __future__ import annotations

import math
from collections.abc import Generator, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BeforeValidator, Field

from poutine_label.frames import (
    CameraCalibration,
    Frame,
    FrameKey,
    FrameOrIssue,
    ImageSource,
    ReaderIssue,
    View,
)
from poutine_label.images import FileImage, Resize
from poutine_label.plugins import Reader, ReaderOptions
from poutine_label.plugins.options import PluginOptions, lower
from poutine_label.plugins.toolkit import (
    IMAGE_WINDOW_S,
    TURN_THRESHOLD_RAD,
    Partition,
    grid_offsets,
    intent_from_future,
    stride_grid,
    stride_steps,
)
from poutine_label_covla.camera import FRONT, calibration_from_record
from poutine_label_covla.clip import ClipFrameImage, ClipFrames
from poutine_label_covla.jsonstream import FrameRecords, read_frame_records
from poutine_label_covla.layout import FULL, Layout, Scene, discover
from poutine_label_covla.trajectory import (
    FPS,
    FUTURE_FRAMES,
    PAST_FRAMES,
    ChainError,
    reconstruct,
    usable_trajectory,
)
from poutine_label_covla.video import (
    ArchiveFrameImage,
    DecodeStats,
    MediaError,
    VideoClip,
    VideoFrameImage,
)

DATASET = "covla"
SPLIT = "train"
PROMPT_VARIANT = "covla"
# The paper's CoVLA prompts (Poutine, appendix figures: "changed for CoVLA", "adjusted accordingly for
# pre-training on CoVLA data"): the phrases the ``default`` variants of prompts/annotation and
# prompts/sft say otherwise. Shipped with the reader (``Reader.prompt_variants``); the text is
# hashed into caption ids, so a change here is a new caption id.
PROMPT_VARIANTS: dict[str, dict[str, dict[str, str]]] = {
    "annotation": {
        PROMPT_VARIANT: {
            "scenario_kind": "left-hand-side driving scenarios",
            "image_kind": "front-view images",
        }
    },
    "sft": {
        PROMPT_VARIANT: {
            "image_input": "3 frames of front-view images collected from the ego-vehicle over the last 1 second"
        }
    },
}
WINDOW_OFFSETS = grid_offsets(IMAGE_WINDOW_S, FPS)  # -20, -10, 0


class CovlaOptions(PluginOptions):
    """``--reader-opt`` of the ``covla`` reader."""

    layout: Annotated[Literal["full", "mini"] | None, BeforeValidator(lower)] = Field(
        None, description="the release's layout (default: detected, videos/ means Full)"
    )
    mini_source: Annotated[Literal["png", "tar", "video"] | None, BeforeValidator(lower)] = Field(
        None, description="Mini's frame source (default: PNGs, else the image archive, else the video sample)"
    )
    turn_threshold_rad: float = Field(
        TURN_THRESHOLD_RAD,
        gt=0.0,
        le=3.1416,
        description="heading change at the end of the 5 s future above which the derived intent is a turn",
    )


@dataclass
class _Loaded:
    """A clip's parsed files and sizes, after the file-level checks passed."""

    states: FrameRecords
    captions: dict[int, dict[str, Any]]
    n_frames: int
    size: tuple[int, int]  # the frames' native size (the video's own, or Mini's image_size)
    calibration_size: tuple[int, int]  # the image size K belongs to


@dataclass
class _Prepared:
    """An annotation frame before its images are read."""

    t: int
    past: np.ndarray
    future: np.ndarray
    intent: str
    speed: float
    accel: float | None
    calibration: CameraCalibration | None
    caption: dict[str, Any] | None


class CovlaReader(Reader[CovlaOptions]):
    dataset_id: ClassVar[str] = DATASET
    # Training frames have the annotation frames' inputs (the front camera at t = -1.0, -0.5, 0 s,
    # the rebuilt past and future), so ``purpose`` changes only the stride the caller asks and when
    # a clip is decoded (training: before its frames are yielded, so lost frames are ReaderIssues).
    native_stride_s: ClassVar[float | None] = 1.0 / FPS
    sft_fraction: ClassVar[float] = 0.1  # the paper: 10 % of CoVLA frames
    prompt_variants: ClassVar[Mapping[str, Mapping[str, Mapping[str, str]]]] = PROMPT_VARIANTS
    description: ClassVar[str] = "CoVLA full release or Mini as downloaded (videos or PNGs, states, captions)"

    def __init__(self, root: Path, options: ReaderOptions | None = None) -> None:
        super().__init__(root, options)
        self.layout_option = self.settings.layout
        self.mini_source = self.settings.mini_source
        self.turn_threshold_rad = self.settings.turn_threshold_rad
        self.stride_frames = stride_steps(self.options.stride_s, FPS, "CoVLA")
        self.decode_stats = DecodeStats()  # summed over the clips decoded so far (the benchmark reads it)
        self._found: Layout | None = None  # see _layout

    # ------------------------------------------------------------------ contract
    def splits(self) -> list[str]:
        return [SPLIT]

    def scenarios(self, split: str | None = None) -> list[str] | None:
        if split not in (None, SPLIT):
            return []
        try:
            layout = self._layout()
        except (FileNotFoundError, ValueError):
            return []  # iter_frames(split, ()) reports why
        return [scene.scenario_id for scene in layout.scenes]

    def iter_frames(
        self, split: str | None = None, scenarios: Sequence[str] | None = None
    ) -> Iterator[FrameOrIssue]:
        if split not in (None, SPLIT):
            return
        part = Partition.of(scenarios)
        try:
            layout = self._layout()
        except (FileNotFoundError, ValueError) as exc:
            if part.owns_unscoped_issues:
                yield ReaderIssue(str(self.root), "", str(exc))
            return
        if not layout.scenes and part.owns_unscoped_issues:
            yield ReaderIssue(
                str(self.root), "", "no CoVLA scenes found (no states/*.jsonl and no videos or images)"
            )
        for scene in layout.scenes:
            if not part.reads(scene.scenario_id):
                continue  # another partition's clip: not even its states file is read
            yield from self._scene(layout, scene)

    def _layout(self) -> Layout:
        """The release's scenes, found once per reader (``scenarios`` lists them, then each
        partition's ``iter_frames`` reads its own). Raises ``FileNotFoundError`` or ``ValueError``
        for a folder that is not a CoVLA release."""
        if self._found is None:
            self._found = discover(self.root, self.layout_option, self.mini_source)
        return self._found

    @classmethod
    def write_sample(cls, directory: Path) -> Path | None:
        from poutine_label_covla.synthetic import write_covla_dataset

        return write_covla_dataset(directory).root

    def resolve_image(self, ref: str) -> ImageSource:
        rel, _, fragment = ref.partition("#")
        path = (self.root / rel).resolve()
        if not path.is_relative_to(self.root.resolve()):
            raise ValueError(f"image path {ref!r} leaves the dataset folder")
        if not path.is_file():
            raise FileNotFoundError(f"{rel!r} not found under {self.root}")
        if not fragment:
            return FileImage(path, ref, self.max_image_pixels)
        if not fragment.startswith("frame=") or not fragment[6:].isdigit():
            raise ValueError(f"not a covla image ref: {ref!r}")
        index = int(fragment[6:])
        if rel.endswith(".tar.gz"):
            return ArchiveFrameImage(path, index, ref, self.max_image_pixels)
        return VideoFrameImage(path, index, ref)

    # ------------------------------------------------------------------ one scene
    def _rel(self, path: Path) -> str:
        try:
            return path.relative_to(self.root).as_posix()
        except ValueError:
            return str(path)

    def _scene(self, layout: Layout, scene: Scene) -> Iterator[FrameOrIssue]:
        """One clip: check and parse its files, prepare its frames, read its images, yield."""
        loaded = yield from self._load(layout, scene)
        if loaded is None:
            return
        prepared: list[_Prepared] = []
        for item in self._prepare(scene, loaded):
            if isinstance(item, ReaderIssue):
                yield item
            else:
                prepared.append(item)
        if not prepared:
            return
        clip = None
        media = scene.video if scene.source_kind == "video" else scene.image_tar
        if media is not None and scene.source_kind in ("video", "tar"):
            clip = ClipFrames(
                media,
                scene.source_kind,
                self._wants(prepared),
                loaded.n_frames,
                self.decode_stats,
                self.max_image_pixels,
            )
            if self.options.purpose == "training":
                clip.read()  # export writes these images anyway: name the lost frames before yielding
        for p in prepared:
            key = FrameKey(DATASET, SPLIT, scene.scenario_id, p.t)
            try:
                views = tuple(
                    self._view(scene, loaded, clip, p.t + o, t_s, is_current=o == 0)
                    for o, t_s in zip(WINDOW_OFFSETS, IMAGE_WINDOW_S, strict=True)
                )
            except _MissingImage as exc:
                yield ReaderIssue(
                    exc.file, f"frame {exc.frame}", f"{exc.reason}: frame {p.t} is skipped", key=str(key)
                )
                continue
            try:
                frame = Frame(
                    key=key,
                    views=views,
                    past_xy=p.past,
                    future_xy=p.future,
                    intent=p.intent,
                    speed_mps=p.speed,
                    accel_mps2=p.accel,
                    front_camera=FRONT,
                    prompt_variant=PROMPT_VARIANT,
                    calibrations={FRONT: p.calibration} if p.calibration is not None else {},
                    extras={"covla_caption": p.caption} if p.caption is not None else {},
                    origin=(str(scene.states), f"frame {p.t}"),
                    max_image_pixels=self.max_image_pixels,
                )
            except ValueError as exc:  # a value the store cannot hold (NaN speed, ...)
                yield ReaderIssue(
                    str(scene.states), f"frame {p.t}", f"{exc}: frame {p.t} is skipped", key=str(key)
                )
                continue
            yield frame

    def _load(self, layout: Layout, scene: Scene) -> Generator[ReaderIssue, None, _Loaded | None]:
        """The clip's records and sizes after the file-level checks; ``None`` when the clip is skipped."""
        states_file = str(scene.states)
        if not scene.states.is_file():
            yield ReaderIssue(states_file, "", "states file not found: the clip is skipped")
            return None
        if scene.source_kind is None:
            folder = "videos" if layout.kind == FULL else "video_samples"
            what = "video" if layout.kind == FULL else "frames (no images/<scene>/, .tar.gz or video sample)"
            yield ReaderIssue(
                str(self.root / folder / f"{scene.stem}.mp4"), "", f"{what} not found: the clip is skipped"
            )
            return None
        try:
            states = read_frame_records(scene.states)
        except (OSError, UnicodeDecodeError) as exc:
            yield ReaderIssue(states_file, "", f"cannot read the states file ({exc}): the clip is skipped")
            return None
        for where, reason in states.problems:
            yield ReaderIssue(states_file, where, f"{reason}; that record is skipped")
        if states.records and max(states.records) >= states.objects:
            yield ReaderIssue(
                states_file,
                f"frame {max(states.records)}",
                f"frame id beyond the file's {states.objects} records (ids run 0 ... N-1): the clip is skipped",
            )
            return None
        captions = yield from self._captions(scene)
        size = layout.native_size
        calibration_size = layout.native_size  # Mini: metadata.json's image_size
        if scene.source_kind == "video":
            assert scene.video is not None
            try:
                with VideoClip(scene.video) as clip:  # the header only: size and frame count
                    size, header_frames = (clip.width, clip.height), clip.header_frames
            except MediaError as exc:
                yield ReaderIssue(str(scene.video), "", f"{exc.reason}: the clip is skipped")
                return None
            if header_frames is not None and header_frames != states.objects:
                yield ReaderIssue(
                    states_file,
                    "",
                    f"{states.objects} frame records, but {self._rel(scene.video)} has {header_frames} frames: "
                    "the clip is skipped",
                )
                return None
            if layout.kind == FULL:  # K belongs to the recorded stream, which the Full video is
                calibration_size = size
        return _Loaded(states, captions, states.objects, size, calibration_size)

    def _captions(self, scene: Scene) -> Generator[ReaderIssue, None, dict[int, dict[str, Any]]]:
        """Caption records by frame id (a generator that *returns* them after yielding its issues)."""
        if scene.captions is None:
            return {}
        try:
            captions = read_frame_records(scene.captions)
        except (OSError, UnicodeDecodeError) as exc:
            yield ReaderIssue(
                str(scene.captions), "", f"cannot read the captions file ({exc}); captions are left out"
            )
            return {}
        for where, reason in captions.problems:
            yield ReaderIssue(str(scene.captions), where, f"{reason}; that caption is left out")
        return captions.records

    def _prepare(self, scene: Scene, loaded: _Loaded) -> Iterator[_Prepared | ReaderIssue]:
        """The clip's annotation frames with trajectories, intent, speed and camera; no pixels yet."""
        states = loaded.states
        states_file = str(states.path)
        trajectories = {}
        for f, record in states.records.items():
            traj = usable_trajectory(record)
            if traj is not None:
                trajectories[f] = traj
        # every stride from frame 0, with the whole -3.75 ... +5 s span inside the clip
        last = loaded.n_frames - 1 - FUTURE_FRAMES
        for t in stride_grid(PAST_FRAMES, last, self.stride_frames, origin=0):
            key = str(FrameKey(DATASET, SPLIT, scene.scenario_id, t))
            rec = states.records.get(t)
            if rec is None:
                if t not in states.broken_frames:  # a broken record naming t was reported already
                    yield ReaderIssue(
                        states_file, f"frame {t}", "no state record: the frame is skipped", key=key
                    )
                continue
            speed = rec.get("vEgo")
            if isinstance(speed, bool) or not isinstance(speed, int | float) or not math.isfinite(speed):
                reason = f"vEgo is {speed!r}, not a number: the frame is skipped"
                yield ReaderIssue(states_file, f"frame {t}", reason, key=key)
                continue
            accel = rec.get("aEgo")
            accel = float(accel) if isinstance(accel, int | float) and not isinstance(accel, bool) else None
            try:
                rebuilt = reconstruct(trajectories, t, loaded.n_frames)
            except ChainError as exc:
                reason = f"cannot rebuild the trajectories ({exc}): the frame is skipped"
                yield ReaderIssue(states_file, f"frame {t}", reason, key=key)
                continue
            yield _Prepared(
                t=t,
                past=rebuilt.past_xy,
                future=rebuilt.future_xy,
                intent=intent_from_future(rebuilt.future_xy, self.turn_threshold_rad),
                speed=float(speed),
                accel=accel,
                calibration=calibration_from_record(rec, *loaded.calibration_size),
                caption=loaded.captions.get(t),
            )

    def _roles(self) -> tuple[Resize | None, Resize | None]:
        policy = self.options.image_policy
        if policy is None:
            return None, None
        return policy.resize_for(is_current_front=True), policy.resize_for(is_current_front=False)

    def _wants(self, frames: list[_Prepared]) -> dict[int, set[Resize | None]]:
        current, other = self._roles()
        wants: dict[int, set[Resize | None]] = {}
        for p in frames:
            for o in WINDOW_OFFSETS:
                wants.setdefault(p.t + o, set()).add(current if o == 0 else other)
        return wants

    def _view(
        self, scene: Scene, loaded: _Loaded, clip: ClipFrames | None, f: int, t_s: float, *, is_current: bool
    ) -> View:
        width, height = loaded.size
        if clip is None:  # Mini PNGs: each file opened when it is loaded
            path = self._png_path(scene, loaded.states, f)
            if not path.is_file():
                raise _MissingImage(str(path), f, "image not found")
            return View(FRONT, t_s, width, height, FileImage(path, self._rel(path), self.max_image_pixels))
        lost = clip.lost(f)  # known once the clip has been read (by an earlier frame's load)
        if lost is not None:
            raise _MissingImage(str(clip.path), f, lost)
        current, other = self._roles()
        source = ClipFrameImage(
            clip, f, current if is_current else other, f"{self._rel(clip.path)}#frame={f}"
        )
        return View(FRONT, t_s, width, height, source)

    def _png_path(self, scene: Scene, states: FrameRecords, f: int) -> Path:
        assert scene.image_dir is not None
        rec = states.records.get(f) or {}
        named = rec.get("image_path")
        if isinstance(named, str) and named:
            path = (self.root / named).resolve()
            if path.is_relative_to(self.root.resolve()):
                return path
        return scene.image_dir / f"{f:04d}.png"


class _MissingImage(Exception):
    def __init__(self, file: str, frame: int, reason: str) -> None:
        super().__init__(reason)
        self.file, self.frame, self.reason = file, frame, reason
