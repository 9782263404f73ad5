"""The CoVLA reader on generated releases (Full and Mini): dump vs the known path, images, bad input, runs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from poutine_label_covla.synthetic import INTRINSIC, CovlaTruth, write_covla_dataset

from poutine_label.cli.main import app
from poutine_label.errors import ConfigError
from poutine_label.frames import Frame, ReaderIssue
from poutine_label.images import ImagePolicy
from poutine_label.plugins import ReaderOptions, open_reader
from poutine_label.prompts import render_annotation_prompt
from poutine_label.synthetic.scene import read_number

CM = 0.01
OFFSETS = {-1.0: -20, -0.5: -10, 0.0: 0}
SCRIPTED = ["-e", "scripted", "-m", "scripted-model"]


@pytest.fixture(scope="module")
def full(tmp_path_factory) -> CovlaTruth:
    return write_covla_dataset(tmp_path_factory.mktemp("covla-full"))


@pytest.fixture(scope="module")
def mini(tmp_path_factory) -> CovlaTruth:
    return write_covla_dataset(
        tmp_path_factory.mktemp("covla-mini"),
        layout="mini",
        scenarios=("straight_speed", "curve_right", "curve_left"),
        mini_sources=("png", "tar", "video"),
    )


def _dump(runner, root: Path, *extra: str) -> tuple[list[dict], str, int]:
    result = runner.invoke(app, ["datasets", "dump", "covla", "--root", str(root), *extra])
    return [json.loads(line) for line in result.stdout.splitlines()], result.stderr, result.exit_code


def _check_against_truth(records: list[dict], truth: CovlaTruth) -> float:
    expected = {(c.stem, t) for c in truth.clips for t in c.frames}
    assert {(r["scenario_id"], r["frame_index"]) for r in records} == expected
    worst = 0.0
    for rec in records:
        clip = truth.clip(rec["scenario_id"])
        want = clip.frames[rec["frame_index"]]
        assert rec["key"] == f"covla/train/{rec['scenario_id']}/{rec['frame_index']}"
        assert rec["speed_mps"] == want.speed_mps
        assert rec["intent"] == want.intent
        for got, ref in ((rec["past"], want.past), (rec["future"], want.future)):
            worst = max(worst, float(np.abs(np.asarray(got) - ref).max()))
    assert worst < CM
    return worst


# --------------------------------------------------------------------------------------------- layouts
def test_full_release_dump_matches_the_known_path_and_writes_the_right_frames(runner, full, tmp_path):
    records, stderr, code = _dump(runner, full.root, "--images", str(tmp_path / "png"))
    assert code == 0 and stderr == ""
    _check_against_truth(records, full)
    assert len(records) == 6
    for rec in records:
        clip = full.clip(rec["scenario_id"])
        assert [v["t_s"] for v in rec["views"]] == [-1.0, -0.5, 0.0]
        for view in rec["views"]:
            assert (view["camera"], view["width"], view["height"]) == ("FRONT", 1928, 1208)
            from PIL import Image

            with Image.open(view["path"]) as img:
                assert img.size == (1928, 1208)
                assert read_number(img) == clip.number(rec["frame_index"] + OFFSETS[view["t_s"]])


def test_mini_release_from_pngs_archive_and_video_sample(runner, mini):
    records, stderr, code = _dump(runner, mini.root)
    assert code == 0 and stderr == ""
    _check_against_truth(records, mini)
    refs = {r["scenario_id"]: r["views"][2]["path"] for r in records if r["frame_index"] == 80}
    stems = [c.stem for c in mini.clips]
    assert stems[0] == "2022-07-14--14-32-55--10_first"
    assert refs[stems[0]] == f"images/{stems[0]}/0080.png"
    assert refs[stems[1]] == f"images/{stems[1]}.tar.gz#frame=80"
    assert refs[stems[2]] == f"video_samples/{stems[2]}.mp4#frame=80"
    reader = open_reader("covla", mini.root)
    for item in reader.iter_frames():
        assert isinstance(item, Frame)
        clip = mini.clip(item.key.scenario_id)
        for view in item.views:
            assert read_number(view.load()) == clip.number(item.key.frame_index + OFFSETS[view.t_s])
            assert read_number(reader.resolve_image(view.source.ref).load()) == read_number(view.load())


def test_frames_carry_the_covla_prompt_camera_speed_and_caption(full):
    reader = open_reader("covla", full.root, ReaderOptions(image_policy=ImagePolicy()))
    frames = list(reader.iter_frames("train"))
    assert reader.splits() == ["train"] and list(reader.iter_frames("validation")) == []
    assert reader.decode_stats.clips == 0  # nothing is decoded before an image is looked at
    frame = frames[0]
    clip = full.clip(frame.key.scenario_id)
    want = clip.frames[frame.key.frame_index]
    assert frame.prompt_variant == "covla" and frame.front_camera == "FRONT"
    assert frame.accel_mps2 == pytest.approx(want.accel_mps2)
    cal = frame.calibrations["FRONT"].to_json()
    assert (cal["model"], cal["width"], cal["height"], cal["intrinsic"]) == ("pinhole", 1928, 1208, INTRINSIC)
    assert frame.extras["covla_caption"]["plain_caption"].startswith("The ego vehicle is")
    prepared = render_annotation_prompt(frame, ImagePolicy())
    system = prepared.messages[0]["content"][0]["text"]
    assert "left-hand-side driving scenarios" in system and "front-view images" in system
    # decoded straight to the policy's sizes, the right frames
    # the current front view under the 512 x 512 pixel budget keeps CoVLA's aspect: 644 x 392 (W x H)
    assert [img.size for img in prepared.images] == [(256, 160), (256, 160), (644, 392)]
    images = [p["image"] for p in prepared.messages[1]["content"] if p["type"] == "image"]
    for image, view in zip(images, frame.view_order(), strict=True):
        assert read_number(image) == clip.number(frame.key.frame_index + OFFSETS[view.t_s])
    for other in frames[1:]:
        render_annotation_prompt(other, ImagePolicy())
    # one pass per clip: every frame decoded exactly once
    stats = reader.decode_stats
    assert stats.clips == 2 and stats.frames_decoded == stats.frames_in_clips == sum(
        c.n_frames for c in full.clips
    )
    assert stats.frames_kept == 2 * 7  # frames 60, 70, ..., 120 of each clip


def test_one_clip_of_kept_frames_in_memory_at_a_time(full):
    import gc
    import weakref

    reader = open_reader("covla", full.root, ReaderOptions(image_policy=ImagePolicy()))
    clips: dict[str, weakref.ref] = {}
    for frame in reader.iter_frames():
        for view in frame.views:
            view.load()
        clips.setdefault(frame.key.scenario_id, weakref.ref(frame.current_front.source.clip))
        gc.collect()
        alive = [scene for scene, ref in clips.items() if ref() is not None]
        assert alive == [frame.key.scenario_id]  # the previous clip's frames are gone
        del frame, view
    gc.collect()
    assert all(ref() is None for ref in clips.values()) and len(clips) == 2


def test_stride_and_options(full):
    reader = open_reader("covla", full.root, ReaderOptions(stride_s=0.5))
    frames = [f for f in reader.iter_frames() if isinstance(f, Frame)]
    assert sorted({f.key.frame_index for f in frames}) == [80, 90, 100, 110, 120, 130]
    for frame in frames:
        want = full.clip(frame.key.scenario_id).expected(frame.key.frame_index)
        assert np.abs(frame.future_xy - want.future).max() < CM and frame.speed_mps == want.speed_mps
    with pytest.raises(ConfigError, match=r"reader covla: unknown option 'layuot'") as info:
        open_reader("covla", full.root, ReaderOptions(extra={"layuot": "full"}))
    assert "did you mean 'layout'" in (info.value.hint or "")
    with pytest.raises(ConfigError, match=r"reader covla: option layout='huge' is not supported"):
        open_reader("covla", full.root, ReaderOptions(extra={"layout": "huge"}))
    with pytest.raises(ConfigError, match=r"reader covla: option turn_threshold_rad='left' is not a number"):
        open_reader("covla", full.root, ReaderOptions(extra={"turn_threshold_rad": "left"}))
    assert open_reader("covla", full.root, ReaderOptions(extra={"layout": "FULL"})).layout_option == "full"
    forced = open_reader("covla", full.root, ReaderOptions(extra={"layout": "mini"}))
    assert all(isinstance(i, ReaderIssue) for i in forced.iter_frames())


def test_mini_source_can_be_forced(mini, tmp_path):
    root = tmp_path / "mini"
    shutil.copytree(mini.root, root)
    stem = mini.clips[2].stem  # the video-sample scene
    shutil.copytree(mini.root / "images" / mini.clips[0].stem, root / "images" / stem)  # wrong PNGs
    for src in ("png", "video"):
        reader = open_reader("covla", root, ReaderOptions(extra={"mini_source": src}))
        frames = [f for f in reader.iter_frames() if isinstance(f, Frame) and f.key.scenario_id == stem]
        assert len(frames) == 3
        number = read_number(frames[0].current_front.load())
        base = (mini.clips[0] if src == "png" else mini.clips[2]).number_base
        assert number == base + 80


# --------------------------------------------------------------------------------------------- bad input
@pytest.fixture
def broken(full, tmp_path) -> tuple[Path, str, str]:
    """A copy of the Full dataset; returns (root, the curve clip's id, the straight clip's id)."""
    root = tmp_path / "covla"
    shutil.copytree(full.root, root)
    return root, full.clips[1].stem, full.clips[0].stem


def _items(root: Path) -> tuple[list[Frame], list[ReaderIssue]]:
    items = list(open_reader("covla", root).iter_frames())
    return [i for i in items if isinstance(i, Frame)], [i for i in items if isinstance(i, ReaderIssue)]


def _scenes(frames: list[Frame]) -> dict[str, int]:
    out: dict[str, int] = {}
    for f in frames:
        out[f.key.scenario_id] = out.get(f.key.scenario_id, 0) + 1
    return out


def _cut_video(video: Path, frame: int) -> None:
    """Truncate ``video`` inside the packet of ``frame`` (the index is at the front): frames
    ``frame`` ... are lost, the ones before decode."""
    import av

    with av.open(str(video)) as container:
        positions = [p.pos for p in container.demux(container.streams.video[0]) if p.size]
    video.write_bytes(video.read_bytes()[: positions[frame] + 50])


def _pixels(frame: Frame) -> list[np.ndarray]:
    return [np.asarray(view.load()) for view in frame.views]


CUT = 115  # the first frame lost: annotation frames 80 and 100 keep their views, 120 (t-10 = 110) does not


def test_truncated_video_keeps_the_frames_before_the_damage(runner, broken, full, tmp_path, scripted_engine):
    root, bad, good = broken
    video = root / "videos" / f"{bad}.mp4"
    _cut_video(video, CUT)
    clean = {str(f.key): _pixels(f) for f in open_reader("covla", full.root).iter_frames()}
    # read as a consumer does (each frame's images as it comes): the first load reads the clip, the
    # reader then names the lost frame instead of yielding it
    got: dict[str, list[np.ndarray]] = {}
    issues = []
    for item in open_reader("covla", root).iter_frames():
        if isinstance(item, ReaderIssue):
            issues.append(item)
        else:
            got[str(item.key)] = _pixels(item)
    assert sorted(got) == sorted(k for k in clean if not k.endswith(f"{bad}/120"))
    for key, images in got.items():  # the frames before the damage: the very pixels of the whole file
        assert all(np.array_equal(a, b) for a, b in zip(images, clean[key], strict=True)), key
    [issue] = issues
    assert (issue.file, issue.record, issue.key) == (str(video), "frame 120", f"covla/train/{bad}/120")
    assert (
        issue.reason.startswith(f"the video ends at frame {CUT} (corrupt packet")
        and "skipped" in issue.reason
    )
    # frames taken before any image is looked at are all yielded; a lost one fails its own load only
    frames, issues = _items(root)
    assert issues == [] and _scenes(frames) == {good: 3, bad: 3}
    mine = {f.key.frame_index: f for f in frames if f.key.scenario_id == bad}
    with pytest.raises(OSError, match=rf"\[frame 120\]: the video ends at frame {CUT} ") as err:
        mine[120].current_front.load()
    assert str(video) in str(err.value)
    before = zip(_pixels(mine[100]), clean[f"covla/train/{bad}/100"], strict=True)
    assert all(np.array_equal(a, b) for a, b in before)
    # dump and run: every frame is a record or bad input
    records, stderr, code = _dump(runner, root, "--images", str(tmp_path / "png"))
    assert code == 0 and _scenes_of(records) == {good: 3, bad: 2}
    skipped = [line for line in stderr.splitlines() if line.startswith("skipped:")]
    assert len(skipped) == 1 and str(video) in skipped[0] and "frame 120" in skipped[0]
    _, stderr, code = _dump(runner, root, "--images", str(tmp_path / "png2"), "--strict")
    assert code == 1 and str(video) in stderr
    args = ["run", "-d", "covla", "--root", str(root), "--store", str(tmp_path / "s"), *SCRIPTED]
    result = runner.invoke(app, [*args, "--format", "json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert (report["captions"], report["bad_input"]) == (5, 1)


def _scenes_of(records: list[dict]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in records:
        out[r["scenario_id"]] = out.get(r["scenario_id"], 0) + 1
    return out


def test_truncated_video_training_frames_name_every_lost_frame(broken, full):
    root, bad, _ = broken
    video = root / "videos" / f"{bad}.mp4"
    _cut_video(video, CUT)
    options = ReaderOptions(stride_s=0.05, purpose="training", image_policy=ImagePolicy())
    clean = [f for f in open_reader("covla", full.root, options).iter_frames() if f.key.scenario_id == bad]
    assert [f.key.frame_index for f in clean] == list(range(75, 140))
    items = [i for i in open_reader("covla", root, options).iter_frames() if _scenario_of(i) == bad]
    # known before any image is looked at: the frames whose views (t-20, t-10, t) precede the damage
    frames = [i for i in items if isinstance(i, Frame)]
    issues = [i for i in items if isinstance(i, ReaderIssue)]
    assert [f.key.frame_index for f in frames] == list(range(75, CUT))
    assert [i.key for i in issues] == [f"covla/train/{bad}/{t}" for t in range(CUT, 140)]
    assert len(frames) + len(issues) == len(clean)
    for issue in issues:  # the view frame named is the first lost one of the window
        t = int(issue.key.rsplit("/", 1)[1])
        first_lost = min(f for f in (t - 20, t - 10, t) if f >= CUT)
        assert (issue.file, issue.record) == (str(video), f"frame {first_lost}")
        assert (
            issue.reason
            == f"the video ends at frame {CUT} (corrupt packet: the file is truncated or damaged): frame {t} is skipped"
        )
    by_key = {str(f.key): f for f in clean}
    for frame in frames:
        assert all(
            np.array_equal(a, b) for a, b in zip(_pixels(frame), _pixels(by_key[str(frame.key)]), strict=True)
        )


def test_truncated_image_archive_keeps_the_frames_before_the_damage(mini, tmp_path):
    root = tmp_path / "mini"
    shutil.copytree(mini.root, root)
    stem = mini.clips[1].stem  # the archive scene: frames 60, 70, ..., 120 as PNGs, in order
    archive = root / "images" / f"{stem}.tar.gz"
    archive.write_bytes(archive.read_bytes()[: archive.stat().st_size * 6 // 10])
    clean = {
        str(f.key): f for f in open_reader("covla", mini.root).iter_frames() if f.key.scenario_id == stem
    }
    frames, issues = [], []
    for item in open_reader("covla", root).iter_frames():
        if _scenario_of(item) != stem:
            continue
        if isinstance(item, ReaderIssue):
            issues.append(item)
        else:
            frames.append(item)
            assert all(
                np.array_equal(a, b)
                for a, b in zip(_pixels(item), _pixels(clean[str(item.key)]), strict=True)
            )
    assert frames and issues and len(frames) + len(issues) == len(clean) == 3
    assert [f.key.frame_index for f in frames] == [80, 100, 120][: len(frames)]  # a prefix survives
    for issue in issues:
        assert issue.file == str(archive) and issue.reason.startswith(
            "the image archive breaks off near frame"
        )


def _scenario_of(item: Frame | ReaderIssue) -> str | None:
    if isinstance(item, Frame):
        return item.key.scenario_id
    return item.key.split("/")[2] if item.key else None


def test_undecodable_video_skips_that_clip(broken):
    root, bad, good = broken
    video = root / "videos" / f"{bad}.mp4"
    video.write_bytes(bytes(range(256)) * 64)
    frames, issues = _items(root)
    assert _scenes(frames) == {good: 3}
    [issue] = issues
    assert issue.file == str(video) and "cannot open the video" in issue.reason


def test_malformed_json_lines_cost_only_their_frames(broken, full):
    root, bad, good = broken
    states = root / "states" / f"{bad}.jsonl"
    lines = states.read_text().splitlines()
    lines[100] = lines[100][: len(lines[100]) // 2]  # frame 100 (an annotation frame), cut
    lines[105] = "{not json"  # frame 105 (an anchor of frame 80), garbage
    states.write_text("\n".join(lines) + "\n")
    frames, issues = _items(root)
    assert [(i.file, i.record) for i in issues] == [
        (str(states), "frame 100 (line 101)"),
        (str(states), "line 106"),
    ]
    assert all("malformed JSON" in i.reason for i in issues)
    assert _scenes(frames) == {good: 3, bad: 2}
    clip = full.clip(bad)
    for frame in frames:
        if frame.key.scenario_id == bad:
            assert frame.key.frame_index in (80, 120)
            want = clip.frames[frame.key.frame_index]
            assert (
                np.abs(frame.past_xy - want.past).max() < CM
                and np.abs(frame.future_xy - want.future).max() < CM
            )


def test_states_that_disagree_with_the_video_skip_the_clip(broken):
    root, bad, good = broken
    states = root / "states" / f"{bad}.jsonl"
    lines = states.read_text().splitlines()
    states.write_text("\n".join(lines[:-1]) + "\n")
    frames, issues = _items(root)
    assert _scenes(frames) == {good: 3}
    [issue] = issues
    assert issue.file == str(states) and "239 frame records" in issue.reason and "240 frames" in issue.reason


def test_missing_files_are_reported(broken):
    root, bad, good = broken
    (root / "videos" / f"{bad}.mp4").unlink()
    (root / "states" / f"{good}.jsonl").unlink()
    frames, issues = _items(root)
    assert frames == []
    expected = {bad: (f"videos/{bad}.mp4", ""), good: (f"states/{good}.jsonl", "")}
    got = [(Path(i.file).relative_to(root).as_posix(), i.record) for i in issues]
    assert got == [expected[stem] for stem in sorted(expected)]  # scenes are read in id order
    assert all("not found" in i.reason for i in issues)


def test_missing_png_and_broken_captions_in_mini(mini, tmp_path):
    root = tmp_path / "mini"
    shutil.copytree(mini.root, root)
    stem = mini.clips[0].stem
    (root / "images" / stem / "0090.png").unlink()  # shown by frame 100 (t - 10)
    captions = root / "captions" / f"{stem}.jsonl"
    text = captions.read_text()
    cut = text.index('{"frame_id":120,')
    captions.write_text(text[:cut] + '{"frame_id":120,"plain_caption":' + text[text.index("}", cut) + 1 :])
    frames, issues = _items(root)
    assert [(i.file, i.record) for i in issues] == [
        (str(captions), "frame 120 (line 1)"),
        (str(root / "images" / stem / "0090.png"), "frame 90"),
    ]
    assert "frame 100 is skipped" in issues[1].reason and issues[1].key == f"covla/train/{stem}/100"
    mine = {f.key.frame_index: f for f in frames if f.key.scenario_id == stem}
    assert sorted(mine) == [80, 120]
    assert "covla_caption" not in mine[120].extras and "covla_caption" in mine[80].extras
    assert len(frames) == 8


def test_strict_makes_bad_input_fatal(runner, broken, tmp_path, scripted_engine):
    root, bad, _ = broken
    states = root / "states" / f"{bad}.jsonl"
    states.write_text(states.read_text().replace('{"3":', "{3:", 1))
    records, stderr, code = _dump(runner, root)
    assert code == 0 and len(records) == 6 and "skipped:" in stderr and "frame 3 (line 4)" not in stderr
    records, stderr, code = _dump(runner, root, "--strict")
    assert code == 1 and str(states) in stderr and "line 4" in stderr and "malformed JSON" in stderr
    args = ["run", "-d", "covla", "--root", str(root), "--store", str(tmp_path / "s"), *SCRIPTED]
    result = runner.invoke(app, [*args, "--strict"])
    assert result.exit_code == 1 and str(states) in result.stderr
    result = runner.invoke(app, [*args, "--format", "json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert (report["captions"], report["bad_input"]) == (6, 1)


# --------------------------------------------------------------------------------------------- runs
def test_run_end_to_end_with_the_scripted_engine(runner, full, tmp_path, scripted_engine):
    store = tmp_path / "store"
    args = ["run", "-d", "covla", "--root", str(full.root), "--store", str(store), *SCRIPTED]
    result = runner.invoke(app, [*args, "--format", "json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert (report["status"], report["captions"], report["bad_input"]) == ("completed", 6, 0)
    assert report["image_tokens"] == 6 * (322 + 2 * 54 + 2 * 3)  # 644 x 392 + two 256 x 160, + delimiters
    from poutine_label.store import CaptionStore

    row = next(CaptionStore.open(store).iter_captions())
    assert row["frame_key"].startswith("covla/train/") and len(row["images"]) == 3
    again = json.loads(runner.invoke(app, [*args, "--format", "json"]).stdout)
    assert (again["captions"], again["already_done"]) == (0, 6)


@pytest.mark.slow
def test_run_with_the_tiny_model(runner, full, tmp_path, tiny_model_dir):
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    args = ["run", "-d", "covla", "--root", str(full.root), "--store", str(tmp_path / "store")]
    args += ["--engine", "transformers", "--model", str(tiny_model_dir), "--limit", "1", "--format", "json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["status"] == "completed" and report["captions"] + report["failures"] == 1
