"""``run --dry-run``: the token budget matches what the engine really spends, and the estimate adds up."""

from __future__ import annotations

import json

import pytest

from poutine_label.budget import BudgetReport
from poutine_label.cli.main import app


def test_dry_run_counts_equal_the_engines_prompt_tokens(runner, demo_dataset, tiny_model_dir, tmp_path):
    base = [
        "run",
        "-d",
        "frames-jsonl",
        "--root",
        str(demo_dataset.root),
        "--store",
        str(tmp_path / "s"),
        "--model",
        str(tiny_model_dir),
        "--format",
        "json",
        "--limit",
        "2",
    ]
    dry = runner.invoke(app, [*base, "--dry-run", "--assume-tokens-per-s", "1000", "--gpus-per-replica", "4"])
    assert dry.exit_code == 0, dry.output
    budget = json.loads(dry.stdout)
    assert not (tmp_path / "s").exists(), "a dry run writes nothing"
    real = json.loads(runner.invoke(app, [*base, "--max-tokens", "40", "--max-attempts", "1"]).stdout)
    assert budget["prompt_tokens"] == real["prompt_tokens"]
    assert budget["image_tokens"] == real["image_tokens"]
    assert len(budget["per_frame"]) == 2
    assert sum(f["prompt_tokens"] for f in budget["per_frame"]) == budget["prompt_tokens"]
    total = budget["prompt_tokens"] + budget["completion_tokens_assumed"]
    assert budget["gpu_hours"] == pytest.approx(total / 1000 / 3600 * 4)


def test_dry_run_without_a_tokenizer_bounds_the_text_tokens(runner, demo_dataset, tmp_path):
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
            "--dry-run",
            "--format",
            "json",
        ],
    )
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["frames"] == 6 and data["skipped"] == 2
    # the 960 x 600 front view under the 512 x 512 budget is 644 x 392: 23 x 14 = 322 tokens
    assert data["image_tokens"] == 6 * (322 + 8 * 54 + 18)
    # the text as UTF-8 bytes plus the chat template's tokens, said to be an upper bound
    assert data["text_tokens_counted"] == "upper bound (UTF-8 bytes)" and data["text_tokens"] > 0
    assert "upper bound" in result.stderr and "--model" in result.stderr


def test_estimate_arithmetic():
    report = BudgetReport(frames=10, image_tokens=5000, text_tokens=7000, prompt_tokens=11800)
    totals = report.totals(completion_tokens_per_frame=300, tokens_per_s=2000, gpus_per_replica=4)
    assert totals["replica_hours"] == pytest.approx((11800 + 3000) / 2000 / 3600)
    assert totals["gpu_hours"] == pytest.approx(4 * totals["replica_hours"])


@pytest.mark.parametrize("reader", ["wod-e2e", "covla"])
def test_dry_run_on_the_demo_data_of_both_readers(runner, reader, tiny_model_dir, tmp_path, monkeypatch):
    """The token budget of the readers' generated data, checked against the engine on one frame."""
    from poutine_label_covla.synthetic import write_covla_dataset
    from poutine_label_wod_e2e.synthetic import write_wod_e2e_dataset

    monkeypatch.setenv("POUTINE_LABEL_CACHE", str(tmp_path / "cache"))
    root = tmp_path / reader
    (write_wod_e2e_dataset if reader == "wod-e2e" else write_covla_dataset)(root)
    base = [
        "run",
        "-d",
        reader,
        "--root",
        str(root),
        "--store",
        str(tmp_path / "s"),
        "--model",
        str(tiny_model_dir),
        "--format",
        "json",
    ]
    dry = runner.invoke(app, [*base, "--dry-run"])
    assert dry.exit_code == 0, dry.output
    budget = json.loads(dry.stdout)
    images = 24 if reader == "wod-e2e" else 3
    assert budget["frames"] > 0 and len(budget["per_frame"]) == budget["frames"]
    # the current front view (WOD-E2E 476 x 532: 17 x 19 patches; CoVLA 644 x 392: 23 x 14) plus
    # smaller ones, 2 delimiters each
    front = "476x532" if reader == "wod-e2e" else "644x392"
    assert all(f["images_wxh"][-1 if reader == "covla" else 16] == front for f in budget["per_frame"])
    assert all(f["image_tokens"] > 322 + 2 * images for f in budget["per_frame"])
    first = runner.invoke(
        app, [*base, "--limit", "1", "--max-tokens", "16", "--max-attempts", "1", "--workers", "0"]
    )
    real = json.loads(first.stdout)
    assert real["prompt_tokens"] == budget["per_frame"][0]["prompt_tokens"]
