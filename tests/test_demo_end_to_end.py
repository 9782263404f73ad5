"""The README's demo path, end to end on the tiny random-weight model (real engine, real store)."""

from __future__ import annotations

import json

import jsonschema
import pytest

from poutine_label.cli.main import app
from poutine_label.resources import schemas_dir
from poutine_label.store import CaptionStore

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from poutine_label.synthetic.demo import write_demo

    return write_demo(tmp_path_factory.mktemp("demo"))


def run_args(demo, store, *extra):
    return [
        "run",
        "--dataset",
        "frames-jsonl",
        "--root",
        str(demo.frames_jsonl),
        "--store",
        str(store),
        "--model",
        str(demo.model),
        "--format",
        "json",
        *extra,
    ]


def test_demo_command_prints_the_run_commands(runner, tmp_path):
    result = runner.invoke(app, ["demo", str(tmp_path / "d")])
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert lines[0].startswith("poutine-label run --dataset frames-jsonl")
    assert "random weights" in result.stderr
    assert (tmp_path / "d" / "models" / "tiny-qwen2.5-vl-random" / "README.md").is_file()


def test_demo_run_stores_only_schema_valid_captions_and_is_idempotent(runner, demo):
    result = runner.invoke(app, run_args(demo, demo.store))
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["captions"] + report["failures"] == 6 and report["skipped"] == 2

    schema = json.loads((schemas_dir() / "annotation.schema.json").read_text())
    validator = jsonschema.Draft202012Validator(schema)
    store = CaptionStore.open(demo.store)
    rows = list(store.iter_captions())
    assert len(rows) == report["captions"] > 0
    for row in rows:
        validator.validate(json.loads(row["answer_json"]))
        assert row["engine"] == "transformers" and row["model"] == "tiny-qwen2.5-vl-random"
        assert (
            row["completion_tokens"] > 0 and row["image_tokens"] == 772
        )  # the front view under the 512 x 512 budget

    again = json.loads(runner.invoke(app, run_args(demo, demo.store)).stdout)
    assert again["captions"] == 0 and again["failures"] == 0 and again["already_done"] == 6
    assert CaptionStore.open(demo.store).count("captions") == report["captions"]

    summary = json.loads(
        runner.invoke(app, ["inspect", "summary", "--store", str(demo.store), "--format", "json"]).stdout
    )
    assert summary["captions"] == report["captions"]
    exported = runner.invoke(
        app,
        [
            "export",
            "sft",
            "--store",
            str(demo.store),
            "--out",
            str(demo.export),
            "--tokenizer",
            str(demo.model),
            "--caption-share",  # the paper's share (the default takes every caption here), so that
            "0.5",  # trajectory-only prompts are measured too
        ],
    )
    assert exported.exit_code == 0, exported.output
    rows = [json.loads(line) for line in (demo.export / "sft.jsonl").read_text().splitlines()]
    # frames-jsonl: every train frame (fraction 1), half of them with their caption (the paper's share)
    assert len(rows) == report["captions"] + report["failures"] == 6
    exported_summary = json.loads(exported.stdout)
    assert sum(len(r["messages"]) == 9 for r in rows) == exported_summary["cot"] == 3
    check_recipe_limits_cover(exported_summary)
    assert (
        f"--max_length {exported_summary['recipe']['sample_limit']}"
        in (demo.export / "swift_train.sh").read_text()
    )


def check_recipe_limits_cover(summary: dict) -> None:
    """The limits of the recipe the export wrote cover the demo's longest sample and prompt (counted
    with the demo model's tokenizer, whose small vocabulary counts more than Qwen's)."""
    lengths, recipe = summary["lengths"], summary["recipe"]
    assert lengths["text_tokens"].startswith("tokenizer ")
    assert recipe["sample_limit"] >= lengths["longest_sample_tokens"] > 0, (recipe, lengths)
    assert recipe["prompt_limit"] >= lengths["longest_prompt_tokens"] > 0, (recipe, lengths)


def test_truncated_model_answers_become_failures_with_raw_text(runner, demo, tmp_path):
    store = tmp_path / "store"
    result = runner.invoke(
        app, run_args(demo, store, "--max-tokens", "12", "--max-attempts", "2", "--limit", "2")
    )
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert (report["captions"], report["failures"]) == (0, 2)
    con = CaptionStore.open(store).connect()
    rows = con.execute("SELECT reason, raw_text, attempts, finish_reason FROM failures").fetchall()
    assert all(r[0] == "length" and r[1] and r[2] == 2 and r[3] == "length" for r in rows)
    assert con.execute("SELECT count(*) FROM captions").fetchone()[0] == 0
