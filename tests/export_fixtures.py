"""Datasets and captioned stores for the export and score tests, built once per session.

* a WOD-E2E release with 3 training sequences, 5 validation sequences with one rated frame each
  (five scenario categories) and a test sequence;
* a caption store over it, written by the real pipeline with the scripted engine: every other
  frame (``--shard 0/2``) of the training and validation splits, so that some frames have no
  caption; a second store with a second run (another sampling seed) that captions the same frames
  again, for the one-caption-per-frame rule;
* a CoVLA release (no store: its samples are trajectory-only).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest
from poutine_label_wod_e2e.synthetic import SequenceSpec, WodE2ETruth, write_wod_e2e_dataset
from typer.testing import CliRunner

from poutine_label.cli.main import app

SEQUENCES = (
    SequenceSpec("training", "straight", 0, 30),
    SequenceSpec("training", "left_turn", 0, 40),
    SequenceSpec("training", "decelerate", 0, 30),
    SequenceSpec("val", "decelerate", 0, 30, rated=(20,), cluster="Interections"),
    SequenceSpec("val", "right_turn", 3, 33, rated=(27,), cluster="Cut_ins"),
    SequenceSpec("val", "accelerate", 0, 30, rated=(20,), cluster="Pedestrian"),
    SequenceSpec("val", "left_turn", 0, 30, rated=(10,), cluster="Construction"),
    SequenceSpec("val", "straight", 0, 30, rated=(30,), cluster="Others"),
    SequenceSpec("test", "accelerate", 8, 29),
)
VISION_BLOCK = "<|vision_start|><|image_pad|><|vision_end|>"
DEFAULT_SYSTEM = "You are a helpful assistant."

_CACHE: dict[str, Any] = {}


def _cache_dir(factory: pytest.TempPathFactory) -> Path:
    if "cache" not in _CACHE:
        _CACHE["cache"] = factory.mktemp("export-reader-cache")
        os.environ["POUTINE_LABEL_CACHE"] = str(_CACHE["cache"])
    return _CACHE["cache"]


def wod_dataset(factory: pytest.TempPathFactory) -> WodE2ETruth:
    _cache_dir(factory)
    if "wod" not in _CACHE:
        _CACHE["wod"] = write_wod_e2e_dataset(factory.mktemp("export-wod") / "download", sequences=SEQUENCES)
    return _CACHE["wod"]


def _run(root: Path, store: Path, *extra: str) -> dict[str, Any]:
    return run_scripted(root, store, "--shard", "0/2", *extra)


def run_scripted(root: Path, store: Path, *extra: str) -> dict[str, Any]:
    """``poutine-label run`` on a WOD-E2E root with the scripted engine; returns the report."""
    from poutine_label.testing.distributions import FAKE_ENGINE_SOURCE, install_distribution, uninstall

    site = store.parent / f"site-{store.name}"
    install_distribution(
        site,
        "poutine-label-exporttests",
        {"poutine_label.engines": {"scripted": "scripted_export_engine:ScriptedEngine"}},
        {"scripted_export_engine": FAKE_ENGINE_SOURCE},
    )
    try:
        args = ["run", "-d", "wod-e2e", "--root", str(root), "--store", str(store), "-e", "scripted"]
        args += ["-m", "scripted-model", "--workers", "0", "--format", "json", *extra]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        return json.loads(result.stdout)
    finally:
        uninstall(site)


def wod_store(factory: pytest.TempPathFactory) -> Path:
    """Captions of every other training and validation frame."""
    if "store" not in _CACHE:
        truth = wod_dataset(factory)
        store = factory.mktemp("export-store") / "store"
        report = _run(truth.root, store)
        assert report["captions"] > 0
        _CACHE["store"] = store
    return _CACHE["store"]


def wod_store_twice(factory: pytest.TempPathFactory) -> Path:
    """The same frames captioned by two runs with different sampling seeds (two ids per frame)."""
    if "store2" not in _CACHE:
        truth = wod_dataset(factory)
        store = factory.mktemp("export-store-twice") / "store"
        _run(truth.root, store, "--split", "training")
        _run(truth.root, store, "--split", "training", "--seed", "7")
        _CACHE["store2"] = store
    return _CACHE["store2"]


def covla_dataset(factory: pytest.TempPathFactory) -> Path:
    if "covla" not in _CACHE:
        from poutine_label_covla.synthetic import write_covla_dataset

        _CACHE["covla"] = write_covla_dataset(factory.mktemp("export-covla"), scenarios=("curve_left",)).root
    return _CACHE["covla"]


def processor(tiny_model_dir: Path) -> Any:
    if "processor" not in _CACHE:
        import transformers

        _CACHE["processor"] = transformers.AutoProcessor.from_pretrained(tiny_model_dir)
    return _CACHE["processor"]


def export(*args: str) -> dict[str, Any]:
    """``poutine-label export ...`` through the CLI; returns the printed summary."""
    result = CliRunner().invoke(app, ["export", *args])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def string_to_typed(messages: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """String content with <image> tags as the typed blocks the Qwen2-VL chat template reads."""
    from poutine_label.export.formats import typed_messages

    return typed_messages(messages)


def render(proc: Any, messages: list[dict[str, Any]], *, generation_prompt: bool = False) -> str:
    return proc.apply_chat_template(messages, tokenize=False, add_generation_prompt=generation_prompt)


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in Path(path).read_text(encoding="utf-8").splitlines()]
