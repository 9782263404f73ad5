"""TRL's own trainers on the exported Parquet (opt-in: runs where ``trl`` is installed, on CPU).

One SFT step and one GRPO step of the tiny random Qwen2.5-VL: TRL reads the typed blocks and the
embedded images, and GRPOTrainer hands the ``rfs_*`` columns to the reward functions.
"""

from __future__ import annotations

import pytest

trl = pytest.importorskip("trl")
datasets = pytest.importorskip("datasets")

from export_fixtures import export, wod_dataset, wod_store  # noqa: E402

from poutine_label.rewards import format_reward, rfs_reward  # noqa: E402

pytestmark = pytest.mark.slow


def _common(tmp_path):
    return {
        "output_dir": str(tmp_path / "run"),
        "max_steps": 1,
        "per_device_train_batch_size": 2,
        "report_to": [],
        "use_cpu": True,
        "save_strategy": "no",
        "bf16": False,
    }


def test_sft_trainer_trains_on_the_export(tmp_path_factory, tmp_path, tiny_model_dir):
    out = tmp_path_factory.mktemp("trl-sft")
    export("sft", "--store", str(wod_store(tmp_path_factory)), "--out", str(out), "-f", "trl")
    ds = datasets.load_dataset("parquet", data_files=str(out / "sft.trl.parquet"), split="train")
    args = trl.SFTConfig(max_length=None, **_common(tmp_path))
    result = trl.SFTTrainer(model=str(tiny_model_dir), train_dataset=ds, args=args).train()
    assert result.training_loss > 0


def test_grpo_trainer_passes_the_rfs_columns_to_the_rewards(tmp_path_factory, tmp_path, tiny_model_dir):
    out = tmp_path_factory.mktemp("trl-grpo")
    export("grpo", "-d", "wod-e2e", "--root", str(wod_dataset(tmp_path_factory).root), "--out", str(out))
    ds = datasets.load_dataset("parquet", data_files=str(out / "grpo-train.trl.parquet"), split="train")
    seen: dict = {}

    def spy(completions, **kwargs):
        seen.update(kwargs)
        return rfs_reward(completions, **kwargs)

    args = trl.GRPOConfig(num_generations=2, max_completion_length=8, **_common(tmp_path))
    trl.GRPOTrainer(
        model=str(tiny_model_dir), reward_funcs=[spy, format_reward], train_dataset=ds, args=args
    ).train()
    assert len(seen["rfs_trajectories"][0]) == 3 and len(seen["rfs_trajectories"][0][0]) == 20
    assert seen["rfs_scores"][0] == [10.0, 6.5, 0.0] and seen["rfs_init_speed"][0] > 0


def test_the_exported_trl_recipe_trains_sft_then_grpo_on_the_sft_model(tmp_path_factory, tiny_model_dir):
    """The recipe the export wrote, run as the smoke script runs it (its overrides, nothing else)."""
    import json
    import subprocess
    import sys

    from bench.trainer_smoke import DEMO_MODEL, OVERRIDES

    out = tmp_path_factory.mktemp("trl-recipe")
    tok = ["--tokenizer", str(tiny_model_dir)]
    export("sft", "--store", str(wod_store(tmp_path_factory)), "--out", str(out), "-f", "trl", *tok)
    root = str(wod_dataset(tmp_path_factory).root)
    export("grpo", "-d", "wod-e2e", "--root", root, "--out", str(out), "-f", "trl", "--held-out", "2", *tok)
    reports = {}
    for task in ("sft", "grpo"):
        args = [a.replace(DEMO_MODEL, str(tiny_model_dir)) for a in OVERRIDES[("trl", task)]]
        done = subprocess.run(
            [sys.executable, str(out / "trl_train.py"), task, *args], capture_output=True, text=True, cwd=out
        )
        assert done.returncode == 0, done.stderr[-3000:]
        reports[task] = json.loads(done.stdout.strip().splitlines()[-1])
    assert reports["sft"]["steps"] == reports["grpo"]["steps"] == 1 and reports["sft"]["loss"] > 0
    assert (out / "runs" / "trl-sft" / "config.json").is_file()  # the model GRPO started from
    assert reports["grpo"]["dataset_rows"] > 0
