"""The record index: context name -> (shard, byte offset, length), built once and cached as Parquet.

WOD-E2E frames are shuffled across and within shards, so a sequence's frames can only be found by
looking at every record once. :func:`load_index` does that pass per shard (reading a few KB per
record, see :mod:`.records`) and keeps the result in one Parquet file per shard, under a folder for
the dataset root, in the user's cache (never inside the dataset folder). Each file records the
shard's size and ``mtime_ns``; a shard whose size or mtime changed is scanned again, the others are
reused, so a second open reads only the small Parquet files.

Bad records met while scanning (CRC mismatch, truncation, not an ``E2EDFrame``) are part of the
index too, so later runs report them without rescanning.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from poutine_label_wod_e2e.records import name_hint, summarize
from poutine_label_wod_e2e.tfrecord import (
    HEADER_SIZE,
    RecordError,
    read_header,
    resync_offset,
)

log = logging.getLogger(__name__)

INDEX_VERSION = 1
SPLITS = ("training", "val", "test")
_SHARD_NAME = re.compile(r"^(training|val|test)_[^/]*\.tfrecord(-\d+-of-\d+)?$")
_META_KEY = b"poutine_label.wod_e2e.index"
_SCHEMA = pa.schema(
    [
        ("offset", pa.int64()),
        ("length", pa.int64()),
        ("name", pa.string()),
        ("seq_id", pa.string()),
        ("frame_index", pa.int64()),
        ("has_future", pa.bool_()),
        ("has_preference", pa.bool_()),
        ("issue", pa.string()),  # null for a good record
    ]
)


@dataclass(frozen=True, slots=True)
class Shard:
    path: Path
    split: str
    size: int
    mtime_ns: int

    @property
    def name(self) -> str:
        return self.path.name


def discover_shards(root: Path) -> list[Shard]:
    """``training_*``, ``val_*`` and ``test_*`` TFRecord shards directly in ``root``, sorted by name."""
    shards = []
    for entry in sorted(os.scandir(root), key=lambda e: e.name):
        match = _SHARD_NAME.match(entry.name)
        if match and entry.is_file():
            st = entry.stat()
            shards.append(Shard(Path(entry.path), match.group(1), st.st_size, st.st_mtime_ns))
    return shards


@dataclass(frozen=True, slots=True)
class IndexEntry:
    """A good record."""

    shard: Shard
    offset: int
    length: int
    name: str
    seq_id: str
    frame_index: int
    has_future: bool
    has_preference: bool


@dataclass(frozen=True, slots=True)
class IndexProblem:
    """A bad record: where it starts, why, and its context name when that was still readable."""

    shard: Shard
    offset: int
    reason: str
    name: str | None = None


@dataclass
class IndexStats:
    """Which shards were scanned and which came from the cache (tests and ``--verbose`` read this)."""

    scanned: list[str] = field(default_factory=list)
    cached: list[str] = field(default_factory=list)
    cache_dir: Path | None = None


@dataclass
class DatasetIndex:
    entries: list[IndexEntry]
    problems: list[IndexProblem]
    stats: IndexStats


# ------------------------------------------------------------------------------- scanning
def scan_shard(shard: Shard) -> tuple[list[IndexEntry], list[IndexProblem]]:
    """One pass over a shard's framing; records are summarized, bad ones reported, nothing decoded."""
    entries: list[IndexEntry] = []
    problems: list[IndexProblem] = []
    fd = os.open(shard.path, os.O_RDONLY)
    try:
        size = os.fstat(fd).st_size
        offset = 0
        while offset < size:
            try:
                header = read_header(fd, offset, size)
            except RecordError as exc:
                hint = name_hint(fd, offset + HEADER_SIZE, size - offset - HEADER_SIZE)
                if exc.kind == "truncated":
                    problems.append(IndexProblem(shard, offset, exc.reason, hint))
                    break
                resume = resync_offset(fd, exc, size)
                if resume is None:
                    reason = f"{exc.reason}; no valid record follows, the rest of the shard is unreadable"
                elif resume == offset + HEADER_SIZE + (exc.length or 0) + 4:
                    reason = f"{exc.reason}; the record is skipped"
                else:
                    reason = f"{exc.reason}; skipped {resume - offset} bytes to the next valid record at offset {resume}"
                problems.append(IndexProblem(shard, offset, reason, hint))
                if resume is None:
                    break
                offset = resume
                continue
            try:
                s = summarize(fd, header)
                entries.append(
                    IndexEntry(
                        shard,
                        offset,
                        header.length,
                        s.name,
                        s.seq_id,
                        s.frame_index,
                        s.has_future,
                        s.has_preference,
                    )
                )
            except RecordError as exc:
                hint = name_hint(fd, header.data_offset, header.length)
                problems.append(IndexProblem(shard, offset, exc.reason, hint))
            offset = header.end
    finally:
        os.close(fd)
    return entries, problems


