"""CoVLA plugin parts without video: JSONL streams, trajectory chaining, projection (the intent rule
is the core toolkit's: tests/test_reader_toolkit.py)."""

from __future__ import annotations

import numpy as np
import pytest
from poutine_label_covla.camera import calibration_from_record, overlay_pixels
from poutine_label_covla.jsonstream import flatten, iter_objects, read_frame_records, unwrap
from poutine_label_covla.synthetic import (
    INTRINSIC,
    SCENARIOS,
    CovlaClipTruth,
    KnotProfile,
    trajectory_points,
    tutorial_extrinsic,
)
from poutine_label_covla.trajectory import (
    ChainError,
    hop_yaw,
    reconstruct,
    usable_trajectory,
)

from poutine_label.synthetic.motion import GlobalPath

N_FRAMES = 240
CM = 0.01


# --------------------------------------------------------------------------------------------- JSONL
def test_line_delimited_and_concatenated_objects_parse_alike():
    records = [{"frame_id": i, "plain_caption": f"c{i}"} for i in range(3)]
    import json

    lines = "\n".join(json.dumps(r) for r in records) + "\n"
    glued = "".join(json.dumps(r) for r in records)
    mixed = json.dumps(records[0]) + "  \n\n" + json.dumps(records[1]) + json.dumps(records[2])
    for text in (lines, glued, mixed):
        assert [obj for _, obj in iter_objects(text)] == records


def test_unwrap_and_flatten_cover_both_releases():
    assert unwrap({"12": {"vEgo": 3.0}}) == (12, {"vEgo": 3.0})
    assert unwrap({"frame_id": 7, "x": 1}) == (7, {"frame_id": 7, "x": 1})
    assert unwrap({"vEgo": 3.0}) == (None, {"vEgo": 3.0})
    assert unwrap({"frame_id": True}) == (None, {"frame_id": True})
    flat = flatten({"frame_id": 3, "ego_state": {"vEgo": 4.5, "aEgo": -0.5}, "trajectory": [[0, 0, 0]]})
    assert flat == {"frame_id": 3, "vEgo": 4.5, "aEgo": -0.5, "trajectory": [[0, 0, 0]]}


def test_records_are_keyed_by_frame_id_and_broken_ones_are_named(tmp_path):
    path = tmp_path / "states.jsonl"
    path.write_text(
        '{"1": {"vEgo": 1.0}}\n'
        '{"0": {"vEgo": 0.5}}\n'
        '{"2": {"vEgo": 2.0, "trajectory": [[0.0, 0.0\n'  # cut mid-record
        '{"3": {"vEgo": 3.0}}\n'
        "not json at all\n"
        '{"vEgo": 9.0}\n'
        '{"3": {"vEgo": 33.0}}\n'
    )
    parsed = read_frame_records(path)
    assert {f: r["vEgo"] for f, r in parsed.records.items()} == {0: 0.5, 1: 1.0, 3: 3.0}
    assert parsed.objects == 7
    where = [w for w, _ in parsed.problems]
    assert where == ["frame 2 (line 3)", "line 5", "line 6", "frame 3 (line 7)"]
    reasons = [r for _, r in parsed.problems]
    assert "malformed JSON" in reasons[0] and "no frame id" in reasons[2] and "duplicate" in reasons[3]
    assert parsed.broken_frames == {2}


def test_a_broken_object_in_a_concatenated_file_costs_only_itself(tmp_path):
    path = tmp_path / "captions.jsonl"
    path.write_text('{"frame_id": 0, "c": "a"}{"frame_id": 1, "c": }{"frame_id": 2, "c": "b"}')
    parsed = read_frame_records(path)
    assert sorted(parsed.records) == [0, 2]
    assert parsed.problems[0][0] == "frame 1 (line 1)"


# --------------------------------------------------------------------------------------------- trajectories
def _clip(scenario: str | KnotProfile) -> tuple[dict[int, np.ndarray], CovlaClipTruth]:
    profile = SCENARIOS[scenario] if isinstance(scenario, str) else scenario
    path = GlobalPath(profile, 0.0, N_FRAMES / 20 + 0.5)
    trajectories = {}
    for f in range(N_FRAMES):
        traj = usable_trajectory({"trajectory": trajectory_points(path, f, N_FRAMES)})
        if traj is not None:
            trajectories[f] = traj
    name = scenario if isinstance(scenario, str) else "straight_speed"
    return trajectories, CovlaClipTruth("x", name, N_FRAMES, 0, path, profile, "video")


