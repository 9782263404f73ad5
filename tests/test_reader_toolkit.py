"""The reader toolkit (``poutine_label.plugins.toolkit``) and the typed plugin options: each helper
against a case computed by hand, both sides of every threshold."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from poutine_label.errors import ConfigError
from poutine_label.frames import Frame, FrameKey, ReaderIssue, View
from poutine_label.images import DecodedImage
from poutine_label.plugins import Engine, EngineConfig, PluginOptions, Reader, ReaderOptions
from poutine_label.plugins.options import NoOptions
from poutine_label.plugins.toolkit import (
    FUTURE_TIMES_S,
    IMAGE_WINDOW_S,
    PAST_TIMES_S,
    TURN_THRESHOLD_RAD,
    Partition,
    compose,
    final_heading,
    grid_offsets,
    intent_from_future,
    invert,
    resample,
    stride_grid,
    stride_steps,
    to_ego_frame,
)


# --------------------------------------------------------------------------------------------- grids
def test_the_named_grids():
    assert PAST_TIMES_S[0] == -3.75 and PAST_TIMES_S[-1] == 0.0 and len(PAST_TIMES_S) == 16
    assert FUTURE_TIMES_S[0] == 0.25 and FUTURE_TIMES_S[-1] == 5.0 and len(FUTURE_TIMES_S) == 20
    assert np.allclose(np.diff(PAST_TIMES_S), 0.25) and np.allclose(np.diff(FUTURE_TIMES_S), 0.25)
    assert IMAGE_WINDOW_S == (-1.0, -0.5, 0.0)


def test_grid_offsets_at_a_recording_rate():
    assert grid_offsets(IMAGE_WINDOW_S, 20) == (-20, -10, 0)  # CoVLA
    assert grid_offsets(IMAGE_WINDOW_S, 10) == (-10, -5, 0)  # WOD-E2E
    assert grid_offsets(PAST_TIMES_S, 20) == tuple(range(-75, 1, 5))
    assert grid_offsets(FUTURE_TIMES_S, 20) == tuple(range(5, 101, 5))
    assert grid_offsets(FUTURE_TIMES_S, 4) == tuple(range(1, 21))
    with pytest.raises(ValueError, match="not a frame of a 10 Hz recording"):
        grid_offsets(PAST_TIMES_S, 10)  # -3.75 s falls between two 10 Hz frames


def test_resample_onto_a_grid():
    times = [0.0, 1.0, 3.0]
    xy = np.array([[0.0, 0.0], [2.0, 1.0], [6.0, -1.0]])
    got = resample(times, xy, [0.0, 0.5, 2.0, 3.0])
    assert np.allclose(got, [[0.0, 0.0], [1.0, 0.5], [4.0, 0.0], [6.0, -1.0]])
    with pytest.raises(ValueError, match="the samples only"):
        resample(times, xy, [3.25])  # no extrapolation
    with pytest.raises(ValueError, match="increase strictly"):
        resample([0.0, 0.0, 1.0], xy, [0.5])


# --------------------------------------------------------------------------------------------- poses
def test_to_ego_frame_by_hand():
    # the ego at (10, 5) heading north (yaw = +90 degrees): a point 3 m further north is 3 m ahead,
    # one 2 m west of it is 2 m to its left, one 1 m east and 1 m south is behind-right
    ego = (10.0, 5.0, math.pi / 2)
    world = np.array([[10.0, 8.0], [8.0, 5.0], [11.0, 4.0], [10.0, 5.0]])
    assert np.allclose(to_ego_frame(world, ego), [[3.0, 0.0], [0.0, 2.0], [-1.0, -1.0], [0.0, 0.0]])
    # yaw 30 degrees: a point 2 m along the heading
    c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
    assert np.allclose(to_ego_frame(np.array([[1 + 2 * c, 2 * s]]), (1.0, 0.0, math.pi / 6)), [[2.0, 0.0]])
    with pytest.raises(ValueError, match="N x 2"):
        to_ego_frame(np.zeros((3, 3)), ego)


def test_compose_and_invert():
    pose = (1.0, 2.0, math.pi / 2)
    assert np.allclose(compose(pose, 3.0, 0.0, 0.1), (1.0, 5.0, math.pi / 2 + 0.1))  # 3 m ahead is north
    rel = (4.0, -1.0, 0.3)
    back = compose(compose((0.0, 0.0, 0.0), *rel), *invert(*rel))
    assert np.allclose(back, (0.0, 0.0, 0.0))
    # to_ego_frame agrees with composing the inverse pose
    x, y, _ = compose(invert(*pose), 5.0, 7.0)
    assert np.allclose(to_ego_frame(np.array([[5.0, 7.0]]), pose), [[x, y]])


# --------------------------------------------------------------------------------------------- intent
def _arc(turn_rad: float, length_m: float = 40.0) -> np.ndarray:
    """20 points at equal spacing along a circular arc turning ``turn_rad`` over ``length_m``."""
    s = np.linspace(length_m / 20, length_m, 20)
    if turn_rad == 0:
        return np.stack([s, np.zeros_like(s)], axis=1)
    radius = length_m / turn_rad
    return np.stack([radius * np.sin(s / radius), radius * (1 - np.cos(s / radius))], axis=1)


def test_intent_rule_on_constructed_futures():
    assert intent_from_future(_arc(0.0)) == "GO_STRAIGHT"
    assert intent_from_future(_arc(math.pi / 2)) == "GO_LEFT"
    assert intent_from_future(_arc(-math.pi / 2)) == "GO_RIGHT"
    assert intent_from_future(_arc(0.25, 75.0)) == "GO_STRAIGHT"  # a 300 m bend at 15 m/s
    assert intent_from_future(_arc(1.2 * math.pi)) == "GO_LEFT"  # past a U-turn: unwrapped, not -0.8 pi
    # a lane change 3.5 m to the left, ending parallel to the lane
    x = np.linspace(2.5, 50.0, 20)
    lane_change = np.stack([x, 1.75 * (1 - np.cos(np.pi * np.clip(x / 40.0, 0, 1)))], axis=1)
    assert lane_change[-1, 1] == pytest.approx(3.5) and intent_from_future(lane_change) == "GO_STRAIGHT"
    assert intent_from_future(np.zeros((20, 2))) == "GO_STRAIGHT"  # standing still
    assert final_heading(np.zeros((20, 2))) is None


def _ending_at(heading_rad: float) -> np.ndarray:
    """19 points 2 m apart straight ahead, then a last 2 m step at ``heading_rad``."""
    straight = np.stack([np.arange(1, 20) * 2.0, np.zeros(19)], axis=1)
    last = straight[-1] + 2.0 * np.array([math.cos(heading_rad), math.sin(heading_rad)])
    return np.vstack([straight, last])


def test_the_intent_threshold_on_both_sides():
    below, above = TURN_THRESHOLD_RAD - 0.01, TURN_THRESHOLD_RAD + 0.01
    assert final_heading(_ending_at(below)) == pytest.approx(below, abs=1e-12)
    assert intent_from_future(_ending_at(below)) == "GO_STRAIGHT"
    assert intent_from_future(_ending_at(-below)) == "GO_STRAIGHT"
    assert intent_from_future(_ending_at(above)) == "GO_LEFT"
    assert intent_from_future(_ending_at(-above)) == "GO_RIGHT"
    assert intent_from_future(_ending_at(0.3), threshold_rad=0.2) == "GO_LEFT"
    # under 2 m of travel the heading says nothing, whatever it is
    assert (
        final_heading(_ending_at(1.0) * 0.02) is None
        and intent_from_future(_ending_at(1.0) * 0.02) == "GO_STRAIGHT"
    )


def test_a_turn_that_stops_before_5_s_keeps_its_direction():
    turn = _arc(math.pi / 2 * 20 / 12, 20.0)[:12]  # a quarter turn in 3 s
    future = np.vstack([turn, np.repeat(turn[-1:], 8, axis=0)])  # stands still for the last 2 s
    assert final_heading(future) == pytest.approx(math.pi / 2, abs=0.1)
    assert intent_from_future(future) == "GO_LEFT"


# --------------------------------------------------------------------------------------------- stride
def test_stride_steps():
    assert stride_steps(1.0, 10, "WOD-E2E") == 10
    assert stride_steps(0.05, 20, "CoVLA") == 1
    assert stride_steps(0.5, 20, "CoVLA") == 10
    for bad in (0.0, -1.0, 0.15, 0.01, math.nan):
        with pytest.raises(ConfigError, match=r"CoVLA frames are 0.1 s apart; the stride must be a multiple"):
            stride_steps(bad, 10, "CoVLA")


def test_stride_grid():
    # CoVLA: every 10 frames from frame 0, the first with 75 frames of past, the last with 100 of future
    assert list(stride_grid(75, 239 - 100, 10, origin=0)) == [80, 90, 100, 110, 120, 130]
    assert list(stride_grid(75, 139, 25, origin=0)) == [75, 100, 125]
    # WOD-E2E: every 10 from the first frame with a full window
    assert list(stride_grid(10, 40, 10)) == [10, 20, 30, 40]
    assert list(stride_grid(50, 40, 10)) == []
    with pytest.raises(ValueError):
        stride_grid(0, 10, 0)


def test_partition():
    whole, part, none = Partition.of(None), Partition.of(["a", "b"]), Partition.of(())
    assert whole.reads("z") and part.reads("a") and not part.reads("z") and not none.reads("a")
    assert whole.owns_unscoped_issues and none.owns_unscoped_issues and not part.owns_unscoped_issues
    of_a = ReaderIssue("f", "r", "bad", key="ds/train/a/3")
    of_z = ReaderIssue("f", "r", "bad", scenario_id="z")
    unscoped = ReaderIssue("f", "", "bad index")
    assert whole.reports(of_a) and whole.reports(unscoped)
    assert part.reports(of_a) and not part.reports(of_z) and not part.reports(unscoped)
    assert none.reports(unscoped) and not none.reports(of_a)
    # an issue naming a scenario the reader does not list belongs to no scenario
    assert none.reports(of_z, listed={"a", "b"}) and not part.reports(of_z, listed={"a", "b"})


# --------------------------------------------------------------------------------------------- typed options
class _Opts(PluginOptions):
    level: int = 1


class _TypedReader(Reader[_Opts]):
    dataset_id = "typed"

    def splits(self):
        return []

    def iter_frames(self, split=None, scenarios=None):
        return iter(())


class _TypedEngine(Engine[_Opts]):
    def generate(self, requests):
        return []


def test_the_generic_argument_is_the_options_model(tmp_path):
    assert _TypedReader.Options is _Opts and _TypedEngine.Options is _Opts
    reader = _TypedReader(tmp_path, ReaderOptions(extra={"level": "3"}))
    assert isinstance(reader.settings, _Opts) and reader.settings.level == 3
    engine = _TypedEngine(EngineConfig("m", {"level": "2"}))
    assert isinstance(engine.options, _Opts) and engine.options.level == 2
    with pytest.raises(ConfigError, match="unknown option 'lvl'"):
        _TypedReader(tmp_path, ReaderOptions(extra={"lvl": "3"}))
    assert Reader.Options is NoOptions and Engine.Options is NoOptions


def test_options_that_contradict_the_generic_argument_are_refused():
    with pytest.raises(TypeError, match="its base says _Opts"):

        class _Wrong(Reader[_Opts]):
            Options = NoOptions


# --------------------------------------------------------------------------------------------- pixel limit
class _Forgetful(Reader[NoOptions]):
    """Builds its frame without passing its pixel limit (a reader written before the limit was passed)."""

    dataset_id = "forgetful"

    def splits(self):
        return ["train"]

    def iter_frames(self, split=None, scenarios=None):
        source = DecodedImage(Image.new("RGB", (1000, 1000)), "front.png")
        yield Frame(
            key=FrameKey(self.dataset_id, "train", "s", 0),
            views=(View("FRONT", 0.0, 1000, 1000, source),),
            past_xy=np.zeros((16, 2)),
            future_xy=None,
            intent="UNKNOWN",
            speed_mps=0.0,
            front_camera="FRONT",
            origin=("log.json", "frame 0"),
        )


def test_a_frame_keeps_its_readers_limit_even_when_the_reader_forgets_it(tmp_path):
    (frame,) = _Forgetful(tmp_path).iter_frames()
    assert isinstance(frame, Frame) and frame.max_image_pixels == ReaderOptions().max_image_pixels
    larger = _Forgetful(tmp_path, ReaderOptions(max_image_pixels=2_000_000))
    (frame,) = larger.iter_frames()
    assert isinstance(frame, Frame) and frame.max_image_pixels == 2_000_000
    (issue,) = _Forgetful(tmp_path, ReaderOptions(max_image_pixels=500_000)).iter_frames()
    assert isinstance(issue, ReaderIssue) and (issue.file, issue.record) == ("log.json", "frame 0")
    assert "1000 x 1000 px = 1,000,000 px, over the limit of 500,000 px" in issue.reason
