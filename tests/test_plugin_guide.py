"""The plugin author's guide (docs/plugins.md) is true: its reader and engines, installed through
real entry points, run through ``poutine-label run``, and its bad record becomes a named issue."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
from PIL import Image

from poutine_label.cli.main import app
from poutine_label.plugins import get_engine, get_reader
from poutine_label.store import CaptionStore

GUIDE = Path(__file__).resolve().parent.parent / "docs" / "plugins.md"


def _blocks() -> tuple[str, str]:
    """The guide's reader module and engine module (the engine spans two blocks)."""
    blocks = re.findall(r"```python\n(.*?)```", GUIDE.read_text(encoding="utf-8"), flags=re.S)
    reader = [b for b in blocks if b.startswith("# my_fleet/reader.py")]
    engine = [b for b in blocks if b.startswith("# my_fleet/engine.py")]
    assert len(reader) == 1 and len(engine) == 2, "the guide's code blocks changed shape"
    return reader[0], "\n".join(engine)


@pytest.fixture
def guide_plugins(tmp_path):
    from poutine_label.testing.distributions import install_distribution, uninstall

    reader, engine = _blocks()
    site = tmp_path / "site"
    install_distribution(
        site,
        "my-fleet",
        {
            "poutine_label.readers": {"my-fleet": "guide_reader:MyFleetReader"},
            "poutine_label.engines": {
                "my-server": "guide_engine:MyServerEngine",
                "my-streaming": "guide_engine:MyStreamingEngine",
            },
        },
        {"guide_reader": reader, "guide_engine": engine},
    )
    yield
    uninstall(site)


# The guide's frames: drive-1 (120 log frames at 10 Hz) has 3.75 s of past and 5 s of future at
# frames 40, 50 and 60 (1 s stride from frame 0); drive-2 (100 log frames) at frame 40 only, whose
# speed is not a number (one issue).
GUIDE_KEYS = [f"my_fleet/train/drive-1/{t}" for t in (40, 50, 60)]


def _dataset(root: Path, folder: str = "drives") -> Path:
    drives = root / folder
    drives.mkdir(parents=True)
    for drive, frames in (("drive-1", 120), ("drive-2", 100)):
        images = []
        for t in range(frames):
            image = f"images/{drive}/{t:04d}.jpg"
            (root / image).parent.mkdir(parents=True, exist_ok=True)
            Image.new("RGB", (64, 40), (t * 2 % 256, 90, 120)).save(root / image)
            images.append(image)
        # 8 m/s north-east, then a left turn: world poses (x, y, yaw counter-clockwise)
        poses, x, y, yaw = [], 100.0, 50.0, math.pi / 4
        for t in range(frames):
            poses.append([x, y, yaw])
            yaw += 0.03 if t >= 95 else 0.0
            x, y = x + 0.8 * math.cos(yaw), y + 0.8 * math.sin(yaw)
        speed: list[object] = [8.0] * frames
        if drive == "drive-2":
            speed[40] = "fast"  # bad: a speed that is not a number
        log = {"poses": poses, "speed": speed, "images": images}
        (drives / f"{drive}.json").write_text(json.dumps(log), encoding="utf-8")
    return root


def test_the_guides_reader_resamples_the_log_in_the_ego_frame(guide_plugins, tmp_path):
    from poutine_label.frames import Frame, ReaderIssue
    from poutine_label.plugins import ReaderOptions, open_reader

    root = _dataset(tmp_path / "data")
    items = list(open_reader("my-fleet", root).iter_frames())
    frames = [i for i in items if isinstance(i, Frame)]
    assert [str(f.key) for f in frames] == GUIDE_KEYS
    issues = [i for i in items if isinstance(i, ReaderIssue)]
    assert len(issues) == 1 and issues[0].record == "frame 40" and "speed_mps" in issues[0].reason
    straight = frames[0]  # frame 40: 8 m/s straight ahead for the whole 3.75 s past and 5 s future
    assert straight.past_xy[:, 0] == pytest.approx([-8.0 * (3.75 - 0.25 * i) for i in range(16)])
    assert straight.future_xy[:, 0] == pytest.approx([8.0 * 0.25 * (i + 1) for i in range(20)])
    assert abs(straight.past_xy[:, 1]).max() < 1e-9 and straight.intent == "GO_STRAIGHT"
    assert [v.t_s for v in straight.view_order()] == [-1.0, -0.5, 0.0]
    assert [v.source.ref for v in straight.view_order()] == [
        f"images/drive-1/{t:04d}.jpg" for t in (30, 35, 40)
    ]
    assert frames[2].intent == "GO_LEFT"  # frame 60: the turn ahead
    # training frames: every log frame (the stride export sft asks), the current image only
    training = open_reader("my-fleet", root, ReaderOptions(stride_s=0.1, purpose="training"))
    frames = [f for f in training.iter_frames(scenarios=["drive-1"]) if isinstance(f, Frame)]
    assert [f.key.frame_index for f in frames] == list(range(38, 70))
    assert {len(f.views) for f in frames} == {1}


