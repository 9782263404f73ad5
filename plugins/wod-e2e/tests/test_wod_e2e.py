"""The wod-e2e reader against the generator's ground truth: frames, images, dump, index cache, run."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import wod_fixtures
from poutine_label_wod_e2e import CAMERAS, index
from poutine_label_wod_e2e.synthetic import CAMERA_SIZES, CLUSTERS
from typer.testing import CliRunner

from poutine_label.cli.main import app
from poutine_label.frames import Frame, ReaderIssue
from poutine_label.images import ImagePolicy, Resize
from poutine_label.plugins import ReaderOptions, open_reader
from poutine_label.synthetic.scene import read_number


@pytest.fixture(scope="session")
def wod(tmp_path_factory):
    return wod_fixtures.dataset(tmp_path_factory)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """Every reader of a test (also through the CLI) indexes into this test's own cache."""
    monkeypatch.setenv("POUTINE_LABEL_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def frames_of(root, **options):
    return list(open_reader("wod-e2e", root, ReaderOptions(**options)).iter_frames())


def test_frames_match_the_ground_truth_exactly(wod, cache):
    reader = open_reader("wod-e2e", wod.root)
    items = list(reader.iter_frames())
    assert all(isinstance(f, Frame) for f in items), [str(i) for i in items if isinstance(i, ReaderIssue)]
    assert [str(f.key) for f in items] == [t.key for t in wod.frames]
    assert reader.splits() == ["training", "val", "test"]
    assert reader.count_frames() == len(wod.frames) and reader.count_frames("test") == 2
    for frame, truth in zip(items, wod.frames, strict=True):
        assert frame.key.split == truth.split and frame.key.scenario_id == truth.seq_id
        np.testing.assert_array_equal(frame.past_xy, truth.past)
        if truth.future is None:
            assert frame.future_xy is None
        else:
            np.testing.assert_array_equal(frame.future_xy, truth.future)
        assert frame.intent == truth.intent
        assert frame.speed_mps == truth.speed_mps and frame.accel_mps2 == truth.accel_mps2
        assert frame.category == truth.category
        assert [(p.score, p.trajectory_xy.tolist()) for p in frame.preference] == [
            (s, xy.tolist()) for s, xy in truth.preference
        ]
        assert frame.front_camera == "FRONT" and frame.prompt_variant == "default"
        assert [(v.camera, v.t_s) for v in frame.view_order()] == [
            (c, t) for t in (-1.0, -0.5, 0.0) for c in CAMERAS
        ]
        assert all((v.width, v.height) == CAMERA_SIZES[v.camera] for v in frame.views)
        for camera, cal in frame.calibrations.items():  # matched by name, although listed in another order
            want = truth.calibrations[camera]
            assert (cal.width, cal.height) == (want["width"], want["height"])
            np.testing.assert_array_equal(cal.model.extrinsic, want["extrinsic"])
            np.testing.assert_array_equal(cal.model.intrinsic, want["intrinsic"])


def test_the_preference_rules_placeholders_short_and_zero_scores(wod, cache):
    frames = {str(f.key): f for f in frames_of(wod.root, stride_s=1.0) if isinstance(f, Frame)}
    rated = [k for k, f in frames.items() if f.preference]
    assert len(rated) == 2  # one per val sequence; placeholders (-1) are dropped everywhere else
    for key in rated:
        scores = [p.score for p in frames[key].preference]
        assert scores == [10.0, 6.5, 0.0]  # a 0.0 score is valid (>= 0)
        assert [len(p.trajectory_xy) for p in frames[key].preference] == [
            20,
            20,
            11,
        ]  # first 20 of 21; short kept
    # the second val sequence starts at index 3 (grid 13, 23, 33) and is rated at 27: still yielded
    without = {str(f.key) for f in frames_of(wod.root, extra={"rated_frames": "0"}) if isinstance(f, Frame)}
    assert set(frames) - without == {k for k in rated if k.endswith("/27")} != set()


def test_stride_and_split_options(wod, cache):
    two_hz = [f for f in frames_of(wod.root, stride_s=0.5) if isinstance(f, Frame)]
    val = open_reader("wod-e2e", wod.root).iter_frames("val")
    assert {f.key.split for f in val} == {"val"}
    training = [f.key.frame_index for f in two_hz if f.key.split == "training"][:5]
    assert training == [10, 15, 20, 25, 30]
    from poutine_label.errors import ConfigError

    with pytest.raises(ConfigError, match=r"multiple of 0\.1 s"):
        open_reader("wod-e2e", wod.root, ReaderOptions(stride_s=0.25))
    with pytest.raises(ConfigError, match=r"reader wod-e2e: unknown option 'nope'"):
        open_reader("wod-e2e", wod.root, ReaderOptions(extra={"nope": "1"}))
    with pytest.raises(ConfigError, match=r"reader wod-e2e: option rated_frames='maybe' is not a boolean"):
        open_reader("wod-e2e", wod.root, ReaderOptions(extra={"rated_frames": "maybe"}))
    assert (
        open_reader("wod-e2e", wod.root, ReaderOptions(extra={"rated_frames": "off"})).rated_frames is False
    )


def test_views_decode_to_the_right_camera_and_time_lazily_and_to_size(wod, cache):
    reader = open_reader("wod-e2e", wod.root)
    frame = next(f for f in reader.iter_frames("val") if isinstance(f, Frame) and f.preference)
    truth = wod.frame(str(frame.key))
    reads = reader.records.reads
    policy = ImagePolicy()
    for view in frame.view_order():
        resize = policy.resize_for(is_current_front=view is frame.current_front)
        img = view.load(resize)
        assert img.size == resize.output_size(view.width, view.height)
        assert read_number(img) == truth.numbers[(view.camera, view.t_s)], view.label
    assert reader.records.reads == reads, "the three records were read once, while the frame was built"
    ref = frame.current_front.source.ref
    assert ref.startswith("val_") and ref.endswith("#FRONT")
    again = open_reader("wod-e2e", wod.root).resolve_image(ref).load(Resize("fit", 128, 128))
    assert read_number(again) == truth.numbers[("FRONT", 0.0)] and max(again.size) == 128
    with pytest.raises(ValueError):
        reader.resolve_image("../etc/passwd@0#FRONT")


def test_dump_lists_every_frame_with_exact_values(wod, cache):
    result = CliRunner().invoke(app, ["datasets", "dump", "wod-e2e", "--root", str(wod.root)])
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["key"] for r in records] == [t.key for t in wod.frames]
    for rec, truth in zip(records, wod.frames, strict=True):
        assert rec["past"] == truth.past.tolist()
        assert rec["future"] == (None if truth.future is None else truth.future.tolist())
        assert (rec["intent"], rec["speed_mps"], rec["category"]) == (
            truth.intent,
            truth.speed_mps,
            truth.category,
        )
        assert rec["preference"] == [{"score": s, "trajectory": xy.tolist()} for s, xy in truth.preference]
        assert [(v["camera"], v["t_s"], v["width"], v["height"]) for v in rec["views"]] == [
            (c, t, *CAMERA_SIZES[c]) for t in (-1.0, -0.5, 0.0) for c in CAMERAS
        ]
    assert {r["category"] for r in records} - {None} <= set(CLUSTERS)


