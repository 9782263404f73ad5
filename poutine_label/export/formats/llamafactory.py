"""LLaMA-Factory: a sharegpt JSON file (OpenAI-style ``messages``) and its ``dataset_info.json`` entry.

The entry is the shape the Poutine co-author registered (rdesc/LLaMA-Factory): ``formatting:
sharegpt``, ``columns`` messages/images, ``tags`` role/content/user/assistant and a ``system_tag``,
without which LLaMA-Factory would not accept the leading system turn and Qwen's template would put
"You are a helpful assistant." in its place. Image paths are relative to the export folder, which
is the ``dataset_dir`` (LLaMA-Factory joins them with ``media_dir``, default ``dataset_dir``).

LLaMA-Factory *drops* a row whose turns are out of order with only a warning, and raises on an
image count mismatch mid-training, so both are checked here. It has no GRPO trainer.

The entry is written by :meth:`LlamaFactoryWriter.extra_files` once the JSON file is in place, and
listed in the summary's ``files``; the recipe is ``llamafactory_sft.yaml`` (JSON values are YAML).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

from poutine_label.export.formats.base import FormatWriter, check_string_record, write_text_file
from poutine_label.export.formats.recipes import TRAINERS, exports_of, header, write_recipe
from poutine_label.export.samples import ExportError, Sample

DATASET_INFO = "dataset_info.json"
TAGS = {
    "role_tag": "role",
    "content_tag": "content",
    "user_tag": "user",
    "assistant_tag": "assistant",
    "system_tag": "system",
}


def dataset_info_entry(file_name: str) -> dict[str, Any]:
    return {
        "file_name": file_name,
        "formatting": "sharegpt",
        "columns": {"messages": "messages", "images": "images"},
        "tags": dict(TAGS),
    }


def register(out_dir: Path, name: str, file_name: str) -> Path:
    """Add (or replace) ``name`` in the export folder's ``dataset_info.json``, keeping other entries."""
    path = Path(out_dir) / DATASET_INFO
    info: dict[str, Any] = {}
    if path.is_file():
        info = json.loads(path.read_text(encoding="utf-8"))
    info[name] = dataset_info_entry(file_name)
    return write_text_file(path, json.dumps(info, indent=2, ensure_ascii=False) + "\n")


class LlamaFactoryWriter(FormatWriter):
    name = "llamafactory"
    tasks = frozenset({"sft"})
    extension = ".json"
    description = "LLaMA-Factory: sharegpt JSON + dataset_info.json entry (dataset_dir = the export folder)"
    missing_tasks: ClassVar[Mapping[str, str]] = {"grpo": "LLaMA-Factory has no GRPO trainer"}

    def __init__(self, out_dir: Path, stem: str, task: str, split: str = "train") -> None:
        super().__init__(out_dir, stem, task, split)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._fh = self.tmp.open("w", encoding="utf-8")
        self._fh.write("[")

    def convert(self, sample: Sample) -> dict[str, Any]:
        return {"messages": sample.messages, "images": sample.images, "frame_key": sample.key}

    def check(self, key: str, record: dict[str, Any]) -> None:
        check_string_record(key, record["messages"], record["images"], ends_with="assistant")
        body = record["messages"][1:] if record["messages"][0]["role"] == "system" else record["messages"]
        if len(body) % 2:
            raise ExportError(key, "LLaMA-Factory needs an even number of turns after the system prompt")

    def _append(self, record: dict[str, Any]) -> None:
        self._fh.write(("\n" if self.count == 0 else ",\n") + json.dumps(record, ensure_ascii=False))

    def _finish(self) -> None:
        if not self._fh.closed:
            self._fh.write("\n]\n")
            self._fh.close()

    @classmethod
    def write_recipe(cls, out_dir: Path, exports: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
        return llamafactory_recipe(out_dir, exports)

    @classmethod
    def extra_files(cls, out_dir: Path, task: str, written: Sequence[FormatWriter]) -> dict[str, str]:
        """Each written file's entry in ``dataset_info.json``, named by its stem (``--name``)."""
        for writer in written:
            register(out_dir, writer.stem, writer.path.name)
        return {"dataset_info": DATASET_INFO}


RECIPE = "llamafactory_sft.yaml"


def yaml_value(value: Any) -> str:
    """JSON for YAML, but floats always with a dot (YAML 1.1 reads ``1e-05`` as a string)."""
    return f"{value:.6e}" if isinstance(value, float) else json.dumps(value)


def llamafactory_recipe(out_dir: Path, exports: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``llamafactory_sft.yaml``: full SFT of every SFT export in the folder's dataset_info.json."""
    inp = exports_of(out_dir, exports)
    limits = inp.limits()
    run_dir = inp.run_dir("llamafactory", "sft")
    settings: dict[str, Any] = {
        "model_name_or_path": inp.base_model(),
        "stage": "sft",
        "do_train": True,
        "finetuning_type": "full",  # the default is lora
        "template": "qwen2_vl",  # Qwen2-VL and Qwen2.5-VL
        "dataset_dir": str(inp.export_dir),  # holds dataset_info.json; image paths are relative to it
        "dataset": ",".join(inp.sft_names()),
        "image_max_pixels": 262144,  # 512 x 512
        "cutoff_len": limits.sample_limit,  # the default 2048 silently truncates
        "learning_rate": 1.0e-5,
        "lr_scheduler_type": "cosine",
        "num_train_epochs": 2.0,
        "bf16": True,
        "output_dir": str(run_dir),  # the final model, for a later stage
    }
    usage = f"llamafactory-cli train {inp.path(RECIPE)} [KEY=VALUE ...]"
    text = header(TRAINERS["llamafactory"], usage, limits)
    text += "".join(f"{key}: {yaml_value(value)}\n" for key, value in settings.items())
    return write_recipe(out_dir, RECIPE, text, sample_limit=limits.sample_limit, sft_output=str(run_dir))
