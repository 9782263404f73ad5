"""The generated WOD-E2E dataset (once per session) and helpers that damage copies of it."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import pytest
from poutine_label_wod_e2e.synthetic import WodE2ETruth, annotation_indices, write_wod_e2e_dataset
from poutine_label_wod_e2e.tfrecord import FOOTER_SIZE, HEADER_SIZE, encode_record

_SESSION: dict[str, WodE2ETruth] = {}


def dataset(factory: pytest.TempPathFactory) -> WodE2ETruth:
    """The session's generated dataset: never modify it in place, use :func:`copy_dataset`."""
    if "truth" not in _SESSION:
        _SESSION["truth"] = write_wod_e2e_dataset(factory.mktemp("wod-e2e") / "download")
    return _SESSION["truth"]


def copy_dataset(truth: WodE2ETruth, dest: Path) -> Path:
    shutil.copytree(truth.root, dest)
    return dest


def shard_records(path: Path) -> list[tuple[int, bytes]]:
    """(offset, payload) of every record of an intact shard (no CRC checks: a test helper)."""
    raw = path.read_bytes()
    out, pos = [], 0
    while pos < len(raw):
        (length,) = struct.unpack_from("<Q", raw, pos)
        out.append((pos, raw[pos + HEADER_SIZE : pos + HEADER_SIZE + length]))
        pos += HEADER_SIZE + length + FOOTER_SIZE
    return out


def write_shard(path: Path, payloads: list[bytes]) -> list[int]:
    """Rewrite a shard from payloads; returns each record's new offset."""
    offsets, pos = [], 0
    with path.open("wb") as fh:
        for data in payloads:
            framed = encode_record(data)
            offsets.append(pos)
            fh.write(framed)
            pos += len(framed)
    return offsets


def flip_byte(path: Path, offset: int) -> None:
    with path.open("r+b") as fh:
        fh.seek(offset)
        byte = fh.read(1)[0]
        fh.seek(offset)
        fh.write(bytes([byte ^ 0xFF]))


def dependent_keys(truth: WodE2ETruth, name: str) -> set[str]:
    """Keys of the annotation frames whose window uses the record ``name``."""
    seq_id, index = name.rsplit("-", 1)
    spec = truth.sequences[seq_id]
    idx = int(index)
    return {
        f"wod_e2e/{spec.split}/{seq_id}/{i}"
        for i in annotation_indices(spec)
        if i in (idx, idx + 5, idx + 10)
    }
