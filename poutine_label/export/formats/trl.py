"""TRL: Parquet with typed content blocks and embedded images (``SFTTrainer`` and ``GRPOTrainer``).

SFT rows are ``messages`` (TRL's conversational language-modelling form; for vision-language
models TRL trains on the whole sequence) + ``images``. GRPO rows are a conversational ``prompt``
(system + user) + ``images`` + the reward inputs; TRL passes every column but ``prompt`` to each
reward function as a keyword list, which is what :func:`poutine_label.rewards.rfs_reward` takes.
Content is typed blocks so that each image sits after its camera label (given a string, TRL
would put every image before the first text and leave the literal ``<image>`` tags in place).

After writing, the file is read back and every block is checked again for exact keys. The recipe
is ``trl_train.py`` (``sft`` then ``grpo``, GRPO starting from the model SFT saved).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

from poutine_label.export.formats.base import FormatWriter, check_typed_record, typed_messages
from poutine_label.export.formats.parquet import (
    FLOAT64,
    IMAGES_FEATURE,
    IMAGES_TYPE,
    INT64,
    STRING,
    TYPED_MESSAGES_FEATURE,
    XY_SET_FEATURE,
    XY_SET_TYPE,
    ParquetSink,
    encode_blocks,
    hf_list,
    image_structs,
    read_rows,
    typed_messages_type,
)
from poutine_label.export.formats.recipes import TRAINERS, exports_of, header, py_literal, write_recipe
from poutine_label.export.formats.swift import grpo_columns
from poutine_label.export.samples import ExportError, Sample


def _fields(task: str) -> list[tuple[str, pa.DataType, pa.DataType, dict[str, Any]]]:
    conv = "prompt" if task == "grpo" else "messages"
    fields = [
        (conv, typed_messages_type(False), typed_messages_type(True), TYPED_MESSAGES_FEATURE),
        ("images", IMAGES_TYPE, IMAGES_TYPE, IMAGES_FEATURE),
        ("frame_key", pa.string(), pa.string(), STRING),
    ]
    if task == "grpo":
        fields += [
            ("solution", pa.string(), pa.string(), STRING),
            ("rfs_trajectories", XY_SET_TYPE, XY_SET_TYPE, XY_SET_FEATURE),
            ("rfs_scores", pa.list_(pa.float64()), pa.list_(pa.float64()), hf_list(FLOAT64)),
            ("rfs_init_speed", pa.float64(), pa.float64(), FLOAT64),
            ("scenario_id", pa.string(), pa.string(), STRING),
            ("frame_index", pa.int64(), pa.int64(), INT64),
            ("category", pa.string(), pa.string(), STRING),
        ]
    return fields


class TrlWriter(FormatWriter):
    name = "trl"
    tasks = frozenset({"sft", "grpo"})
    extension = ".trl.parquet"
    description = "TRL: Parquet, typed content blocks, images embedded (load_dataset('parquet'))"

    def __init__(self, out_dir: Path, stem: str, task: str, split: str = "train") -> None:
        super().__init__(out_dir, stem, task, split)
        self.conv = "prompt" if task == "grpo" else "messages"
        self.sink = ParquetSink(self.tmp, _fields(task))

    def convert(self, sample: Sample) -> dict[str, Any]:
        record: dict[str, Any] = {
            self.conv: typed_messages(sample.messages),
            "images": sample.images,
            "frame_key": sample.key,
        }
        if self.task == "grpo":
            record |= grpo_columns(sample)
        return record

    def check(self, key: str, record: dict[str, Any]) -> None:
        check_typed_record(key, record[self.conv], record["images"], ends_with=self.ends_with)

    def _append(self, record: dict[str, Any]) -> None:
        row = dict(record)
        row[self.conv] = encode_blocks(record[self.conv])
        row["images"] = image_structs(self.out_dir, record["images"])
        self.sink.append(row)

    def _finish(self) -> None:
        self.sink.close()

    @classmethod
    def write_recipe(cls, out_dir: Path, exports: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
        return trl_recipe(out_dir, exports)

    def verify(self, path: Path) -> None:
        """Read the file back: every block is exactly as written, every row has its image bytes."""
        for row in read_rows(path, [self.conv, "images", "frame_key"]):
            messages = [
                {"role": m["role"], "content": [json.loads(b) for b in m["content"]]} for m in row[self.conv]
            ]
            check_typed_record(row["frame_key"], messages, row["images"], ends_with=self.ends_with)
            if any(not img["bytes"] for img in row["images"]):
                raise ExportError(row["frame_key"], "an image was written without its bytes")


TRL_RECIPE = "trl_train.py"
TRL_SCRIPT = '''
import json
import sys

from datasets import load_dataset
from trl import GRPOConfig, GRPOTrainer, SFTConfig, SFTTrainer

from poutine_label.rewards import format_reward, rfs_reward

SFT_DATA = {sft_data}
GRPO_TRAIN = {grpo_train}
GRPO_EVAL = {grpo_eval}
# SFT writes its final model to SFT["output_dir"]; GRPO starts from it.
SFT = {sft}
GRPO = {grpo}


def settings(stage, overrides):
    """The stage's settings with KEY=VALUE overrides (VALUE read as JSON where it parses)."""
    out = dict(stage)
    for arg in overrides:
        key, sep, value = arg.partition("=")
        if not sep:
            raise SystemExit(f"override {{arg!r}} is not KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def report(stage, trainer, result, rows, output_dir):
    print(json.dumps({{"stage": stage, "steps": trainer.state.global_step, "loss": result.training_loss,
                      "dataset_rows": rows, "output_dir": output_dir}}))


def sft(overrides):
    args = settings(SFT, overrides)
    model = args.pop("model")
    data = load_dataset("parquet", data_files=SFT_DATA, split="train")
    trainer = SFTTrainer(model=model, train_dataset=data, args=SFTConfig(**args))
    result = trainer.train()
    trainer.save_model(args["output_dir"])  # the model and processor GRPO loads
    report("sft", trainer, result, len(data), args["output_dir"])


def grpo(overrides):
    args = settings(GRPO, overrides)
    model = args.pop("model")
    files = {{"train": GRPO_TRAIN, **({{"test": GRPO_EVAL}} if GRPO_EVAL else {{}})}}
    data = load_dataset("parquet", data_files=files)
    trainer = GRPOTrainer(model=model, reward_funcs=[rfs_reward, format_reward], train_dataset=data["train"],
                          eval_dataset=data.get("test"), args=GRPOConfig(**args))
    result = trainer.train()
    trainer.save_model(args["output_dir"])
    report("grpo", trainer, result, len(data["train"]), args["output_dir"])


if __name__ == "__main__":
    stages = {{"sft": sft, "grpo": grpo}}
    if len(sys.argv) < 2 or sys.argv[1] not in stages:
        raise SystemExit(f"usage: python {{sys.argv[0]}} sft|grpo [KEY=VALUE ...]")
    stages[sys.argv[1]](sys.argv[2:])
'''


def trl_recipe(out_dir: Path, exports: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``trl_train.py``: SFTTrainer, then GRPOTrainer on the SFT stage's saved model."""
    inp = exports_of(out_dir, exports)
    limits = inp.limits()
    sft_dir, grpo_dir = inp.run_dir("trl", "sft"), inp.run_dir("trl", "grpo")
    sft = {
        "model": inp.base_model(),
        "output_dir": str(sft_dir),
        "max_length": limits.sample_limit,  # the default 1024 truncates
        "learning_rate": 1e-5,
        "num_train_epochs": 2.0,
        "bf16": True,
    }
    grpo = {
        "model": str(sft_dir),
        "output_dir": str(grpo_dir),
        "num_generations": 8,
        "beta": 0.04,
        "temperature": 0.9,
        "max_completion_length": 256,  # TRL 1.20's GRPO does not truncate prompts (no max_prompt_length)
        "learning_rate": 1e-6,
        "bf16": True,
    }
    recipe = inp.path(TRL_RECIPE)
    text = header(TRAINERS["trl"], f"python {recipe} sft, then python {recipe} grpo", limits)
    text += TRL_SCRIPT.format(
        sft_data=py_literal([inp.path(f) for f in inp.sft_files()]),
        grpo_train=py_literal([inp.path(f) for f in inp.grpo_files("train")]),
        grpo_eval=py_literal([inp.path(f) for f in inp.grpo_files("heldout")]),
        sft=py_literal(sft),
        grpo=py_literal(grpo),
    )
    return write_recipe(
        out_dir,
        TRL_RECIPE,
        text,
        sample_limit=limits.sample_limit,
        sft_output=str(sft_dir),
        grpo_model=str(sft_dir),
    )
