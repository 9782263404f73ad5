"""``wod-e2e``: the Waymo Open Dataset vision-based end-to-end driving release, as downloaded.

``ROOT`` is the flat folder of ``training_*``, ``val_*`` and ``test_*`` TFRecord shards plus the side
files (``val_sequence_name_to_scenario_cluster.json`` gives val sequences their scenario cluster).
The split is the file-name prefix. No TensorFlow: framing and CRCs in :mod:`.tfrecord`, trimmed
protobuf messages in :mod:`.proto`, the cached record index in :mod:`.index`.

Annotation frames. Records are 10 Hz frames named ``<sequence id>-<frame index>``. For each
sequence (sorted by id) the reader yields every ``stride_s`` (10 frames at 1 s) starting at the
first index with a full image window (the sequence's first index + 10), plus every frame with valid
rater scores (val: the frames RFS is computed on; ``--reader-opt rated_frames=0`` turns that off).
A frame's views are the 8 cameras at t = -1.0, -0.5 and 0 s (frame index -10, -5, 0), oldest
first, cameras in the dataset's enum order (FRONT, FRONT_LEFT, FRONT_RIGHT, SIDE_LEFT, SIDE_RIGHT,
REAR_LEFT, REAR, REAR_RIGHT). Calibrations come from the current record, matched by camera name.
The paper captions the training split: ``run`` walks ``training`` unless ``--split`` says otherwise.

Training frames (``purpose="training"``, ``export sft``): every ``stride_s`` from the sequence's
first index (at the native 0.1 s, every record), each with the three front cameras at t = 0 only,
what the paper's planner sees; keys are the annotation frames' keys.

Values. ``past_xy``/``future_xy`` are the 16 past and 20 future 4 Hz states (an empty future, as in
test, gives ``future = None``); ``speed_mps`` is the norm of the last past velocity; ``accel_mps2``
the last past longitudinal acceleration (``accel_x``); preference trajectories with a score >= 0
keep their first 20 points (shorter ones are kept as they are: padding is the metric's business);
placeholders scored -1 are dropped.

Bad input (a CRC mismatch, a truncated record, a record that is not an ``E2EDFrame``, a missing
camera, an absent history frame) becomes a :class:`ReaderIssue` naming the shard, the byte offset
of the record and the reason; the frames that do not need that record are unaffected.

Images stay JPEG bytes until a view is loaded, then decode straight to the requested size (JPEG DCT
scaling). Preparing one frame reads each of its three records once: a small LRU of parsed records
(a few records, ~2.3 MB each) serves the 24 views and the next frame, whose t = -1.0 s record is
this frame's current one.
"""

from __future__ import annotations

import json
import math
import os
from collections import OrderedDict, defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from PIL import Image
from pydantic import Field

from poutine_label.errors import ConfigError
from poutine_label.frames import (
    FUTURE_STEPS,
    PAST_STEPS,
    Frame,
    FrameKey,
    FrameOrIssue,
    RatedTrajectory,
    ReaderIssue,
    View,
)
from poutine_label.images import DEFAULT_MAX_IMAGE_PIXELS, Resize, decode_image_bytes
from poutine_label.plugins import Reader, ReaderOptions
from poutine_label.plugins.options import PluginOptions
from poutine_label.plugins.toolkit import Partition, stride_grid, stride_steps
from poutine_label_wod_e2e.index import (
    SPLITS,
    DatasetIndex,
    IndexEntry,
    IndexProblem,
    IndexStats,
    Shard,
    default_cache_dir,
    discover_shards,
    load_index,
)
from poutine_label_wod_e2e.proto import CAMERAS, INTENT_NAMES, WINDOW
from poutine_label_wod_e2e.records import ParsedRecord, parse_record, split_context_name
from poutine_label_wod_e2e.tfrecord import RecordError, read_record

DATASET = "wod_e2e"
FRAME_HZ = 10
FRONT_CAMERA = "FRONT"
# What a trainer sees (the paper: "only the three front-facing camera images from the current frame").
TRAINING_CAMERAS = ("FRONT", "FRONT_LEFT", "FRONT_RIGHT")
TRAINING_WINDOW: tuple[tuple[float, int], ...] = ((0.0, 0),)
PREFERENCE_POINTS = 20
CLUSTER_FILE = "val_sequence_name_to_scenario_cluster.json"