def _max_error(trajectories, clip, frames) -> float:
    worst = 0.0
    for t in frames:
        rebuilt = reconstruct(trajectories, t, N_FRAMES)
        truth = clip.expected(t)
        worst = max(
            worst, np.abs(rebuilt.past_xy - truth.past).max(), np.abs(rebuilt.future_xy - truth.future).max()
        )
    return worst


@pytest.mark.parametrize("scenario", ["straight_speed", "curve_left", "curve_right"])
def test_every_possible_frame_matches_the_known_path_within_a_centimetre(scenario):
    trajectories, clip = _clip(scenario)
    frames = range(75, N_FRAMES - 100)  # every frame with the whole span inside the clip
    assert _max_error(trajectories, clip, frames) < 0.01 * CM  # measured ~2e-6 m: 1e-6 m file rounding


def test_the_grid_ends_and_shape():
    trajectories, _ = _clip("curve_left")
    rebuilt = reconstruct(trajectories, 100, N_FRAMES)
    assert rebuilt.past_xy.shape == (16, 2) and rebuilt.future_xy.shape == (20, 2)
    assert rebuilt.past_xy[-1].tolist() == [0.0, 0.0]
    # the first 11 future points are frame 100's own trajectory, untouched
    np.testing.assert_array_equal(rebuilt.future_xy[:11], trajectories[100][5:60:5])
    assert 100 in rebuilt.anchors and min(rebuilt.anchors) <= 25 and max(rebuilt.anchors) >= 141


def test_frames_without_the_whole_span_are_refused():
    trajectories, _ = _clip("straight_speed")
    with pytest.raises(ChainError, match="needs frames -1"):
        reconstruct(trajectories, 74, N_FRAMES)
    with pytest.raises(ChainError, match=r"the clip has 0 \.\.\. 239"):
        reconstruct(trajectories, N_FRAMES - 100, N_FRAMES)
    reconstruct(trajectories, N_FRAMES - 101, N_FRAMES)  # the last frame whose 5 s future is in the clip


def test_missing_anchor_records_are_replaced_by_neighbours():
    trajectories, clip = _clip("curve_left")
    for f in (75, 80, 105, 125, 130, 150, 55):  # anchors t-25, t+25, t+50, ... of t = 80, 100
        trajectories.pop(f, None)
    assert _max_error(trajectories, clip, [100]) < CM
    with pytest.raises(ChainError, match="frame 80 has no usable trajectory"):
        reconstruct(trajectories, 80, N_FRAMES)


def test_a_gap_the_chain_cannot_bridge_is_an_error():
    trajectories, _ = _clip("curve_left")
    for f in range(110, 170):
        trajectories.pop(f)
    with pytest.raises(ChainError, match="no frame after"):
        reconstruct(trajectories, 100, N_FRAMES)


def test_short_trajectories_are_cut_to_their_count():
    record = {"trajectory": [[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 0, 0]], "trajectory_count": 3}
    assert usable_trajectory(record).tolist() == [[0, 0], [1, 0], [2, 0]]
    assert usable_trajectory({"trajectory": [[0, 0, 0]]}) is None
    assert usable_trajectory({"trajectory": "nope"}) is None
    assert usable_trajectory({}) is None


def test_a_car_standing_still_keeps_its_heading():
    stop_and_go = KnotProfile(
        v0_mps=0.0, speed_knots=((0.0, 5.0), (2.0, 0.0), (6.0, 0.0), (8.0, 6.0), (60.0, 6.0))
    )
    trajectories, clip = _clip(stop_and_go)
    assert hop_yaw(trajectories[60], trajectories[80], 20) == 0.0  # standing: no rotation measurable
    assert _max_error(trajectories, clip, range(75, N_FRAMES - 100, 5)) < CM


# --------------------------------------------------------------------------------------------- projection
AXES_1_22 = [[0, -1, 0, 0], [0, 0, -1, 1.22], [1, 0, 0, 0], [0, 0, 0, 1]]  # FLU -> RDF, camera 1.22 m up


