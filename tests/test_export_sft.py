"""SFT export: the paper's prompts, CoT and trajectory-only samples, images, selection, history."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from export_fixtures import covla_dataset, export, read_jsonl, wod_dataset, wod_store, wod_store_twice
from PIL import Image
from typer.testing import CliRunner

from poutine_label.cli.main import app
from poutine_label.export.captions import CaptionIndex
from poutine_label.export.images import EXPORT_MAX_SIZE, ImageWriter
from poutine_label.export.samples import ExportError, Sample, validate_sample
from poutine_label.export.selection import held_out_scenarios, select_scenario, unit_hash
from poutine_label.export.sft import load_sft_prompts, trajectory_text
from poutine_label.frames import FrameKey, ReaderIssue
from poutine_label.plugins import ReaderOptions, open_reader
from poutine_label.prompts import format_xy
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES
from poutine_label.store import CaptionStore

DATA = Path(__file__).parent / "data"


def paper_listing(name: str) -> str:
    """The paper's lstlisting as printed (as tests/test_prompts.py reads it)."""
    text = (DATA / f"paper_{name}.lst").read_text(encoding="utf-8").replace("$\\in$", "∈")
    return "\n".join(line.rstrip() for line in text.splitlines())


def _printed(text: str) -> str:
    return "\n".join(line.rstrip() for line in text.rstrip("\n").splitlines())


def test_sft_system_prompts_are_the_papers_text():
    prompts = load_sft_prompts("default")
    assert _printed(prompts.cot_system) == paper_listing("sft_cot_system")
    assert _printed(prompts.trajectory_system) == paper_listing("sft_trajectory_system")
    covla = load_sft_prompts("covla")
    for ours, paper in (
        (covla.cot_system, "sft_cot_system"),
        (covla.trajectory_system, "sft_trajectory_system"),
    ):
        expected = paper_listing(paper).replace(
            "1 frame of multi-view images collected from the ego-vehicle at the present timestep",
            "3 frames of front-view images collected from the ego-vehicle over the last 1 second",
        )
        assert _printed(ours) == expected != paper_listing(paper)


def _native_pool(truth) -> dict[str, np.ndarray]:
    """The SFT pool: every training record of the generated release (10 Hz), key -> future.

    Read through the reader's training frames, checked against the generator's truth: one frame
    per record, the three front cameras at t = 0, and the annotation frames' futures.
    """
    reader = open_reader("wod-e2e", truth.root, ReaderOptions(stride_s=0.1, purpose="training"))
    frames = [f for f in reader.iter_frames("training") if not isinstance(f, ReaderIssue)]
    names = [n for n, r in truth.records.items() if r.split == "training"]
    assert len(frames) == len(names)
    for f in frames:
        assert [(v.camera, v.t_s) for v in f.views] == [
            ("FRONT", 0.0),
            ("FRONT_LEFT", 0.0),
            ("FRONT_RIGHT", 0.0),
        ]
    truth_futures = {f.key: f.future for f in truth.frames if f.split == "training"}
    pool = {str(f.key): f.future_xy for f in frames}
    for key, future in truth_futures.items():
        np.testing.assert_array_equal(pool[key], future)
    return pool


@pytest.fixture(scope="module")
def sft_all(tmp_path_factory):
    """The default export of the WOD store: the native-rate pool, the paper's fraction and share."""
    out = tmp_path_factory.mktemp("sft-all")
    summary = export("sft", "--store", str(wod_store(tmp_path_factory)), "--out", str(out))
    return out, summary, read_jsonl(out / "sft.jsonl")


