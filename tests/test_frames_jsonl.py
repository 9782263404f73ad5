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
