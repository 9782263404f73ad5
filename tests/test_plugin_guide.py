"""The plugin author's guide (docs/plugins.md) is true: its reader and engines, installed through
real entry points, run through ``poutine-label run``, and its bad record becomes a named issue."""

from __future__ import annotations

import json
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


def _dataset(root: Path) -> Path:
    root.mkdir()
    past = [[-3.75 * 8 + i * 2.0, 0.0] for i in range(16)]
    past[-1] = [0.0, 0.0]
    future = [[(i + 1) * 2.0, 0.0] for i in range(20)]
    records = []
    for index in range(3):
        Image.new("RGB", (320, 200), (index * 40, 90, 120)).save(root / f"img{index}.jpg")
        records.append(
            {
                "scenario": "drive-1",
                "index": index,
                "image": f"img{index}.jpg",
                "speed": 8.0,
                "past": past,
                "future": future,
            }
        )
    records.append({**records[0], "index": 9, "speed": "fast"})  # bad: a speed that is not a number
    (root / "frames.json").write_text(json.dumps(records), encoding="utf-8")
    return root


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
    assert "frames.json [record 3]" in report["issues"][0] and "speed_mps" in report["issues"][0]
    keys = {r[0] for r in CaptionStore.open(store).connect().sql("SELECT frame_key FROM captions").fetchall()}
    assert keys == {f"my_fleet/train/drive-1/{i}" for i in range(3)}


def test_the_guides_plugins_pass_the_contract_kit(guide_plugins, tmp_path):
    from poutine_label.plugins import EngineConfig
    from poutine_label.testing import check_engine, check_reader

    report = check_reader("my-fleet", _dataset(tmp_path / "data"))
    assert (report.frames, report.issues, report.scenarios) == (3, 1, None)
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
