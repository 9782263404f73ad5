"""The on-disk layout of a caption store: named path patterns and the format-version file.

::

    STORE/
      poutine-store.json                       format name and version (FORMAT_FILE)
      captions/<run_id>/part-<seq>.parquet     validated captions
      failures/<run_id>/part-<seq>.parquet     answers that failed the policy, with raw text
      frames/<run_id>/part-<seq>.parquet       every frame a run saw (queued, skipped, bad input)
      checks/<audit_id>/part-<seq>.parquet     audit rule outcomes per caption (a run's id, or an audit's)
      runs/<run_id>.json                       one provenance record per run and shard
      locks/<scope>/shard-<I>of<N>.lock        flock of the run writing those frames (locks.py)

The parts are the truth: there is no manifest to keep in sync. Parts are written under a
temporary name and renamed into place, so a reader never sees half a file. ``run_id`` is unique
per run and shard, so shards on many nodes write disjoint files into one shared folder.
"""

from __future__ import annotations

from pathlib import Path

FORMAT_NAME = "poutine-label caption store"
FORMAT_VERSION = 1
FORMAT_FILE = "poutine-store.json"

TABLES = ("captions", "failures", "frames", "checks")
PART_PATTERN = "{table}/{run_id}/part-{seq:06d}.parquet"
PART_GLOB = "{table}/*/part-*.parquet"
TMP_SUFFIX = ".tmp"
RUN_PATTERN = "runs/{run_id}.json"


def part_path(root: Path, table: str, run_id: str, seq: int) -> Path:
    return root / PART_PATTERN.format(table=table, run_id=run_id, seq=seq)


def part_files(root: Path, table: str) -> list[Path]:
    return sorted(root.glob(PART_GLOB.format(table=table)))


def run_path(root: Path, run_id: str) -> Path:
    return root / RUN_PATTERN.format(run_id=run_id)
