"""The on-disk layout of a caption store: named path patterns and the format-version file.

::

    STORE/
      poutine-store.json                       format name, version and store id (FORMAT_FILE, meta.py)
      captions/<run_id>/part-<seq>.parquet     validated captions
      failures/<run_id>/part-<seq>.parquet     answers that failed the policy, with raw text
      frames/<run_id>/part-<seq>.parquet       every frame a run saw (queued, skipped, bad input)
      checks/<audit_id>/part-<seq>.parquet     audit rule outcomes per caption (a run's id, or an audit's)
      reviews/<session_id>/part-<seq>.parquet  a person's verdicts on captions (``poutine-label review``)
      runs/<run_id>.json                       one provenance record per run and shard
      quarantine/<time>/...                    bad parts and run records `store check --repair` moved
      locks/<scope>/shard-<I>of<N>.lock        flock of the run writing those frames (locks.py)
      locks/store.lock                         shared by every writer, exclusive for compact and repair
      compaction-<id>.json                     the journal of a compaction under way (compaction.py)

The parts are the truth: there is no manifest to keep in sync. Parts are written under a
temporary name and renamed into place, so a reader never sees half a file. ``run_id`` is unique
per run and shard, so shards on many nodes write disjoint files into one shared folder. Each part
carries the id of the store that wrote it in its key-value metadata (:data:`STORE_ID_KEY`): a part
copied in from another store is told apart. Nothing of the store is reached through a symbolic
link: a linked part or run record (:func:`linked_entry`) is left out of the views.
"""

from __future__ import annotations

from pathlib import Path

FORMAT_NAME = "poutine-label caption store"
FORMAT_VERSION = 1
FORMAT_FILE = "poutine-store.json"

TABLES = ("captions", "failures", "frames", "checks", "reviews")
PART_PATTERN = "{table}/{run_id}/part-{seq:06d}.parquet"
PART_GLOB = "{table}/*/part-*.parquet"
TMP_SUFFIX = ".tmp"
RUNS = "runs"
RUN_PATTERN = RUNS + "/{run_id}.json"
QUARANTINE = "quarantine"
LOCKS = "locks"
# Top-level names a store may hold besides FORMAT_FILE (``store init --adopt`` refuses others).
STORE_DIRS = (*TABLES, RUNS, QUARANTINE, LOCKS)  # locks: store/locks.py
JOURNAL_GLOB = "compaction-*.json"
STORE_FILE_GLOBS = (JOURNAL_GLOB, f"*{TMP_SUFFIX}")
STORE_LOCK = LOCKS + "/store.lock"
# The Parquet key-value metadata key of the store id a part was written by.
STORE_ID_KEY = b"poutine_label.store_id"


def part_path(root: Path, table: str, run_id: str, seq: int) -> Path:
    return root / PART_PATTERN.format(table=table, run_id=run_id, seq=seq)


def part_files(root: Path, table: str) -> list[Path]:
    return sorted(root.glob(PART_GLOB.format(table=table)))


def run_path(root: Path, run_id: str) -> Path:
    return root / RUN_PATTERN.format(run_id=run_id)


def run_record_files(root: Path) -> list[Path]:
    """Every ``runs/<run_id>.json`` of a store, sorted (unchecked: ``integrity`` judges them)."""
    return sorted((root / RUNS).glob("*.json"))


def linked_entry(root: Path, path: Path) -> Path | None:
    """The first symbolic link on the way from ``root`` to ``path`` (``path`` itself included), or None.

    A link is never followed by the store, wherever it points: out of the store it would mix in
    foreign files (or files a sandboxed query may not open), inside it would count a part twice.
    """
    here = root
    for name in path.relative_to(root).parts:
        here = here / name
        if here.is_symlink():
            return here
    return None


def unrelated_entries(root: Path) -> list[str]:
    """Files under ``root`` that are no part of a store's layout (relative paths, sorted)."""
    out = []
    for entry in sorted(root.iterdir()):
        if entry.is_dir() and entry.name in STORE_DIRS:
            if entry.name in TABLES:
                out += [
                    str(p.relative_to(root))
                    for p in sorted(entry.rglob("*"))
                    if p.is_file() and not _is_part_file(p.relative_to(entry))
                ]
            elif entry.name == RUNS:
                out += [
                    str(p.relative_to(root))
                    for p in sorted(entry.iterdir())
                    if not (p.is_file() and (p.suffix == ".json" or p.name.endswith(TMP_SUFFIX)))
                ]
            continue
        if entry.is_file() and (entry.name == FORMAT_FILE or any(entry.match(g) for g in STORE_FILE_GLOBS)):
            continue
        out.append(entry.name)
    return out


def _is_part_file(rel: Path) -> bool:
    """``<run_id>/part-<seq>.parquet`` (or its temporary) inside a table folder."""
    name = rel.name.removesuffix(TMP_SUFFIX)
    return len(rel.parts) == 2 and name.startswith("part-") and name.endswith(".parquet")
