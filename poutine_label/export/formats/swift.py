"""ms-swift: ``messages`` + ``images`` JSONL (SFT and GRPO).

String content with ``<image>`` tags, images as paths relative to the export folder (ms-swift tries
a relative path as is, then under ``$ROOT_IMAGE_DIR``: run from the export folder or set it).
GRPO rows are the prompt only (system + user; swift drops a trailing assistant turn anyway) plus
extra columns, which ms-swift hands to every reward function as keyword lists: the RFS inputs are
prefixed ``rfs_`` because swift's preprocessor renames columns such as ``label``, ``system`` or
``images``; ``solution`` (the top-rated trajectory as text) is a name swift keeps for GRPO.

A GRPO export also writes ``swift_rfs_plugin.py``, the reward plugin ``swift rlhf
--external_plugins`` loads (it registers :mod:`poutine_label.rewards`' functions as ``orms``). The recipe is
``swift_train.sh sft|grpo``: GRPO starts from the SFT stage's newest checkpoint.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from poutine_label.export.formats.base import (
    FormatWriter,
    JsonLinesWriter,
    check_string_record,
    write_reward_module,
)
from poutine_label.export.formats.recipes import (
    TRAINERS,
    command_lines,
    exports_of,
    latest,
    option,
    shell_recipe,
    write_recipe,
)
from poutine_label.export.samples import ExportError, Sample

SFT_COLUMNS = {"messages", "images", "frame_key"}
GRPO_COLUMNS = SFT_COLUMNS | {
    "solution",
    "rfs_trajectories",
    "rfs_scores",
    "rfs_init_speed",
    "scenario_id",
    "frame_index",
    "category",
}

REWARD_FILE = "swift_rfs_plugin.py"
REWARD_SOURCE = '''"""ms-swift reward plugin: swift rlhf --external_plugins THIS_FILE --reward_funcs rfs traj_format"""
from swift.rewards import orms

from poutine_label.rewards import CombinedReward, FormatReward, RFSReward

orms["rfs"] = RFSReward  # clip((RFS - 4) / 6, 0, 1) from the rfs_* columns
orms["traj_format"] = FormatReward  # 1 for exactly five [x, y] waypoints (swift's own "format" is another)
orms["rfs_total"] = CombinedReward  # both in one function
'''


def grpo_columns(sample: Sample) -> dict[str, Any]:
    """The reward inputs every GRPO format carries (``poutine_label.rewards`` reads the ``rfs_*``)."""
    ref = sample.reference
    assert ref is not None
    return {
        "solution": sample.solution,
        "rfs_trajectories": ref.trajectories,
        "rfs_scores": ref.scores,
        "rfs_init_speed": ref.init_speed,
        "scenario_id": sample.scenario_id,
        "frame_index": sample.frame_index,
        "category": sample.category,
    }


class SwiftWriter(JsonLinesWriter):
    name = "swift"
    tasks = frozenset({"sft", "grpo"})
    extension = ".jsonl"
    description = "ms-swift: messages + images JSONL (--dataset FILE); GRPO adds rfs_* columns"

    def convert(self, sample: Sample) -> dict[str, Any]:
        record: dict[str, Any] = {
            "messages": sample.messages,
            "images": sample.images,
            "frame_key": sample.key,
        }
        if self.task == "grpo":
            record |= grpo_columns(sample)
        return record

    def check(self, key: str, record: dict[str, Any]) -> None:
        check_string_record(key, record["messages"], record["images"], ends_with=self.ends_with)
        expected = GRPO_COLUMNS if self.task == "grpo" else SFT_COLUMNS
        if set(record) != expected:
            raise ExportError(key, f"ms-swift columns {sorted(record)} differ from {sorted(expected)}")

    @classmethod
    def write_recipe(cls, out_dir: Path, exports: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
        return swift_recipe(out_dir, exports)

    @classmethod
    def extra_files(cls, out_dir: Path, task: str, written: Sequence[FormatWriter]) -> dict[str, str]:
        """GRPO: the reward plugin, once per export (it names no file)."""
        return write_reward_module(out_dir, task, REWARD_FILE, REWARD_SOURCE)


RECIPE = "swift_train.sh"
QWEN_VL = ("--model_type qwen2_5_vl", "--template qwen2_5_vl")  # swift matches no template for a local folder


def swift_recipe(out_dir: Path, exports: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``swift_train.sh sft|grpo``: ``swift sft`` into runs/swift-sft, ``swift rlhf`` from its newest checkpoint."""
    inp = exports_of(out_dir, exports)
    limits = inp.limits()
    sft_dir, grpo_dir = inp.run_dir("swift", "sft"), inp.run_dir("swift", "grpo")
    common = ["--tuner_type full", "--max_pixels 262144", "--truncation_strategy delete"]
    stages: dict[str, str] = {}
    if inp.sft_files():
        stages["sft"] = command_lines(
            "swift sft",
            option("--model", inp.base_model()),
            *QWEN_VL,
            option("--dataset", *inp.sft_files()),
            *common,
            option("--max_length", limits.sample_limit),  # the whole sample
            "--learning_rate 1e-5 --num_train_epochs 2 --torch_dtype bfloat16",
            option("--output_dir", sft_dir),
        )
    if inp.grpo_files("train"):
        heldout = inp.grpo_files("heldout")
        stages["grpo"] = latest(f"{sft_dir}/checkpoint-* {sft_dir}/*/checkpoint-*", "SFT checkpoint", "sft")
        stages["grpo"] += command_lines(
            "swift rlhf --rlhf_type grpo",
            '--model "$MODEL"',
            *QWEN_VL,
            option("--dataset", *inp.grpo_files("train")),
            *([option("--val_dataset", *heldout)] if heldout else []),
            option("--external_plugins", REWARD_FILE),
            "--reward_funcs rfs traj_format",
            "--num_generations 8 --per_device_train_batch_size 8 --per_device_eval_batch_size 8",
            "--beta 0.04 --temperature 0.9 --learning_rate 1e-6 --torch_dtype bfloat16",
            *common,
            option("--max_length", limits.prompt_limit),  # the prompt, for GRPO
            "--max_completion_length 256",
            option("--output_dir", grpo_dir),
        )
    text = shell_recipe(TRAINERS["swift"], inp, RECIPE, stages)
    return write_recipe(
        out_dir,
        RECIPE,
        text,
        sample_limit=limits.sample_limit,
        prompt_limit=limits.prompt_limit,
        sft_output=str(sft_dir),
        grpo_model=f"{sft_dir}/[*/]checkpoint-* (the newest)",
    )