def test_dump_images_writes_the_right_image_for_each_camera_and_time(wod, cache, tmp_path):
    out = tmp_path / "png"
    result = CliRunner().invoke(
        app,
        [
            "datasets",
            "dump",
            "wod-e2e",
            "--root",
            str(wod.root),
            "--split",
            "val",
            "--limit",
            "1",
            "--images",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    (rec,) = [json.loads(line) for line in result.stdout.splitlines()]
    truth = wod.frame(rec["key"])
    from PIL import Image

    assert len(rec["views"]) == 24
    for view in rec["views"]:
        with Image.open(view["path"]) as img:
            assert img.size == (view["width"], view["height"]) == CAMERA_SIZES[view["camera"]]
            assert read_number(img) == truth.numbers[(view["camera"], view["t_s"])]


def test_the_index_is_cached_outside_the_dataset_and_reused(wod, cache, monkeypatch):
    before = sorted(os.listdir(wod.root))
    first = open_reader("wod-e2e", wod.root)
    list(first.iter_frames())
    assert sorted(first.index_stats.scanned) == sorted(p.name for p in wod.shards)
    assert first.index_stats.cache_dir.is_relative_to(cache)
    assert sorted(os.listdir(wod.root)) == before, "nothing is written into the dataset folder"

    def no_scan(shard):
        raise AssertionError(f"{shard.name} was scanned again")

    monkeypatch.setattr(index, "scan_shard", no_scan)
    second = open_reader("wod-e2e", wod.root)
    assert [str(f.key) for f in second.iter_frames()] == [t.key for t in wod.frames]
    assert second.index_stats.scanned == [] and len(second.index_stats.cached) == len(wod.shards)


def test_a_changed_shard_is_rescanned_alone(wod, cache, tmp_path):
    root = wod_fixtures.copy_dataset(wod, tmp_path / "ds")
    list(open_reader("wod-e2e", root).iter_frames())
    touched = root / wod.shards[0].name
    st = touched.stat()
    os.utime(touched, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    reader = open_reader("wod-e2e", root)
    list(reader.iter_frames())
    assert reader.index_stats.scanned == [touched.name]
    # a real change: drop a record; the rescan sees it
    name = next(n for n, r in wod.records.items() if r.shard == touched.name and n.endswith("-015"))
    recs = wod_fixtures.shard_records(touched)
    wod_fixtures.write_shard(touched, [d for off, d in recs if off != wod.records[name].offset])
    reader = open_reader("wod-e2e", root)
    items = list(reader.iter_frames())
    assert reader.index_stats.scanned == [touched.name]
    issues = [i for i in items if isinstance(i, ReaderIssue)]
    assert [i.key for i in issues] == sorted(wod_fixtures.dependent_keys(wod, name))
    # a deleted shard's cache file goes away
    touched.unlink()
    reader = open_reader("wod-e2e", root)
    list(reader.iter_frames())
    assert f"{touched.name}.parquet" not in os.listdir(reader.index_stats.cache_dir)


def test_one_reader_loads_the_index_once_while_its_shards_stay_the_same(wod, cache, tmp_path, monkeypatch):
    root = wod_fixtures.copy_dataset(wod, tmp_path / "ds")
    reader = open_reader("wod-e2e", root)
    loads, load = [], reader.index
    monkeypatch.setattr(reader, "index", lambda split=None: loads.append(split) or load(split))
    listed = reader.scenarios()
    assert [str(f.key) for f in reader.iter_frames(None, listed)] == [t.key for t in wod.frames]
    assert reader.count_frames() == len(wod.frames) and loads == [None]
    touched = root / wod.shards[0].name
    st = touched.stat()
    os.utime(touched, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert reader.count_frames() == len(wod.frames) and loads == [None, None]
    assert reader.index_stats.scanned == [touched.name]


def run_cli(root, store, *options):
    """``poutine-label run --dataset wod-e2e --root ROOT --store STORE --format json OPTIONS...``."""
    args = ["run", "--dataset", "wod-e2e", "--root", str(root), "--store", str(store), "--format", "json"]
    return CliRunner().invoke(app, [*args, *options])


def test_run_end_to_end_with_the_scripted_engine(wod, cache, tmp_path, scripted_engine):
    from poutine_label.pipeline import NO_FUTURE_REASON
    from poutine_label.store import CaptionStore

    store = tmp_path / "store"
    result = run_cli(wod.root, store, "--engine", "scripted", "--model", "scripted-model")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    # without --split: the training split only, as the paper captioned WOD-E2E
    training = sum(t.split == "training" for t in wod.frames)
    assert (report["captions"], report["skipped"], report["bad_input"]) == (training, 0, 0)
    assert {r["split"] for r in CaptionStore.open(store).iter_captions()} == {"training"}
    for split in ("val", "test"):
        result = run_cli(
            wod.root, store, "--engine", "scripted", "--model", "scripted-model", "--split", split
        )
        assert result.exit_code == 0, result.output
    tests = sum(t.future is None for t in wod.frames)
    assert CaptionStore.open(store).count("captions") == len(wod.frames) - tests
    con = CaptionStore.open(store).connect()
    skipped = con.execute("SELECT frame_key, reason FROM frames WHERE status = 'skipped'").fetchall()
    assert sorted(k for k, _ in skipped) == sorted(t.key for t in wod.frames if t.future is None)
    assert all(r == NO_FUTURE_REASON for _, r in skipped)
    row = next(CaptionStore.open(store).iter_captions())
    assert len(row["images"]) == 24


@pytest.mark.slow
def test_run_with_the_tiny_transformers_model(wod, cache, tmp_path, tiny_model_dir):
    pytest.importorskip("torch")
    store = tmp_path / "store"
    result = run_cli(
        wod.root,
        store,
        *("--engine", "transformers", "--model", str(tiny_model_dir)),
        *("--split", "val", "--limit", "1", "--max-attempts", "1"),
    )
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["status"] == "completed" and report["captions"] + report["failures"] == 1