# ------------------------------------------------------------------------------- the cache
def default_cache_dir(explicit: Path | None = None) -> Path:
    """``cache_dir/wod-e2e``, else ``$POUTINE_LABEL_CACHE/wod-e2e``, else the XDG cache folder."""
    if explicit is not None:
        return Path(explicit) / "wod-e2e"
    env = os.environ.get("POUTINE_LABEL_CACHE")
    if env:
        return Path(env) / "wod-e2e"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "poutine-label" / "wod-e2e"


def _root_dir(cache_dir: Path, root: Path) -> Path:
    resolved = str(Path(root).resolve())
    digest = hashlib.sha256(resolved.encode()).hexdigest()[:16]
    return cache_dir / f"{Path(resolved).name or 'root'}-{digest}"


def _meta(shard: Shard) -> dict[str, object]:
    return {"version": INDEX_VERSION, "shard": shard.name, "size": shard.size, "mtime_ns": shard.mtime_ns}


def _write(path: Path, shard: Shard, entries: list[IndexEntry], problems: list[IndexProblem]) -> None:
    rows = [
        (e.offset, e.length, e.name, e.seq_id, e.frame_index, e.has_future, e.has_preference, None)
        for e in entries
    ] + [(p.offset, None, p.name, None, None, None, None, p.reason) for p in problems]
    columns: list[tuple[Any, ...]] = list(zip(*rows, strict=True)) if rows else [() for _ in _SCHEMA]
    table = pa.Table.from_arrays(
        [pa.array(list(c), type=f.type) for c, f in zip(columns, _SCHEMA, strict=True)], schema=_SCHEMA
    )
    table = table.replace_schema_metadata({_META_KEY: json.dumps(_meta(shard)).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def _read(path: Path, shard: Shard) -> tuple[list[IndexEntry], list[IndexProblem]] | None:
    """The cached scan of ``shard``, or None if there is none or it belongs to another version of the file."""
    try:
        table = pq.read_table(path)
        meta = json.loads((table.schema.metadata or {}).get(_META_KEY, b"{}"))
    except (OSError, ValueError, pa.ArrowException):
        return None
    if meta != _meta(shard) or table.schema.remove_metadata() != _SCHEMA:
        return None
    entries, problems = [], []
    for row in table.to_pylist():
        if row["issue"] is None:
            entries.append(
                IndexEntry(
                    shard,
                    row["offset"],
                    row["length"],
                    row["name"],
                    row["seq_id"],
                    row["frame_index"],
                    row["has_future"],
                    row["has_preference"],
                )
            )
        else:
            problems.append(IndexProblem(shard, row["offset"], row["issue"], row["name"]))
    return entries, problems


def load_index(
    root: Path, shards: Iterable[Shard], cache_dir: Path, *, all_shards: Iterable[Shard] = ()
) -> DatasetIndex:
    """The index of ``shards``: cached scans where still valid, fresh scans (then cached) elsewhere.

    ``all_shards`` (every shard now in the folder) lets stale cache files of deleted shards go.
    """
    folder = _root_dir(cache_dir, root)
    stats = IndexStats(cache_dir=folder)
    entries: list[IndexEntry] = []
    problems: list[IndexProblem] = []
    for shard in shards:
        path = folder / f"{shard.name}.parquet"
        cached = _read(path, shard)
        if cached is None:
            shard_entries, shard_problems = scan_shard(shard)
            stats.scanned.append(shard.name)
            try:
                _write(path, shard, shard_entries, shard_problems)
            except OSError as exc:  # a read-only cache must not stop reading the dataset
                log.warning("could not cache the WOD-E2E index in %s: %s", folder, exc)
        else:
            shard_entries, shard_problems = cached
            stats.cached.append(shard.name)
        entries.extend(shard_entries)
        problems.extend(shard_problems)
    keep = {f"{s.name}.parquet" for s in all_shards}
    if keep and folder.is_dir():
        for stale in folder.glob("*.parquet"):
            if stale.name not in keep:
                stale.unlink(missing_ok=True)
    return DatasetIndex(entries, problems, stats)
