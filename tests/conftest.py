"""Shared fixtures. Everything is generated locally: no hub, no network."""

from __future__ import annotations

import os

import pytest

# runner, tiny_model_dir, scripted_engine, scripted_site: the contract kit's fixtures, also used by
# the first-party plugins' own tests (plugins/*/tests).
from poutine_label.testing.fixtures import runner, scripted_engine, scripted_site, tiny_model_dir  # noqa: F401

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


@pytest.fixture(scope="session")
def demo_dataset(tmp_path_factory: pytest.TempPathFactory):
    """The synthetic frames-jsonl dataset (3 train scenarios x 2 frames, 1 test scenario)."""
    from poutine_label.synthetic.frames_jsonl import write_frames_jsonl_dataset

    return write_frames_jsonl_dataset(tmp_path_factory.mktemp("frames-jsonl"))


@pytest.fixture(scope="session")
def larger_dataset(tmp_path_factory: pytest.TempPathFactory):
    """30 annotation frames (5 scenarios x 6), no test split: for resume, sharding and kill tests."""
    from poutine_label.synthetic.frames_jsonl import write_frames_jsonl_dataset

    return write_frames_jsonl_dataset(
        tmp_path_factory.mktemp("frames-jsonl-30"),
        scenarios=("straight", "left_turn", "decelerate", "accelerate", "right_turn"),
        frames_per_scenario=6,
        test_scenarios=0,
    )