def test_projection_against_hand_computed_pixels():
    cal = calibration_from_record({"extrinsic_matrix": AXES_1_22, "intrinsic_matrix": INTRINSIC}, 1928, 1208)
    assert cal is not None and (cal.camera, cal.width, cal.height) == ("FRONT", 1928, 1208)
    # a road point straight ahead at depth d lands at (cx, cy + f * h / d)
    uv, valid = cal.model.project(np.array([[10.0, 0.0, 0.0], [20.0, 0.0, 0.0], [10.0, 2.0, 0.0]]))
    assert valid.all()
    np.testing.assert_allclose(uv[0], [964.0, 604.0 + 2648.0 * 1.22 / 10.0])  # (964, 927.056)
    np.testing.assert_allclose(uv[1], [964.0, 604.0 + 2648.0 * 1.22 / 20.0])  # (964, 765.528)
    np.testing.assert_allclose(uv[2], [964.0 - 2648.0 * 2.0 / 10.0, 927.056])  # 2 m left: (434.4, ...)
    # the tutorial's printed (rounded) matrix: (20, 0, 0) -> camera (-0.226, 1.34, 19.9984)
    tutorial = [
        [-0.0113, -0.99994, -0.00007, 0.0],
        [0.0060, 0.0, -0.99998, 1.22],
        [0.99992, -0.0113, 0.0060, 0.0],
    ]
    cal = calibration_from_record({"extrinsic_matrix": tutorial, "intrinsic_matrix": INTRINSIC}, 1928, 1208)
    uv, valid = cal.model.project(np.array([[20.0, 0.0, 0.0]]))  # 3 x 4 accepted
    assert valid.all()
    np.testing.assert_allclose(uv[0], [964 - 2648 * 0.226 / 19.9984, 604 + 2648 * 1.34 / 19.9984])
    np.testing.assert_allclose(uv[0], [934.0752, 781.4302], atol=1e-3)


def test_points_behind_the_camera_and_outside_the_image_are_dropped():
    cal = calibration_from_record({"extrinsic_matrix": AXES_1_22, "intrinsic_matrix": INTRINSIC}, 1928, 1208)
    pts = np.array([[10.0, 0.0], [-5.0, 0.0], [0.0, 3.0], [2.0, 0.0]])  # ahead, behind, at depth 0, below
    _, valid = cal.model.project(pts)
    assert valid.tolist() == [True, False, False, True]
    np.testing.assert_allclose(overlay_pixels(cal, pts), [[964.0, 927.056]])
    assert len(overlay_pixels(cal, pts, inside_only=False)) == 2  # v = 604 + 2648 * 1.22 / 2 > 1208
    np.testing.assert_allclose(
        overlay_pixels(cal, pts[:1], shown_size=(532, 476)), [[964.0 * 532 / 1928, 927.056 * 476 / 1208]]
    )


def test_the_generators_camera_is_the_tutorials():
    ext = np.asarray(tutorial_extrinsic())
    np.testing.assert_allclose(ext[:3, :3] @ ext[:3, :3].T, np.eye(3), atol=1e-7)
    np.testing.assert_allclose(ext[0, :3], [-0.0113, -0.99994, -0.00007], atol=2e-4)
    np.testing.assert_allclose(ext[1, 3], 1.22, atol=1e-2)
    assert (
        calibration_from_record({"extrinsic_matrix": [[1, 2]], "intrinsic_matrix": INTRINSIC}, 10, 10) is None
    )
    assert calibration_from_record({}, 10, 10) is None


# --------------------------------------------------------------------------------------------- video
def test_a_video_cut_part_way_decodes_every_frame_before_the_cut(tmp_path):
    import av
    from poutine_label_covla.synthetic import _Frames, write_video
    from poutine_label_covla.video import VideoClip

    from poutine_label.synthetic.scene import read_number

    frames = _Frames(seed=3, number_base=500)
    whole, cut = tmp_path / "whole.mp4", tmp_path / "cut.mp4"
    write_video(whole, frames, 60, gop=20)
    with av.open(str(whole)) as container:
        positions = [p.pos for p in container.demux(container.streams.video[0]) if p.size]
    cut.write_bytes(whole.read_bytes()[: positions[45] + 50])  # inside frame 45's packet
    wants = {i: (None,) for i in (10, 44, 45, 50)}
    with VideoClip(whole) as clip:
        full = clip.decode(wants)
        assert clip.frames == 60 and clip.damage is None
    with VideoClip(cut) as clip:
        assert clip.header_frames == 60  # the index (at the front) still promises every frame
        kept = clip.decode(wants)
        # frame threads hold a few frames when the damage shows: they are drained, not lost
        assert clip.frames == 45 and clip.stats.frames_decoded == 45
        assert clip.damage is not None and clip.damage.frame == 45 and "corrupt packet" in clip.damage.reason
    assert sorted(kept) == [10, 44]
    for i in (10, 44):
        assert read_number(kept[i][None]) == 500 + i
        assert np.array_equal(np.asarray(kept[i][None]), np.asarray(full[i][None]))
