"""The generic frames-jsonl reader against the generator's ground truth, and its bad-input reports."""

from __future__ import annotations

import json
import shutil

import numpy as np

from poutine_label.frames import Frame, ReaderIssue
from poutine_label.plugins import open_reader
from poutine_label.synthetic.frames_jsonl import CAMERAS, image_number
from poutine_label.synthetic.scene import read_number


def test_frames_match_the_ground_truth(demo_dataset):
    reader = open_reader("frames-jsonl", demo_dataset.root)
    frames = list(reader.iter_frames())
    assert all(isinstance(f, Frame) for f in frames)
    assert len(frames) == len(demo_dataset.records)
    assert reader.splits() == ["train", "test"]
    for frame, rec in zip(frames, demo_dataset.records, strict=True):
        assert str(frame.key) == f"demo/{rec['split']}/{rec['scenario_id']}/{rec['frame_index']}"
        np.testing.assert_allclose(frame.past_xy, rec["past"])
        if rec["future"] is None:
            assert frame.future_xy is None
        else:
            np.testing.assert_allclose(frame.future_xy, rec["future"])
        assert frame.intent == rec["intent"] and frame.speed_mps == rec["speed_mps"]
        assert len(frame.views) == 9 and frame.current_front.camera == "FRONT"
        assert "FRONT" in frame.calibrations


def test_views_decode_to_the_right_image(demo_dataset):
    reader = open_reader("frames-jsonl", demo_dataset.root)
    frame = next(iter(reader.iter_frames("train")))
    s_index, f_index = 0, 0
    for view in frame.views:
        t_index = [-1.0, -0.5, 0.0].index(view.t_s)
        expected = image_number(s_index, f_index, CAMERAS.index(view.camera), t_index)
        assert read_number(view.load()) == expected
    assert reader.resolve_image(frame.views[0].source.ref).load().size == (640, 400)


def test_bad_records_are_reported_with_file_line_and_reason(demo_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(demo_dataset.root, root)
    lines = (root / "frames.jsonl").read_text().splitlines()
    broken = json.loads(lines[1])
    broken["past"] = broken["past"][:3]
    missing = json.loads(lines[2])
    missing["views"][0]["path"] = "images/nope.jpg"
    lines[1] = json.dumps(broken)
    lines[2] = json.dumps(missing)
    lines.insert(3, "{not json")
    (root / "frames.jsonl").write_text("\n".join(lines) + "\n")
    items = list(open_reader("frames-jsonl", root).iter_frames())
    issues = [i for i in items if isinstance(i, ReaderIssue)]
    assert [i.record for i in issues] == ["line 2", "line 3", "line 4"]
    assert issues[0].reason.startswith("past: ") and "at least 16 items" in issues[0].reason
    assert "not found" in issues[1].reason
    assert "invalid JSON" in issues[2].reason
    assert issues[0].key == "demo/train/demo-00-straight/10"
    assert all(i.file.endswith("frames.jsonl") for i in issues)
    # nothing else is lost
    assert sum(isinstance(i, Frame) for i in items) == len(demo_dataset.records) - 2


def test_image_paths_cannot_leave_the_dataset(demo_dataset):
    import pytest

    reader = open_reader("frames-jsonl", demo_dataset.root)
    with pytest.raises(ValueError, match="leaves the dataset folder"):
        reader.resolve_image("../../etc/passwd")


def test_a_shared_image_is_resolved_and_read_once_and_still_checked(demo_dataset, tmp_path, monkeypatch):
    from poutine_label.plugins.readers import frames_jsonl

    root = tmp_path / "ds"
    shutil.copytree(demo_dataset.root, root)
    records = [json.loads(line) for line in (root / "frames.jsonl").read_text().splitlines()]
    shared = records[0]["views"][0]["path"]
    for rec in records:  # every frame's front view is the first frame's
        rec["views"][0]["path"] = shared
    wrong = json.loads(json.dumps(records[1]))
    wrong["views"][0]["width"] = 7  # a declared size the (remembered) header contradicts
    lines = [json.dumps(r) for r in records]
    lines.insert(2, json.dumps(wrong))
    (root / "frames.jsonl").write_text("\n".join(lines) + "\n")
    opened: list[str] = []
    real_open = frames_jsonl.open_image
    monkeypatch.setattr(
        frames_jsonl, "open_image", lambda p, **kw: opened.append(str(p)) or real_open(p, **kw)
    )
    items = list(open_reader("frames-jsonl", root).iter_frames())
    frames = [i for i in items if isinstance(i, Frame)]
    assert len(frames) == len(records)
    assert opened.count(str((root / shared).resolve())) == 1
    assert len({f.views[0].source.path for f in frames}) == 1
    assert all(f.views[0].width == frames[0].views[0].width > 7 for f in frames)
    (issue,) = [i for i in items if isinstance(i, ReaderIssue)]
    assert issue.record == "line 3" and "the record says 7 x" in issue.reason
    # a reader remembers a few files, not every one it met: the 8 other views of a frame push the
    # shared one out of a memory of 2, so it is read again for every frame
    monkeypatch.setattr(frames_jsonl, "RECENT_IMAGES", 2)
    opened.clear()
    again = [i for i in open_reader("frames-jsonl", root).iter_frames() if isinstance(i, Frame)]
    assert opened.count(str((root / shared).resolve())) >= len(records)
    assert [f.views for f in again] == [f.views for f in frames]