def test_captioned_frames_are_four_turn_cot_and_the_others_trajectory_only(sft_all, tmp_path_factory):
    _, summary, rows = sft_all
    truth = wod_dataset(tmp_path_factory)
    pool = _native_pool(truth)
    training = {f.key: f for f in truth.frames if f.split == "training"}
    assert {r["frame_key"] for r in rows} <= set(pool)
    store = CaptionStore.open(wod_store(tmp_path_factory))
    captions = {c["frame_key"]: c for c in store.iter_captions() if c["split"] == "training"}
    assert 0 < len(captions) < len(training)
    d = summary["datasets"]["wod-e2e"]
    assert d["pool_frames"] == len(pool) and d["pool_stride_s"] == pytest.approx(0.1)
    assert summary["settings"]["fraction"] == 0.2 and summary["settings"]["caption_share"] == 0.5
    # the captions cannot fill half of 20 % of the 10 Hz frames here (every other 1 Hz frame is
    # captioned): every caption is used once, as many trajectory-only samples, and it is said
    assert summary["cot"] == d["captions_used"] == d["captions_available"] == len(captions)
    assert summary["trajectory"] == summary["cot"] and d["captions_short"] > 0
    assert any("could not fill their share" in w for w in summary["warnings"])
    assert summary["caption_source"].startswith(("current_captions", "captions"))
    assert summary["lengths"]["longest_sample_tokens"] > summary["lengths"]["longest_prompt_tokens"] > 0
    for row in rows:
        messages = row["messages"]
        future = pool[row["frame_key"]]
        assert row["messages"][1]["content"].count("<image>") == len(row["images"]) == 3
        if row["frame_key"] in captions:
            caption = captions[row["frame_key"]]
            assert [m["role"] for m in messages] == ["system"] + ["user", "assistant"] * 4
            assert messages[0]["content"] == load_sft_prompts().cot_system
            assert [messages[i]["content"] for i in (3, 5, 7)] == [
                "Task 2: Natural Language Explanation",
                "Task 3: Meta-Behaviour Selection",
                "Task 4: Future Trajectory Prediction",
            ]
            assert messages[1]["content"].endswith("Task 1: Critical Objects and Conditions Detection")
            objects = json.loads(messages[2]["content"])["critical_objects"]
            assert list(objects) == list(CRITICAL_OBJECT_CLASSES)
            assert all(objects[c] == ("yes" if caption[f"critical_{c}"] else "no") for c in objects)
            assert json.loads(messages[4]["content"]) == {"explanation": caption["explanation"]}
            assert json.loads(messages[6]["content"])["meta_behaviour"] == {
                "speed": caption["speed"],
                "command": caption["command"],
            }
            assert messages[8]["content"] == trajectory_text(future, 2)
        else:
            assert row["frame_key"] not in captions
            assert [m["role"] for m in messages] == ["system", "user", "assistant"]
            assert messages[0]["content"] == load_sft_prompts().trajectory_system
            assert messages[1]["content"].endswith(
                "Given the input, predict the optimal 5-second future trajectory."
            )
            assert messages[2]["content"] == "Future trajectory: " + trajectory_text(future, 2)
        assert messages[-1]["content"].count("[") == 5


def test_the_first_user_turn_labels_each_front_camera_then_gives_intent_and_past(sft_all, tmp_path_factory):
    out, _, rows = sft_all
    truth = wod_dataset(tmp_path_factory)
    row = rows[0]
    frame = truth.frame(row["frame_key"])
    text = row["messages"][1]["content"]
    assert text.startswith(
        "front view, t=0.0s <image>, front-left view, t=0.0s <image>, front-right view, t=0.0s <image>. "
    )
    assert f"The ego vehicle's intent is {frame.intent.lower().replace('_', ' ')}. " in text
    past = format_xy(frame.past, 2)
    assert past.endswith("[0.00, 0.00]") and past.count("[") == 16
    assert f"The 4-second historical [x,y] trajectory is {past}. " in text
    # each image is that camera's current frame, shrunk to fit 512 x 512, stored under its hash
    reader = open_reader("wod-e2e", truth.root, ReaderOptions())
    key = FrameKey.parse(row["frame_key"])
    live = next(f for f in reader.iter_frames(key.split) if getattr(f, "key", None) == key)
    expected = ImageWriter(out / "_check")
    for camera, rel in zip(("FRONT", "FRONT_LEFT", "FRONT_RIGHT"), row["images"], strict=True):
        view = next(v for v in live.views if v.camera == camera and v.t_s == 0.0)
        assert expected.add(view) == rel
        data = (out / rel).read_bytes()
        assert rel == f"images/{rel.split('/')[1]}/{hashlib.blake2b(data, digest_size=32).hexdigest()}.jpg"
        with Image.open(out / rel) as img:
            assert img.format == "JPEG" and max(img.size) <= 512 and img.size == (461, 512)