@pytest.mark.parametrize("engine", ["my-server", "my-streaming"])
def test_the_guides_reader_and_engines_run_through_the_cli(guide_plugins, engine, tmp_path, runner):
    assert get_reader("my-fleet").dataset_id == "my_fleet" and get_engine(engine).description
    root = _dataset(tmp_path / "data")
    store = tmp_path / "store"
    args = ["run", "--dataset", "my-fleet", "--root", str(root), "--store", str(store), "--workers", "0"]
    result = runner.invoke(app, [*args, "--engine", engine, "--model", "m", "--format", "json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert (report["captions"], report["bad_input"], report["status"]) == (3, 1, "completed")
    assert "drive-2.json [frame 40]" in report["issues"][0] and "speed_mps" in report["issues"][0]
    keys = {r[0] for r in CaptionStore.open(store).connect().sql("SELECT frame_key FROM captions").fetchall()}
    assert keys == set(GUIDE_KEYS)


def test_the_guides_plugins_pass_the_contract_kit(guide_plugins, tmp_path):
    from poutine_label.plugins import EngineConfig
    from poutine_label.testing import check_engine, check_reader

    report = check_reader("my-fleet", _dataset(tmp_path / "data"))
    assert (report.frames, report.issues, report.scenarios) == (3, 1, 2)
    for name in ("my-server", "my-streaming"):
        engine = get_engine(name)(EngineConfig("m"))
        try:
            assert len(check_engine(engine).results) == 3
        finally:
            engine.close()


def test_the_contract_kit_catches_a_reader_that_breaks_the_partition_rule(guide_plugins, tmp_path):
    """A reader that lists scenarios but ignores the ``scenarios`` argument would caption every
    frame once per partition: the kit names it."""
    from poutine_label.testing import ContractError, check_reader

    cls = get_reader("my-fleet")

    class Careless(cls):  # lists its scenarios, then reads everything anyway
        def scenarios(self, split=None):
            return ["drive-1", "drive-2"]

        def iter_frames(self, split=None, scenarios=None):
            return super().iter_frames(split)

    with pytest.raises(ContractError, match=r"another scenario|issues of the scenario groups"):
        check_reader(Careless(_dataset(tmp_path / "data")))


def test_the_guides_options_are_converted_and_refused_by_the_core(guide_plugins, tmp_path, runner):
    root = _dataset(tmp_path / "data", folder="logs")
    store = tmp_path / "store"

    def run(engine: str, *opts: str):
        args = ["run", "--dataset", "my-fleet", "--root", str(root), "--store", str(store), "--workers", "0"]
        args += [
            "--engine",
            engine,
            "--model",
            "m",
            "--format",
            "json",
            "--reader-opt",
            "drives_dir=logs",
        ]
        return runner.invoke(app, [*args, *opts])

    result = run("my-server", "--engine-opt", "in_flight=2")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["captions"] == 3
    # Refused before the run starts, although every frame is captioned already.
    bad = run("my-server", "--engine-opt", "in_flight=0")
    assert bad.exit_code == 1 and "engine my-server: option in_flight='0' must be >= 1" in bad.output
    streaming = run("my-streaming", "--engine-opt", "in_flight=2")
    assert streaming.exit_code == 1 and "engine my-streaming: unknown option 'in_flight'" in streaming.output
