"""LLaMA-Factory: a sharegpt JSON file (OpenAI-style ``messages``) and its ``dataset_info.json`` entry.

The entry is the shape the Poutine co-author registered (rdesc/LLaMA-Factory): ``formatting:
sharegpt``, ``columns`` messages/images, ``tags`` role/content/user/assistant and a ``system_tag``,
without which LLaMA-Factory would not accept the leading system turn and Qwen's template would put
"You are a helpful assistant." in its place. Image paths are relative to the export folder, which
is the ``dataset_dir`` (LLaMA-Factory joins them with ``media_dir``, default ``dataset_dir``).

LLaMA-Factory *drops* a row whose turns are out of order with only a warning, and raises on an
image count mismatch mid-training, so both are checked here. It has no GRPO trainer.

The entry is written by :meth:`LlamaFactoryWriter.extra_files` once the JSON file is in place, and
listed in the summary's ``files``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

from poutine_label.export.formats.base import FormatWriter, check_string_record, write_text_file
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
    def extra_files(cls, out_dir: Path, task: str, written: Sequence[FormatWriter]) -> dict[str, str]:
        """Each written file's entry in ``dataset_info.json``, named by its stem (``--name``)."""
        for writer in written:
            register(out_dir, writer.stem, writer.path.name)
        return {"dataset_info": DATASET_INFO}