def test_selection_fraction_and_caption_share_are_seeded_and_per_scenario(tmp_path_factory):
    store, out = wod_store(tmp_path_factory), tmp_path_factory.mktemp("sft-sel")
    args = ["--store", str(store), "--fraction", "0.5", "--caption-share", "0", "--seed", "3"]
    a = export("sft", *args, "--out", str(out / "a"))
    b = export("sft", *args, "--out", str(out / "b"))
    assert (out / "a" / "sft.jsonl").read_bytes() == (out / "b" / "sft.jsonl").read_bytes()
    assert a["samples"] == b["samples"] and 0 < a["samples"] < a["frames_with_future"]
    per_scenario: dict[str, int] = {}
    for row in read_jsonl(out / "a" / "sft.jsonl"):
        scenario = row["frame_key"].rsplit("/", 1)[0]
        per_scenario[scenario] = per_scenario.get(scenario, 0) + 1
    # 31, 41 and 31 frames at 10 Hz: half of each, rounded up or down by the seeded draw
    assert len(per_scenario) == 3
    assert sorted(per_scenario.values()) in (
        [15, 15, 20],
        [15, 15, 21],
        [15, 16, 20],
        [15, 16, 21],
        [16, 16, 20],
        [16, 16, 21],
        [15, 20, 16],
        [16, 20, 16],
    )


def _frames(scenario: str, n: int):
    return [SimpleNamespace(key=FrameKey("ds", "train", scenario, i)) for i in range(n)]


def test_selection_rule_exact_per_scenario_stable_and_seed_dependent():
    scenarios = {f"s{i:02d}": _frames(f"s{i:02d}", 20) for i in range(30)}
    everything = {str(f.key) for frames in scenarios.values() for f in frames}

    def pick(seed, names, share=0.5, fraction=0.2):
        out = {}
        for name in names:
            for c in select_scenario(
                name, scenarios[name], everything, fraction=fraction, caption_share=share, seed=seed
            ):
                out[str(c.frame.key)] = c.use_caption
        return out

    chosen = pick(0, scenarios)
    for name in scenarios:  # 20 % of 20 frames is exactly 4, half of them with their caption
        mine = [v for k, v in chosen.items() if f"/{name}/" in k]
        assert len(mine) == 4 and sum(mine) == 2
    assert pick(0, scenarios) == chosen
    assert pick(1, scenarios) != chosen
    # adding scenarios changes nothing already selected
    first = list(scenarios)[:10]
    assert pick(0, first) == {k: v for k, v in chosen.items() if k.split("/")[2] in first}
    # fractional counts round per scenario with the right mean (0.1 x 15 = 1.5)
    counts = [
        len(select_scenario(s, _frames(s, 15), set(), fraction=0.1, caption_share=0, seed=0))
        for s in (f"t{i}" for i in range(400))
    ]
    assert set(counts) == {1, 2} and abs(np.mean(counts) - 1.5) < 0.1
    # no captions where the share asks for them: the share is kept and the shortfall reported
    none = select_scenario("x", _frames("x", 10), set(), fraction=1, caption_share=1, seed=0)
    assert len(none) == 0 and none.captions_short == 10
    assert held_out_scenarios(list(scenarios), 3, 0) == held_out_scenarios(list(reversed(scenarios)), 3, 0)
    assert 0 <= unit_hash(0, "a", "b") < 1


