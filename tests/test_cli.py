"""The CLI through Click's runner: help everywhere, listing, dump, prompt, run, inspect, export, errors."""

from __future__ import annotations

import json

import pytest

from poutine_label.cli.main import app

COMMANDS = [
    [],
    ["run"],
    ["prompt"],
    ["demo"],
    ["datasets"],
    ["datasets", "list"],
    ["datasets", "dump"],
    ["engines"],
    ["engines", "list"],
    ["inspect"],
    ["inspect", "summary"],
    ["export"],
    ["export", "sft"],
    ["export", "grpo"],
    ["score"],
]


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "root")
def test_every_command_has_help(runner, command):
    result = runner.invoke(app, [*command, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output


def test_plugin_lists_show_the_distribution(runner):
    result = runner.invoke(app, ["datasets", "list", "--format", "json"])
    assert result.exit_code == 0
    rows = {r["name"]: r for r in json.loads(result.stdout)}
    assert rows["frames-jsonl"]["distribution"] == "poutine-label"
    table = runner.invoke(app, ["engines", "list"])
    assert table.exit_code == 0 and "transformers" in table.stdout and "poutine-label" in table.stdout


def test_dump_prints_one_json_object_per_frame_with_the_documented_fields(runner, demo_dataset, tmp_path):
    result = runner.invoke(
        app,
        [
            "datasets",
            "dump",
            "frames-jsonl",
            "--root",
            str(demo_dataset.root),
            "--images",
            str(tmp_path / "png"),
        ],
    )
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(records) == len(demo_dataset.records)
    assert set(records[0]) == {
        "key",
        "dataset",
        "split",
        "scenario_id",
        "frame_index",
        "intent",
        "speed_mps",
        "past",
        "future",
        "category",
        "preference",
        "views",
    }
    view = records[0]["views"][0]
    assert set(view) == {"camera", "t_s", "width", "height", "path"}
    from PIL import Image

    with Image.open(view["path"]) as img:
        assert img.format == "PNG" and img.size == (view["width"], view["height"])
    assert records[-1]["future"] is None


def test_prompt_shows_image_tokens(runner, demo_dataset):
    result = runner.invoke(
        app, ["prompt", "-d", "frames-jsonl", "--root", str(demo_dataset.root), "--format", "json"]
    )
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["system"].startswith("You are an expert labeller of driving scenarios.")
    assert data["user"].count("<image>") == 9
    assert data["image_tokens"] == 322 + 8 * 54 + 2 * 9  # 960 x 600 -> 644 x 392 (W x H)
    front = next(i for i in data["images"] if i["camera"] == "FRONT" and i["t_s"] == 0.0)
    assert (front["native_width"], front["native_height"], front["width"], front["height"]) == (
        960,
        600,
        644,
        392,
    )


def test_errors_are_one_line_with_a_next_step(runner, tmp_path):
    result = runner.invoke(app, ["inspect", "summary", "--store", str(tmp_path / "nope")])
    assert result.exit_code == 3
    lines = result.stderr.strip().splitlines()
    assert lines[0].startswith("error (store): no caption store at")
    assert lines[1].strip().startswith("next step:")
    assert "Traceback" not in result.output
    bad = runner.invoke(app, ["datasets", "dump", "no-such-reader", "--root", str(tmp_path)])
    assert bad.exit_code == 1 and "no dataset named 'no-such-reader'" in bad.stderr


def test_debug_env_shows_the_traceback(runner, tmp_path, monkeypatch):
    monkeypatch.setenv("POUTINE_LABEL_DEBUG", "1")
    result = runner.invoke(app, ["inspect", "summary", "--store", str(tmp_path / "nope")])
    assert result.exit_code == 3 and "Traceback" in result.stderr


def test_run_inspect_export_with_the_scripted_engine(runner, demo_dataset, tmp_path, scripted_engine):
    store = tmp_path / "store"
    args = [
        "run",
        "-d",
        "frames-jsonl",
        "--root",
        str(demo_dataset.root),
        "--store",
        str(store),
        "-e",
        "scripted",
        "-m",
        "scripted-model",
        "--format",
        "json",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["captions"] == 6 and report["status"] == "completed"
    again = json.loads(runner.invoke(app, args).stdout)
    assert again["captions"] == 0 and again["already_done"] == 6

    summary = runner.invoke(app, ["inspect", "summary", "--store", str(store), "--format", "json"])
    data = json.loads(summary.stdout)
    assert data["captions"] == 6 and data["failure_rate"] == 0.0
    assert data["yes_rate"]["pedestrian"] == 0.0 and data["command"]["lane_follow"] == 6
    table = runner.invoke(app, ["inspect", "summary", "--store", str(store)])
    assert table.exit_code == 0 and "yes-rate per class" in table.stdout

    out = tmp_path / "export"
    exported = runner.invoke(app, ["export", "sft", "--store", str(store), "--out", str(out)])
    assert exported.exit_code == 0, exported.output
    rows = [json.loads(line) for line in (out / "sft.jsonl").read_text().splitlines()]
    # frames-jsonl captioned whole: every frame, each with its caption (the default share uses every
    # caption where every pool frame has one), and nothing to warn about
    assert len(rows) == 6
    cot = [r for r in rows if len(r["messages"]) == 9]
    assert len(cot) == 6 and json.loads(exported.stdout)["datasets"]["frames-jsonl"]["captions_used"] == 6
    assert json.loads(exported.stdout)["warnings"] == [] and "warning" not in exported.stderr
    messages = cot[0]["messages"]
    assert [m["role"] for m in messages] == ["system"] + ["user", "assistant"] * 4
    assert messages[1]["content"].count("<image>") == len(rows[0]["images"]) == 3
    assert all((out / p).is_file() for p in rows[0]["images"])
    assert messages[8]["content"].count("[") == 5


def test_bad_option_values_are_usage_errors(runner, demo_dataset, tmp_path):
    result = runner.invoke(
        app,
        [
            "run",
            "-d",
            "frames-jsonl",
            "--root",
            str(demo_dataset.root),
            "--store",
            str(tmp_path / "s"),
            "-m",
            "x",
            "--current-front-pixels",
            "big",
        ],
    )
    assert result.exit_code == 1 and "pixel budget" in result.stderr