class WodE2EOptions(PluginOptions):
    """``--reader-opt`` of the ``wod-e2e`` reader."""

    rated_frames: bool = Field(
        True,
        description="also yield the frames with valid rater scores off the stride grid (val: the RFS frames)",
    )


def _where(entry: IndexEntry | IndexProblem) -> tuple[str, str]:
    return str(entry.shard.path), f"offset {entry.offset}"


def _shard_order(p: IndexProblem) -> tuple[str, int]:
    return p.shard.name, p.offset


Sequences = dict[str, dict[str, dict[int, IndexEntry]]]  # split -> sequence id -> frame index -> record


def _group(entries: list[IndexEntry]) -> tuple[Sequences, dict[str, list[ReaderIssue]]]:
    """split -> sequence id -> frame index -> record; a second copy of a frame is reported, not used."""
    sequences: Sequences = defaultdict(lambda: defaultdict(dict))
    duplicates: dict[str, list[ReaderIssue]] = defaultdict(list)
    for e in entries:
        first = sequences[e.shard.split][e.seq_id].setdefault(e.frame_index, e)
        if first is not e:
            reason = f"duplicate frame {e.name}: also at {first.shard.name} offset {first.offset}; this copy is ignored"
            key = str(FrameKey(DATASET, e.shard.split, e.seq_id, e.frame_index))
            duplicates[e.shard.split].append(ReaderIssue(*_where(e), reason, key=key))
    return sequences, duplicates


class _Grouped(NamedTuple):
    problems: list[IndexProblem]
    sequences: Sequences
    duplicates: dict[str, list[ReaderIssue]]