def test_selection_draws_trajectory_only_samples_between_the_captions():
    # a 10 Hz scenario of 200 frames captioned at 1 Hz (every 10th frame): the paper's settings
    frames = _frames("s", 200)
    captioned = {str(f.key) for f in frames if f.key.frame_index % 10 == 0}
    sel = select_scenario("s", frames, captioned, fraction=0.2, caption_share=0.5, seed=0)
    cot = [c for c in sel if c.use_caption]
    traj = [c for c in sel if not c.use_caption]
    assert len(cot) == len(traj) == 20 and sel.captions_short == 0 and sel.trajectory_at_captioned == 0
    assert {str(c.frame.key) for c in cot} == captioned
    assert not {str(c.frame.key) for c in traj} & captioned
    # 19 captions (a sequence whose first second has no history): all used, as many trajectory-only
    fewer = captioned - {"ds/train/s/0"}
    sel = select_scenario("s", frames, fewer, fraction=0.2, caption_share=0.5, seed=0)
    assert sum(c.use_caption for c in sel) == 19 == sum(not c.use_caption for c in sel)
    assert sel.captions_short == 1
    # every frame captioned (a frames-jsonl dataset): trajectory-only samples come from captioned frames
    everything = {str(f.key) for f in frames}
    sel = select_scenario("s", frames, everything, fraction=1, caption_share=0.5, seed=0)
    assert len(sel) == 200 and sel.trajectory_at_captioned == 100


def test_no_history_removes_intent_and_past_but_keeps_the_papers_system_prompt(tmp_path_factory):
    store, out = wod_store(tmp_path_factory), tmp_path_factory.mktemp("sft-nohist")
    export("sft", "--store", str(store), "--out", str(out / "none"), "--no-history")
    export("sft", "--store", str(store), "--out", str(out / "past"), "--no-intent")
    for row in read_jsonl(out / "none" / "sft.jsonl"):
        first = row["messages"][1]["content"]
        assert "intent is" not in first and "historical" not in first
        assert first.startswith("front view, t=0.0s <image>") and first.count("<image>") == 3
        assert row["messages"][0]["content"].startswith("You are an expert driver.\nInput:\n")
    for row in read_jsonl(out / "past" / "sft.jsonl"):
        assert "intent is" not in row["messages"][1]["content"]
        assert "The 4-second historical [x,y] trajectory is" in row["messages"][1]["content"]


def test_covla_samples_show_the_front_camera_over_the_last_second(tmp_path_factory):
    root, out = covla_dataset(tmp_path_factory), tmp_path_factory.mktemp("sft-covla")
    summary = export("sft", "-d", "covla", "--root", str(root), "--out", str(out), "--fraction", "0.5")
    rows = read_jsonl(out / "sft.jsonl")
    assert summary["cot"] == 0 and len(rows) == summary["samples"] > 0
    for row in rows:
        assert row["messages"][0]["content"] == load_sft_prompts("covla").trajectory_system
        assert "3 frames of front-view images" in row["messages"][0]["content"]
        assert row["messages"][1]["content"].startswith(
            "front view, t=-1.0s <image>, front view, t=-0.5s <image>, front view, t=0.0s <image>. "
        )
        assert len(set(row["images"])) == 3
        with Image.open(out / row["images"][0]) as img:
            assert img.size == (512, 321)  # 1928 x 1208 fitted into 512 x 512


def test_one_caption_per_frame_the_newest(tmp_path_factory):
    store = CaptionStore.open(wod_store_twice(tmp_path_factory))
    index = CaptionIndex.load(store)
    con = store.connect()
    rows = con.execute("SELECT frame_key, caption_id, run_id, created_at FROM captions").fetchall()
    keys = {r[0] for r in rows}
    assert len(rows) == 2 * len(keys) == 2 * len(index) and index.duplicates == len(keys)
    for key in keys:
        mine = sorted((r for r in rows if r[0] == key), key=lambda r: (r[3], r[1]))
        assert index.get(key)["caption_id"] == mine[-1][1]
    summary = export(
        "sft", "--store", str(store.root), "--out", str(tmp_path_factory.mktemp("sft-2")), "--fraction", "1"
    )
    assert summary["cot"] == len(keys) and summary["captions_superseded"] == len(keys)


