"""The format interface: a registered writer brings its own extra files; the exporter names no format.

A small third-party writer is put into the registry and exported with through the real exporter;
its extra file must be written after its record files and listed in the summary and ``export.json``.
The layering test reads the exporter's source (string constants and names, docstrings left out)
and fails where a format's name appears: everything format-specific lives in ``formats/<name>.py``.
"""

from __future__ import annotations

import ast
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import pytest
from export_fixtures import wod_dataset

import poutine_label.export as export_pkg
from poutine_label.errors import ConfigError
from poutine_label.export import exporter
from poutine_label.export.formats import WRITERS, writer_class
from poutine_label.export.formats.base import (
    FormatWriter,
    JsonLinesWriter,
    check_string_record,
    write_text_file,
)
from poutine_label.export.samples import Sample
from poutine_label.export.source import DatasetSpec

INDEX = "toy_index.txt"


class ToyWriter(JsonLinesWriter):
    """JSONL records plus an index file that names every record file of the export."""

    name = "toy"
    tasks = frozenset({"sft", "grpo"})
    extension = ".toy.jsonl"
    missing_tasks: ClassVar[Mapping[str, str]] = {"dpo": "the toy trainer has no DPO"}

    def convert(self, sample: Sample) -> dict[str, Any]:
        return {"messages": sample.messages, "images": sample.images, "frame_key": sample.key}

    def check(self, key: str, record: dict[str, Any]) -> None:
        check_string_record(key, record["messages"], record["images"], ends_with=self.ends_with)

    @classmethod
    def extra_files(cls, out_dir: Path, task: str, written: Sequence[FormatWriter]) -> dict[str, str]:
        # every record file must already be in place when this runs
        assert all(w.path.is_file() for w in written)
        lines = [f"{task} {w.split} {w.path.name} {w.count}" for w in written]
        write_text_file(out_dir / INDEX, "\n".join(lines) + "\n")
        return {"index": INDEX}


class ClashingWriter(ToyWriter):
    name = "clash"

    @classmethod
    def extra_files(cls, out_dir: Path, task: str, written: Sequence[FormatWriter]) -> dict[str, str]:
        write_text_file(out_dir / "other.txt", "x\n")
        return {"train": "other.txt"}


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.setitem(WRITERS, ToyWriter.name, ToyWriter)
    monkeypatch.setitem(WRITERS, ClashingWriter.name, ClashingWriter)


@pytest.fixture(scope="module")
def spec(tmp_path_factory) -> DatasetSpec:
    return DatasetSpec("wod-e2e", wod_dataset(tmp_path_factory).root)


def _manifest(out: Path, entry: str) -> dict[str, Any]:
    return json.loads((out / exporter.MANIFEST).read_text(encoding="utf-8"))["exports"][entry]


def test_a_registered_writer_adds_its_extra_file_to_an_sft_export(toy, spec, tmp_path):
    summary = exporter.export_sft(tmp_path, spec, None, format="toy", name="mix", fraction=0.5)
    assert summary["files"] == ["mix.toy.jsonl", INDEX]
    assert _manifest(tmp_path, "mix.toy")["files"] == ["mix.toy.jsonl", INDEX]
    assert (tmp_path / INDEX).read_text() == f"sft train mix.toy.jsonl {summary['samples']}\n"
    assert len((tmp_path / "mix.toy.jsonl").read_text().splitlines()) == summary["samples"] > 0


def test_a_registered_writer_adds_its_extra_file_to_a_grpo_export_once(toy, spec, tmp_path):
    summary = exporter.export_grpo(tmp_path, spec, format="toy", held_out=2)
    files = {"train": "grpo-train.toy.jsonl", "heldout": "grpo-heldout.toy.jsonl", "index": INDEX}
    assert summary["files"] == files and _manifest(tmp_path, "grpo.toy")["files"] == files
    assert (tmp_path / INDEX).read_text().splitlines() == [
        f"grpo train grpo-train.toy.jsonl {summary['samples']['train']}",
        f"grpo heldout grpo-heldout.toy.jsonl {summary['samples']['heldout']}",
    ]


def test_an_extra_file_role_may_not_hide_a_record_file(toy, spec, tmp_path):
    with pytest.raises(TypeError, match=r"ClashingWriter.extra_files returned the roles \['train'\]"):
        exporter.export_grpo(tmp_path, spec, format="clash")


def test_a_writer_says_why_it_lacks_a_task(toy):
    with pytest.raises(ConfigError) as err:
        writer_class("toy", "dpo")
    assert err.value.hint is not None and err.value.hint.startswith("the toy trainer has no DPO; formats for")
    with pytest.raises(ConfigError) as err:
        writer_class("llamafactory", "grpo")
    assert err.value.hint is not None and "LLaMA-Factory has no GRPO trainer" in err.value.hint


# --- layering: the exporter names no format


FORMAT_NAMES = {*WRITERS, "parquet", "llama"}  # llama: LLaMA-Factory
EXPORT_DIR = Path(export_pkg.__file__).parent


def _docstrings(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def _words_in_code(path: Path) -> dict[str, set[str]]:
    """Each lower-case word of the module's string constants and names -> the texts it is in."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skip = _docstrings(tree)
    texts: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip:
            texts.append(node.value)
        elif isinstance(node, ast.Name):
            texts.append(node.id)
        elif isinstance(node, ast.Attribute):
            texts.append(node.attr)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            texts.append(node.name)
        elif isinstance(node, (ast.arg, ast.keyword)):
            texts.append(node.arg or "")
        elif isinstance(node, ast.alias):
            texts += [node.name, node.asname or ""]
        elif isinstance(node, ast.ImportFrom):
            texts.append(node.module or "")
    words: dict[str, set[str]] = {}
    for text in texts:
        for word in re.findall(r"[a-z0-9]+", text.lower()):
            words.setdefault(word, set()).add(text)
    return words


def _format_names_in(path: Path) -> dict[str, set[str]]:
    words = _words_in_code(path)
    return {w: texts for w, texts in words.items() if w in FORMAT_NAMES}


def test_the_scan_finds_format_names_where_they_belong():
    # the scanner sees names, imports and strings: a format's own module is full of its name
    assert set(_format_names_in(EXPORT_DIR / "formats" / "swift.py")) >= {"swift"}
    assert set(_format_names_in(EXPORT_DIR / "formats" / "__init__.py")) >= {"swift", "verl", "trl"}
    assert "parquet" in _format_names_in(EXPORT_DIR / "formats" / "verl.py")


def test_the_export_package_outside_formats_names_no_format():
    modules = sorted(p for p in EXPORT_DIR.rglob("*.py") if "formats" not in p.relative_to(EXPORT_DIR).parts)
    assert EXPORT_DIR / "exporter.py" in modules
    found = {str(p.relative_to(EXPORT_DIR)): hits for p in modules if (hits := _format_names_in(p))}
    assert not found