# ------------------------------------------------------------------------------- lazy images
class RecordCache:
    """A few parsed records, least recently used first out; a miss re-reads the record (CRC checked)."""

    def __init__(self, capacity: int = 6, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> None:
        self.capacity = capacity
        self.max_pixels = max_pixels  # the reader's pixel limit, for every image of these records
        self._records: OrderedDict[tuple[str, int], ParsedRecord] = OrderedDict()
        self.reads = 0  # records read from disk (the benchmark and tests look at it)

    def get(
        self, path: Path, offset: int, *, length: int | None = None, name: str | None = None
    ) -> ParsedRecord:
        key = (str(path), offset)
        record = self._records.get(key)
        if record is not None:
            self._records.move_to_end(key)
            return record
        fd = os.open(path, os.O_RDONLY)
        try:
            header, data = read_record(fd, offset, os.fstat(fd).st_size)
        finally:
            os.close(fd)
        self.reads += 1
        if length is not None and header.length != length:
            raise RecordError(
                offset, f"the record is {header.length} bytes, the index says {length} (stale index)"
            )
        try:
            record = parse_record(data, self.max_pixels)
        except ValueError as exc:
            raise RecordError(offset, str(exc), length=header.length) from None
        if name is not None and record.name != name:
            raise RecordError(offset, f"the record is {record.name!r}, the index says {name!r} (stale index)")
        self._records[key] = record
        while len(self._records) > self.capacity:
            self._records.popitem(last=False)
        return record

    def clear(self) -> None:
        self._records.clear()


@dataclass(frozen=True, slots=True)
class WodImage:
    """One camera image inside a record. ``ref`` is ``<shard file>@<byte offset>#<camera>``."""

    ref: str
    path: Path
    offset: int
    camera: str
    cache: RecordCache = field(repr=False, compare=False)

    def load(self, resize: Resize | None = None) -> Image.Image:
        record = self.cache.get(self.path, self.offset)
        data = record.images.get(self.camera)
        if data is None:
            raise RecordError(self.offset, f"no {self.camera} image in the record")
        return decode_image_bytes(data, resize, max_pixels=self.cache.max_pixels)


def image_ref(shard_name: str, offset: int, camera: str) -> str:
    return f"{shard_name}@{offset}#{camera}"


# ------------------------------------------------------------------------------- the reader
class WodE2EReader(Reader[WodE2EOptions]):
    dataset_id = DATASET
    native_stride_s = 1.0 / FRAME_HZ
    annotation_splits = (
        "training",
    )  # the paper captions WOD-E2E (train); val's rated frames are GRPO prompts
    sft_fraction = 0.2  # the paper: 20 % of WOD-E2E frames
    rated_trajectories = True  # val's frames carry the raters' scored trajectories (score, export grpo)
    description = "Waymo Open Dataset vision-based E2E driving: TFRecord shards as downloaded (no TensorFlow)"

    def __init__(self, root: Path, options: ReaderOptions | None = None) -> None:
        super().__init__(root, options)
        self.dataset = DATASET
        self.step = stride_steps(self.options.stride_s, FRAME_HZ, "WOD-E2E")
        self.rated_frames = self.settings.rated_frames
        self.training = self.options.purpose == "training"
        # annotation: 8 cameras at t = -1.0, -0.5, 0 s; training: the 3 front cameras at t = 0
        self.window = TRAINING_WINDOW if self.training else WINDOW
        self.cameras = TRAINING_CAMERAS if self.training else CAMERAS
        self.cache_dir = default_cache_dir(self.options.cache_dir)
        self.records = RecordCache(max_pixels=self.max_image_pixels)
        self.index_stats = IndexStats()
        self._clusters: dict[str, str] | None = None
        # (split, the folder's shards) -> its index grouped: see _grouped
        self._grouped_memo: tuple[tuple[str | None, tuple[Shard, ...]], _Grouped] | None = None

    # ---------------------------------------------------------------- discovery
    def _shards(self) -> list[Shard]:
        if not self.root.is_dir():
            raise ConfigError(
                f"{self.root} is not a folder", hint="--root is the folder of the downloaded shards"
            )
        return discover_shards(self.root)

    def splits(self) -> list[str]:
        present = {s.split for s in self._shards()}
        return [s for s in SPLITS if s in present]

    def index(self, split: str | None = None) -> DatasetIndex:
        """The record index of one split (all when None), from the cache where it is still valid."""
        if split is not None and split not in SPLITS:
            raise ConfigError(f"wod-e2e has no split {split!r}", hint=f"splits are {', '.join(SPLITS)}")
        shards = self._shards()
        chosen = [s for s in shards if split is None or s.split == split]
        index = load_index(self.root, chosen, self.cache_dir, all_shards=shards)
        self.index_stats = index.stats
        return index

    def _grouped(self, split: str | None) -> _Grouped:
        """``index(split)``'s problems and its records grouped by sequence (:func:`_group`), kept
        while the folder's shards (names, sizes, mtimes) stay the same: ``scenarios``,
        ``iter_frames`` and ``count_frames`` of one run load and group the index once."""
        key = (split, tuple(self._shards()))
        if self._grouped_memo is None or self._grouped_memo[0] != key:
            index = self.index(split)
            self._grouped_memo = key, _Grouped(index.problems, *_group(index.entries))
        return self._grouped_memo[1]

    def _cluster_map(self) -> tuple[dict[str, str], ReaderIssue | None]:
        if self._clusters is not None:
            return self._clusters, None
        self._clusters = {}
        path = self.root / CLUSTER_FILE
        if not path.is_file():
            return self._clusters, None
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(data, dict):
                raise ValueError("expected an object mapping sequence ids to clusters")
            for seq_id, value in data.items():
                cluster = value.get("scenario_cluster") if isinstance(value, dict) else value
                if isinstance(cluster, str):
                    self._clusters[str(seq_id)] = cluster
        except (OSError, ValueError) as exc:
            return self._clusters, ReaderIssue(str(path), "", f"scenario clusters not read: {exc}")
        return self._clusters, None

    # ---------------------------------------------------------------- frames
    def scenarios(self, split: str | None = None) -> list[str] | None:
        sequences = self._grouped(split).sequences
        return [seq_id for split_name in SPLITS for seq_id in sorted(sequences[split_name])]

    def iter_frames(
        self, split: str | None = None, scenarios: Sequence[str] | None = None
    ) -> Iterator[FrameOrIssue]:
        part = Partition.of(scenarios)
        problems, sequences, duplicates = self._grouped(split)
        clusters, cluster_issue = self._cluster_map()
        if cluster_issue is not None and part.owns_unscoped_issues:
            yield cluster_issue
        # an issue goes with the sequence it names when that sequence is listed, else with ``()``
        listed = {seq_id for seqs in sequences.values() for seq_id in seqs}
        for split_name in SPLITS:
            for p in sorted((p for p in problems if p.shard.split == split_name), key=_shard_order):
                issue = ReaderIssue(*_where(p), p.reason, key=self._key_hint(split_name, p.name))
                if part.reports(issue, listed):
                    yield issue
            yield from (d for d in duplicates[split_name] if part.reports(d, listed))
            for seq_id, frames in sorted(sequences[split_name].items()):
                if not part.reads(seq_id):
                    continue
                yield from self._sequence(split_name, seq_id, frames, clusters.get(seq_id))

    @classmethod
    def write_sample(cls, directory: Path) -> Path | None:
        from poutine_label_wod_e2e.synthetic import write_wod_e2e_dataset

        return write_wod_e2e_dataset(directory).root

    def count_frames(self, split: str | None = None) -> int | None:
        """Annotation frames ``iter_frames`` will yield (or report as bad input), from the index alone.

        Builds the index if it is not cached yet, so a caller that counts first (the run's ETA)
        also warms the cache for worker processes opening their own readers.
        """
        sequences = self._grouped(split).sequences
        return sum(
            len(self.annotation_indices(frames)) for seqs in sequences.values() for frames in seqs.values()
        )

    def _key_hint(self, split: str, name: str | None) -> str | None:
        if not name:
            return None
        try:
            seq_id, index = split_context_name(name)
            return str(FrameKey(DATASET, split, seq_id, index))
        except ValueError:
            return None

    def annotation_indices(self, frames: dict[int, IndexEntry]) -> list[int]:
        """The stride grid from the first index with a full window, plus rated frames.

        Training frames need no history: their grid starts at the sequence's first index (at the
        native 0.1 s stride, every frame of the sequence); rated frames are not added.
        """
        present = sorted(frames)
        targets = set(stride_grid(present[0] - self.window[0][1], present[-1], self.step))
        if self.rated_frames and not self.training:
            targets |= {i for i, e in frames.items() if e.has_preference}
        return sorted(targets)

    def _sequence(
        self, split: str, seq_id: str, frames: dict[int, IndexEntry], category: str | None
    ) -> Iterator[FrameOrIssue]:
        for index in self.annotation_indices(frames):
            key = FrameKey(DATASET, split, seq_id, index)
            entry = frames.get(index)
            if entry is None:
                yield ReaderIssue(
                    str(self.root),
                    f"sequence {seq_id}",
                    f"frame {seq_id}-{index:03d} is absent (a gap in the log)",
                    key=str(key),
                )
                continue
            yield self._frame(key, entry, frames, category)

    def _frame(
        self, key: FrameKey, entry: IndexEntry, frames: dict[int, IndexEntry], category: str | None
    ) -> FrameOrIssue:
        window: list[tuple[float, IndexEntry]] = []
        for t_s, delta in self.window:
            other = frames.get(entry.frame_index + delta)
            if other is None:
                name = f"{entry.seq_id}-{entry.frame_index + delta:03d}"
                return ReaderIssue(
                    *_where(entry), f"history frame {name} (t = {t_s:+.1f} s) is absent", key=str(key)
                )
            window.append((t_s, other))
        views: list[View] = []
        current: ParsedRecord | None = None
        for t_s, record_entry in window:
            role = "this record" if t_s == 0.0 else f"the t = {t_s:+.1f} s history frame {record_entry.name}"
            try:
                record = self.records.get(
                    record_entry.shard.path,
                    record_entry.offset,
                    length=record_entry.length,
                    name=record_entry.name,
                )
                views.extend(self._views(record_entry, record, t_s))
            except (RecordError, ValueError, OSError) as exc:
                reason = exc.reason if isinstance(exc, RecordError) else str(exc)
                if t_s != 0.0:
                    reason = f"{reason} (in {role}, needed by frame {entry.name})"
                return ReaderIssue(*_where(record_entry), reason, key=str(key))
            current = record
        assert current is not None
        try:
            return self._build(key, entry, current, tuple(views), category)
        except ValueError as exc:
            return ReaderIssue(*_where(entry), str(exc), key=str(key))

    def _views(self, entry: IndexEntry, record: ParsedRecord, t_s: float) -> list[View]:
        if record.duplicate_cameras:
            raise ValueError(f"camera {record.duplicate_cameras[0]} appears twice in frame.images")
        missing = [c for c in self.cameras if c not in record.images]
        if missing:
            raise ValueError(f"missing camera image: no {', '.join(missing)} in frame.images")
        views = []
        for camera in self.cameras:
            width, height = record.image_size(camera)
            source = WodImage(
                image_ref(entry.shard.name, entry.offset, camera),
                entry.shard.path,
                entry.offset,
                camera,
                self.records,
            )
            views.append(View(camera=camera, t_s=t_s, width=width, height=height, source=source))
        return views

    def _build(
        self,
        key: FrameKey,
        entry: IndexEntry,
        record: ParsedRecord,
        views: tuple[View, ...],
        category: str | None,
    ) -> Frame:
        past, future = record.past, record.future
        if len(past.pos_x) != PAST_STEPS or len(past.pos_y) != PAST_STEPS:
            raise ValueError(
                f"past_states has {len(past.pos_x)} x / {len(past.pos_y)} y points, expected {PAST_STEPS}"
            )
        if not len(past.vel_x) or not len(past.vel_y):
            raise ValueError("past_states has no velocity (vel_x, vel_y): the speed is unknown")
        future_xy = None
        if len(future.pos_x) or len(future.pos_y):
            if len(future.pos_x) != FUTURE_STEPS or len(future.pos_y) != FUTURE_STEPS:
                raise ValueError(
                    f"future_states has {len(future.pos_x)} x / {len(future.pos_y)} y points, expected {FUTURE_STEPS}"
                )
            future_xy = future.xy()
        preference = tuple(
            RatedTrajectory(p.score, p.xy(PREFERENCE_POINTS))
            for p in record.preference
            if p.score is not None and p.score >= 0 and min(len(p.pos_x), len(p.pos_y)) > 0
        )
        calibrations = {camera: record.calibration(camera) for camera in self.cameras}
        extras: dict[str, Any] = {"context_name": entry.name, "record": f"{entry.shard.name}@{entry.offset}"}
        if record.intent not in INTENT_NAMES:
            extras["intent_value"] = record.intent
        return Frame(
            key=key,
            views=views,
            past_xy=past.xy(),
            future_xy=future_xy,
            intent=INTENT_NAMES.get(record.intent, "UNKNOWN"),
            speed_mps=math.hypot(float(past.vel_x[-1]), float(past.vel_y[-1])),
            accel_mps2=float(past.accel_x[-1]) if len(past.accel_x) else None,
            front_camera=FRONT_CAMERA,
            prompt_variant="default",
            category=category,
            preference=preference,
            calibrations=calibrations,
            extras=extras,
            origin=_where(entry),
            max_image_pixels=self.max_image_pixels,
        )

    # ---------------------------------------------------------------- refs
    def resolve_image(self, ref: str) -> WodImage:
        """Re-open ``<shard file>@<offset>#<camera>`` (the ``ref`` of a view)."""
        try:
            location, camera = ref.rsplit("#", 1)
            shard_name, offset_text = location.rsplit("@", 1)
            offset = int(offset_text)
        except ValueError:
            raise ValueError(f"not a wod-e2e image ref (<shard>@<offset>#<camera>): {ref!r}") from None
        if shard_name not in {s.name for s in self._shards()} or camera not in CAMERAS:
            raise ValueError(f"image ref {ref!r} names no shard of {self.root} or no known camera")
        return WodImage(ref, self.root / shard_name, offset, camera, self.records)