def test_errors_are_one_line_with_a_next_step(tmp_path_factory, tmp_path):
    runner = CliRunner()
    store = wod_store(tmp_path_factory)
    empty = CaptionStore.create(tmp_path / "empty").root
    result = runner.invoke(app, ["export", "sft", "--store", str(empty), "--out", str(tmp_path / "o")])
    assert (
        result.exit_code == 1 and "which dataset to export" in result.stderr and "--dataset" in result.stderr
    )
    result = runner.invoke(
        app, ["export", "sft", "--store", str(store), "--out", str(tmp_path / "o"), "--fraction", "0"]
    )
    assert result.exit_code == 1 and "fraction must be in (0, 1]" in result.stderr
    result = runner.invoke(
        app, ["export", "grpo", "-d", "wod-e2e", "--root", "x", "--out", "o", "-f", "llamafactory"]
    )
    assert result.exit_code == 2
    root = wod_dataset(tmp_path_factory).root
    result = runner.invoke(
        app,
        [
            "export",
            "grpo",
            "-d",
            "wod-e2e",
            "--root",
            str(root),
            "--out",
            str(tmp_path / "g"),
            "--split",
            "training",
        ],
    )
    assert result.exit_code == 1 and "no frame of wod-e2e (training) has rated trajectories" in result.stderr
    assert not (tmp_path / "o" / "sft.jsonl").exists()


def test_every_record_is_validated_and_names_its_frame():
    good = Sample(
        key="ds/train/s/0",
        kind="trajectory",
        messages=[
            {"role": "system", "content": "S"},
            {"role": "user", "content": "front view <image>. go"},
            {"role": "assistant", "content": "Future trajectory: [1, 2]"},
        ],
        images=["images/aa/x.jpg"],
        dataset="ds",
        split="train",
        scenario_id="s",
        frame_index=0,
    )
    validate_sample(good)
    bad = [
        {"images": ["images/aa/x.jpg", "images/aa/y.jpg"]},
        {"messages": [good.messages[0], good.messages[2], good.messages[1]]},
        {"messages": [good.messages[1], good.messages[2]]},
        {"messages": [*good.messages[:2], {"role": "assistant", "content": " "}]},
        {"images": ["/abs/x.jpg"]},
        {"kind": "grpo"},
    ]
    for change in bad:
        sample = Sample(**{**good.__dict__, **change})
        with pytest.raises(ExportError, match="ds/train/s/0"):
            validate_sample(sample)
    assert EXPORT_MAX_SIZE == (512, 512)


def test_a_bad_record_stops_the_export_and_leaves_no_file(tmp_path_factory, tmp_path, monkeypatch):
    from poutine_label.export import samples

    original = samples.SampleBuilder.trajectory

    def one_image_too_many(self, frame):
        sample = original(self, frame)
        return Sample(**{**sample.__dict__, "images": [*sample.images, sample.images[0]]})

    monkeypatch.setattr(samples.SampleBuilder, "trajectory", one_image_too_many)
    store = wod_store(tmp_path_factory)
    for fmt in ("swift", "trl"):
        result = CliRunner().invoke(
            app,
            [
                "export",
                "sft",
                "--store",
                str(store),
                "--out",
                str(tmp_path),
                "-f",
                fmt,
                "--caption-share",
                "0",
            ],
        )
        assert (
            result.exit_code == 1
            and "wod_e2e/training/" in result.stderr
            and "3 <image> tags for 4 images" in result.stderr
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images"]


def test_drop_flagged_leaves_the_audit_flagged_captions_out(tmp_path_factory):
    store = CaptionStore.open(wod_store(tmp_path_factory))
    con = store.connect()
    if not con.execute("SELECT count(*) FROM duckdb_views() WHERE view_name = 'flags'").fetchone()[0]:
        pytest.skip("this store has no audit flags")
    flagged = {r[0] for r in con.execute("SELECT caption_id FROM flags").fetchall()}
    kept = CaptionIndex.load(store, drop_flagged=True)
    assert not {c["caption_id"] for c in kept.by_key.values()} & flagged
    summary = export(
        "sft",
        "--store",
        str(store.root),
        "--out",
        str(tmp_path_factory.mktemp("sft-f")),
        "--drop-flagged",
        "--fraction",
        "1",
    )
    assert summary["cot"] == len([k for k in kept.by_key if "/training/" in k])
    assert "flagged captions dropped" in summary["caption_source"]
