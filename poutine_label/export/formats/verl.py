"""verl: RL Parquet (``data_source``, ``prompt``, ``images``, ``reward_model``, ``extra_info``).

``prompt`` is a chat list with *string* content; verl's ``RLHFDataset`` splits it on ``<image>`` and
asserts the count equals ``images``. Images are ``{bytes, path}`` structs with the bytes embedded
(typed ``List(Image())`` for ``datasets``; verl accepts the PIL images or the dicts), ``path`` kept
as the image's name in the export folder for provenance. ``reward_model.ground_truth`` is a JSON
string ``{"trajectories", "scores", "init_speed"}``, which :func:`poutine_label.rewards.compute_score`
reads, and ``extra_info`` a dict (verl writes ``num_turns`` into it) with the lookup keys.

SFT rows are verl's multi-turn SFT shape: ``messages`` (string content with ``<image>`` tags) +
``images``, from the same Parquet layout.

A GRPO export also writes ``verl_reward.py``, the module ``custom_reward_function.path`` names
(it re-exports :func:`poutine_label.rewards.compute_score`). The recipe is ``verl_train.sh
sft|grpo``: GRPO starts from the Hugging Face copy of the SFT stage's newest checkpoint.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

from poutine_label.export.formats.base import FormatWriter, check_string_record, write_reward_module
from poutine_label.export.formats.parquet import (
    IMAGES_FEATURE,
    IMAGES_TYPE,
    INT64,
    STRING,
    STRING_MESSAGES_FEATURE,
    STRING_MESSAGES_TYPE,
    ParquetSink,
    image_structs,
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

ABILITY = "driving"
REWARD_FILE = "verl_reward.py"
REWARD_SOURCE = '''"""verl reward: custom_reward_function.path=THIS_FILE custom_reward_function.name=compute_score"""
from poutine_label.rewards import compute_score

__all__ = ["compute_score"]
'''
EXTRA_INFO_TYPE = pa.struct(
    [
        ("split", pa.string()),
        ("index", pa.int64()),
        ("frame_key", pa.string()),
        ("dataset", pa.string()),
        ("source_split", pa.string()),
        ("scenario_id", pa.string()),
        ("frame_index", pa.int64()),
        ("category", pa.string()),
    ]
)
EXTRA_INFO_FEATURE = {
    "split": STRING,
    "index": INT64,
    "frame_key": STRING,
    "dataset": STRING,
    "source_split": STRING,
    "scenario_id": STRING,
    "frame_index": INT64,
    "category": STRING,
}
REWARD_MODEL_TYPE = pa.struct([("style", pa.string()), ("ground_truth", pa.string())])
REWARD_MODEL_FEATURE = {"style": STRING, "ground_truth": STRING}


def data_source(dataset: str) -> str:
    """verl picks the reward function by ``data_source``: ``wod_e2e_rfs`` for WOD-E2E."""
    return f"{dataset}_rfs"


def _fields(task: str) -> list[tuple[str, pa.DataType, pa.DataType, dict[str, Any]]]:
    if task == "grpo":
        named = [
            ("data_source", pa.string(), STRING),
            ("ability", pa.string(), STRING),
            ("prompt", STRING_MESSAGES_TYPE, STRING_MESSAGES_FEATURE),
            ("images", IMAGES_TYPE, IMAGES_FEATURE),
            ("reward_model", REWARD_MODEL_TYPE, REWARD_MODEL_FEATURE),
            ("extra_info", EXTRA_INFO_TYPE, EXTRA_INFO_FEATURE),
        ]
    else:
        named = [
            ("messages", STRING_MESSAGES_TYPE, STRING_MESSAGES_FEATURE),
            ("images", IMAGES_TYPE, IMAGES_FEATURE),
            ("extra_info", EXTRA_INFO_TYPE, EXTRA_INFO_FEATURE),
        ]
    return [(name, t, t, feature) for name, t, feature in named]


class VerlWriter(FormatWriter):
    name = "verl"
    tasks = frozenset({"sft", "grpo"})
    extension = ".verl.parquet"
    description = "verl: RL Parquet (data_source, prompt, images, reward_model, extra_info); SFT: messages"

    def __init__(self, out_dir: Path, stem: str, task: str, split: str = "train") -> None:
        super().__init__(out_dir, stem, task, split)
        self.sink = ParquetSink(self.tmp, _fields(task))

    def convert(self, sample: Sample) -> dict[str, Any]:
        extra_info = {
            "split": self.split,
            "index": self.count,
            "frame_key": sample.key,
            "dataset": sample.dataset,
            "source_split": sample.split,
            "scenario_id": sample.scenario_id,
            "frame_index": sample.frame_index,
            "category": sample.category,
        }
        if self.task != "grpo":
            return {"messages": sample.messages, "images": sample.images, "extra_info": extra_info}
        assert sample.reference is not None
        return {
            "data_source": data_source(sample.dataset),
            "ability": ABILITY,
            "prompt": sample.messages,
            "images": sample.images,
            "reward_model": {"style": "rule", "ground_truth": sample.reference.ground_truth_json()},
            "extra_info": extra_info,
        }

    def check(self, key: str, record: dict[str, Any]) -> None:
        messages = record["prompt" if self.task == "grpo" else "messages"]
        check_string_record(key, messages, record["images"], ends_with=self.ends_with)
        if self.task == "grpo":
            truth = json.loads(record["reward_model"]["ground_truth"])
            if set(truth) != {"trajectories", "scores", "init_speed"}:
                raise ExportError(key, f"ground_truth keys {sorted(truth)}")

    def _append(self, record: dict[str, Any]) -> None:
        self.sink.append({**record, "images": image_structs(self.out_dir, record["images"])})

    def _finish(self) -> None:
        self.sink.close()

    @classmethod
    def write_recipe(cls, out_dir: Path, exports: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
        return verl_recipe(out_dir, exports)

    @classmethod
    def extra_files(cls, out_dir: Path, task: str, written: Sequence[FormatWriter]) -> dict[str, str]:
        """GRPO: the reward module, once per export (it names no file)."""
        return write_reward_module(out_dir, task, REWARD_FILE, REWARD_SOURCE)


RECIPE = "verl_train.sh"


def hydra_list(paths: Sequence[str]) -> str:
    return paths[0] if len(paths) == 1 else "[" + ",".join(paths) + "]"


def verl_recipe(out_dir: Path, exports: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``verl_train.sh sft|grpo``: verl's sft_trainer into runs/verl-sft (with a Hugging Face copy of
    the model), main_ppo's GRPO from the newest such copy; ``data.*`` one setting a line."""
    inp = exports_of(out_dir, exports)
    limits = inp.limits()
    sft_dir, grpo_dir = inp.run_dir("verl", "sft"), inp.run_dir("verl", "grpo")
    stages: dict[str, str] = {}
    if inp.sft_files():
        stages["sft"] = command_lines(
            "torchrun --standalone --nnodes=1 --nproc_per_node=${NPROC:-8} -m verl.trainer.sft_trainer",
            option("data.train_files=", hydra_list([inp.path(f) for f in inp.sft_files()])),
            "data.messages_key=messages",
            option("data.max_length=", limits.sample_limit),
            "data.truncation=error",
            option("data.max_token_len_per_gpu=", 2 * limits.sample_limit),
            "data.train_batch_size=32",
            "data.micro_batch_size_per_gpu=2",
            option("model.path=", inp.base_model()),
            "optim.lr=1e-5 optim.lr_scheduler_type=cosine trainer.total_epochs=2",
            "trainer.n_gpus_per_node=${NPROC:-8} trainer.logger='[console]'",
            option("trainer.default_local_dir=", sft_dir),
            "checkpoint.save_contents='[model,optimizer,extra,hf_model]'",  # the huggingface/ copy GRPO loads
        )
    if inp.grpo_files("train"):
        heldout = inp.grpo_files("heldout") or inp.grpo_files("train")
        stages["grpo"] = latest(f"{sft_dir}/global_step_*/huggingface", "verl SFT model", "sft")
        stages["grpo"] += command_lines(
            "python -m verl.trainer.main_ppo algorithm.adv_estimator=grpo",
            option("data.train_files=", hydra_list([inp.path(f) for f in inp.grpo_files("train")])),
            option("data.val_files=", hydra_list([inp.path(f) for f in heldout])),
            "data.prompt_key=prompt",
            "data.image_key=images",
            option("data.max_prompt_length=", limits.prompt_limit),
            "data.max_response_length=256",
            "data.filter_overlong_prompts=True",
            "data.train_batch_size=64",
            option("reward.custom_reward_function.path=", inp.path(REWARD_FILE)),
            "reward.custom_reward_function.name=compute_score",
            'actor_rollout_ref.model.path="$MODEL" actor_rollout_ref.rollout.name=vllm',
            "actor_rollout_ref.rollout.n=8 actor_rollout_ref.rollout.temperature=0.9",
            "actor_rollout_ref.actor.optim.lr=1e-6 actor_rollout_ref.actor.ppo_mini_batch_size=16",
            "actor_rollout_ref.actor.use_dynamic_bsz=True",
            "actor_rollout_ref.actor.use_kl_loss=True actor_rollout_ref.actor.kl_loss_coef=0.04",
            "trainer.n_gpus_per_node=${NPROC:-8} trainer.logger='[console]'",
            option("trainer.default_local_dir=", grpo_dir),
        )
    text = shell_recipe(TRAINERS["verl"], inp, RECIPE, stages)
    return write_recipe(
        out_dir,
        RECIPE,
        text,
        sample_limit=limits.sample_limit,
        prompt_limit=limits.prompt_limit,
        sft_output=str(sft_dir),
        grpo_model=f"{sft_dir}/global_step_*/huggingface (the newest)",
    )
