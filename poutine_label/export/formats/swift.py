"""ms-swift: ``messages`` + ``images`` JSONL (SFT and GRPO).

String content with ``<image>`` tags, images as paths relative to the export folder (ms-swift tries
a relative path as is, then under ``$ROOT_IMAGE_DIR``: run from the export folder or set it).
GRPO rows are the prompt only (system + user; swift drops a trailing assistant turn anyway) plus
extra columns, which ms-swift hands to every reward function as keyword lists: the RFS inputs are
prefixed ``rfs_`` because swift's preprocessor renames columns such as ``label``, ``system`` or
``images``; ``solution`` (the top-rated trajectory as text) is a name swift keeps for GRPO.

A GRPO export also writes ``swift_rfs_plugin.py``, the reward plugin ``swift rlhf
--external_plugins`` loads (it registers :mod:`poutine_label.rewards`' functions as ``orms``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from poutine_label.export.formats.base import (
    FormatWriter,
    JsonLinesWriter,
    check_string_record,
    write_reward_module,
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
    def extra_files(cls, out_dir: Path, task: str, written: Sequence[FormatWriter]) -> dict[str, str]:
        """GRPO: the reward plugin, once per export (it names no file)."""
        return write_reward_module(out_dir, task, REWARD_FILE, REWARD_SOURCE)
