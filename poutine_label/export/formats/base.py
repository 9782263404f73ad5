"""What every format writer shares: atomic files, typed content blocks, record checks.

A writer converts each :class:`~poutine_label.export.samples.Sample` into its trainer's record,
checks the record, and appends it to a temporary file that is renamed into place on success; a
record that fails a check (or any other exception) aborts the export and nothing half-written is
left behind (:mod:`~poutine_label.export.tmpfiles` names the temporaries).

Files a trainer needs beside the records (a reward module to point it at, a dataset registry that
names the record files) come from the writer class too: :meth:`FormatWriter.extra_files` runs once
per export, after every record file is in place, and returns what it wrote by role for the
summary, and :meth:`FormatWriter.write_recipe` writes the trainer's recipe once the export is in the
manifest. The exporter only calls the interface; it knows no format by name.
"""

from __future__ import annotations

import json
import os
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, TextIO

from poutine_label.export.samples import ExportError, Sample, check_roles
from poutine_label.export.sft import IMAGE_TAG
from poutine_label.export.tmpfiles import naming, temporary_for, write_atomic

Block = dict[str, str]


def typed_blocks(text: str) -> list[Block]:
    """String content with ``<image>`` tags as TRL's typed blocks, exactly ``{"type": "image"}`` and
    ``{"type": "text", "text": ...}`` (no other key, no null: the Qwen2-VL template renders any block
    that has an ``image`` key as an image, so an Arrow-unified ``"image": None`` would eat its text)."""
    blocks: list[Block] = []
    for i, chunk in enumerate(text.split(IMAGE_TAG)):
        if i:
            blocks.append({"type": "image"})
        if chunk:
            blocks.append({"type": "text", "text": chunk})
    return blocks


def typed_messages(messages: Sequence[Mapping[str, str]]) -> list[dict[str, Any]]:
    return [{"role": m["role"], "content": typed_blocks(m["content"])} for m in messages]


def check_string_record(
    key: str, messages: Sequence[Mapping[str, Any]], images: Sequence[Any], *, ends_with: str
) -> None:
    """String content with ``<image>`` tags (ms-swift, LLaMA-Factory, verl): tags equal images, roles alternate."""
    if any(not isinstance(m.get("content"), str) or not m["content"].strip() for m in messages):
        raise ExportError(key, "every message needs non-empty string content")
    tags = sum(m["content"].count(IMAGE_TAG) for m in messages)
    if tags != len(images):
        raise ExportError(key, f"{tags} {IMAGE_TAG} tags for {len(images)} images")
    check_roles(key, [m.get("role", "") for m in messages], ends_with=ends_with)


def check_typed_record(
    key: str, messages: Sequence[Mapping[str, Any]], images: Sequence[Any], *, ends_with: str
) -> None:
    """TRL's typed blocks: exact keys, no nulls, one image block per image."""
    count = 0
    for m in messages:
        if set(m) != {"role", "content"} or not isinstance(m["content"], list) or not m["content"]:
            raise ExportError(key, f"a TRL message is {{role, content: [blocks]}}, got keys {sorted(m)}")
        for block in m["content"]:
            if block == {"type": "image"}:
                count += 1
            elif not (
                set(block) == {"type", "text"}
                and block["type"] == "text"
                and isinstance(block["text"], str)
                and block["text"]
            ):
                raise ExportError(
                    key, f"content block {block!r} is neither {{type: image}} nor {{type: text, text}}"
                )
    if count != len(images):
        raise ExportError(key, f"{count} image blocks for {len(images)} images")
    check_roles(key, [m["role"] for m in messages], ends_with=ends_with)


class FormatWriter(ABC):
    """One output file of one trainer format."""

    name: ClassVar[str]
    tasks: ClassVar[frozenset[str]]
    extension: ClassVar[str]
    description: ClassVar[str] = ""
    # why a task is not in ``tasks``, for the error that refuses it (task -> reason)
    missing_tasks: ClassVar[Mapping[str, str]] = {}

    def __init__(self, out_dir: Path, stem: str, task: str, split: str = "train") -> None:
        if task not in self.tasks:
            raise ValueError(f"{self.name} does not take {task} samples")
        self.out_dir = Path(out_dir)
        self.stem = stem
        self.task = task
        self.split = split  # the export's own split: "train", or "heldout" for GRPO
        self.path = self.out_dir / f"{stem}{self.extension}"
        self.tmp = temporary_for(self.path)
        self.count = 0

    @property
    def ends_with(self) -> str:
        return "user" if self.task == "grpo" else "assistant"

    @abstractmethod
    def convert(self, sample: Sample) -> dict[str, Any]:
        """The trainer's record of a sample."""

    @abstractmethod
    def check(self, key: str, record: dict[str, Any]) -> None:
        """Raise :class:`ExportError` when the record would break (or be dropped by) the trainer."""

    @abstractmethod
    def _append(self, record: dict[str, Any]) -> None: ...

    @abstractmethod
    def _finish(self) -> None:
        """Flush and close the temporary file."""

    def add(self, sample: Sample) -> None:
        record = self.convert(sample)
        self.check(sample.key, record)
        with naming(self.path):
            self._append(record)
        self.count += 1

    def finish(self) -> None:
        """Close and read back the temporary file; on failure it is removed."""
        try:
            with naming(self.path):
                self._finish()
            self.verify(self.tmp)
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            raise

    def commit(self) -> Path:
        """Move the finished file into place (or remove it, if that fails)."""
        try:
            os.replace(self.tmp, self.path)
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            raise
        return self.path

    def close(self) -> Path:
        self.finish()
        return self.commit()

    def verify(self, path: Path) -> None:  # noqa: B027 - optional read-back check
        """Re-read the written file where the storage itself can change records (Parquet)."""

    @classmethod
    def extra_files(cls, out_dir: Path, task: str, written: Sequence[FormatWriter]) -> dict[str, str]:
        """Write the files the trainer needs beside the records; return ``{role: file name}``.

        Called once per export of ``task`` into ``out_dir``, after the record files of
        ``written`` (this export's writers, committed) are in place, so a file can name them. Names
        are relative to ``out_dir``; the summary lists them under their role (``reward`` for a
        reward module), so a role must not be a split name. Nothing by default.
        """
        return {}

    @classmethod
    def write_recipe(cls, out_dir: Path, exports: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
        """Write the trainer's recipe beside the data; the summary's ``recipe`` entry, or None.

        Called after every export, with the summaries of all exports of this format in ``out_dir``
        (the manifest's, this one included), so one recipe covers an SFT and a GRPO export
        (:mod:`~poutine_label.export.formats.recipes`). No recipe by default.
        """
        return None

    def abort(self) -> None:
        """Drop the temporary file (the error that caused the abort is the one worth reporting)."""
        try:
            self._finish()
        except Exception:  # closing a file that is about to be deleted
            pass
        finally:
            self.tmp.unlink(missing_ok=True)


def write_text_file(path: Path, text: str) -> Path:
    """Write ``text`` through a temporary file renamed into place (no half-written file is left)."""
    return write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_reward_module(out_dir: Path, task: str, file_name: str, source: str) -> dict[str, str]:
    """A GRPO export's reward module, for :meth:`FormatWriter.extra_files`: writes ``source`` as
    ``out_dir/file_name`` and returns ``{"reward": file_name}``; another task gets nothing."""
    if task != "grpo":
        return {}
    write_text_file(Path(out_dir) / file_name, source)
    return {"reward": file_name}


class JsonLinesWriter(FormatWriter):
    """One JSON object per line."""

    def __init__(self, out_dir: Path, stem: str, task: str, split: str = "train") -> None:
        super().__init__(out_dir, stem, task, split)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._fh: TextIO | None = self.tmp.open("w", encoding="utf-8")

    def _append(self, record: dict[str, Any]) -> None:
        assert self._fh is not None
        self._fh.write(json.dumps(record, ensure_ascii=False) + "\n")

    def _finish(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
