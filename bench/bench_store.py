"""Caption store benchmarks: appends, resume start-up and ``inspect summary`` at the paper's scale.

Run from the repository root: ``python -m bench.bench_store [--captions 240000]``. One JSON line per
figure, each with the baseline measured in the same run:

* ``append_captions_per_s``: ``StoreWriter.add`` (atomic Parquet parts every 256 rows) against the
  same rows written by pyarrow in batches of 256 to one Parquet file (``baseline_pyarrow_batched``,
  what a user writing Parquet directly would do); the old JSON Lines append with a flush per row
  is kept, labelled ``old_baseline_jsonl_flush_per_row``;
* ``resume_startup_s``: opening a store of N captions and knowing what is done (``done_ids``, what
  a re-run does before it starts), against ``SELECT caption_id FROM captions`` on the DuckDB view;
* ``inspect_summary_s``: ``summarize`` against one DuckDB ``GROUP BY`` over the same parts
  (``baseline_duckdb_group_by``: the counts a user would ask DuckDB for); the old baseline, every
  row loaded into Python, is kept as ``old_baseline_rows_into_python``.
"""

from __future__ import annotations

import argparse
import json
import random
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from poutine_label.audit.summary import summarize
from poutine_label.schemas import COMMAND_LABELS, CRITICAL_OBJECT_CLASSES, SPEED_LABELS
from poutine_label.store import CaptionStore
from poutine_label.store.tables import SCHEMAS


def caption_row(i: int, rng: random.Random, run_id: str) -> dict[str, Any]:
    yes = [c for c in CRITICAL_OBJECT_CLASSES if rng.random() < 0.2]
    images = [
        {
            "camera": cam,
            "t_s": t,
            "ref": f"val_x.tfrecord-00001-of-00093@{i * 977}#{cam}",
            "native_width": 972,
            "native_height": 1079,
            "width": 256,
            "height": 256,
            "tokens": 81,
        }
        for t in (-1.0, -0.5, 0.0)
        for cam in (
            "FRONT",
            "FRONT_LEFT",
            "FRONT_RIGHT",
            "SIDE_LEFT",
            "SIDE_RIGHT",
            "REAR_LEFT",
            "REAR",
            "REAR_RIGHT",
        )
    ]
    return {
        "caption_id": f"b2:{i:064x}",
        "frame_key": f"wod_e2e/training/{i // 20:032x}/{(i % 20) * 10}",
        "dataset": "wod_e2e",
        "split": "training",
        "scenario_id": f"{i // 20:032x}",
        "frame_index": (i % 20) * 10,
        **{f"critical_{c}": c in yes for c in CRITICAL_OBJECT_CLASSES},
        "yes_classes": yes,
        "explanation": " ".join(
            rng.choice(("the", "ego", "slows", "for", "a", "pedestrian", "crossing")) for _ in range(90)
        ),
        "speed": rng.choice(SPEED_LABELS),
        "command": rng.choice(COMMAND_LABELS),
        "answer_json": "{}",
        "intent": "GO_STRAIGHT",
        "speed_mps": 8.0,
        "past": [[-2.0 * (15 - k), 0.0] for k in range(16)],
        "future": [[2.0 * (k + 1), 0.0] for k in range(20)],
        "preference": [],
        "front_camera": "FRONT",
        "images": images,
        "calibrations_json": "{}",
        "model": "Qwen2.5-VL-72B-Instruct",
        "engine": "vllm",
        "prompt_name": "annotation",
        "prompt_variant": "default",
        "prompt_hash": "b2:p",
        "schema_hash": "b2:s",
        "sampling_json": "{}",
        "image_policy_json": "{}",
        "run_id": run_id,
        "created_at": datetime.now(UTC),
        "attempts": 1,
        "finish_reason": "stop",
        "prompt_tokens": 3500,
        "completion_tokens": 280,
        "image_tokens": 2100,
        "latency_s": 1.5,
    }


def emit(figure: str, value: float, unit: str, **extra: Any) -> None:
    print(
        json.dumps({"bench": "store", "figure": figure, "value": round(value, 4), "unit": unit, **extra}),
        flush=True,
    )


def bench_append(tmp: Path, n: int) -> None:
    rng = random.Random(0)
    rows = [caption_row(i, rng, "append") for i in range(n)]
    store = CaptionStore.create(tmp / "append")
    writer = store.writer("append", flush_rows=256)
    t0 = time.perf_counter()
    for row in rows:
        writer.add("captions", row)
    writer.close()
    ours = n / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    with open(tmp / "append.jsonl", "w", encoding="utf-8") as fh:
        for row in rows:
            fh.write(json.dumps(row, default=str) + "\n")
            fh.flush()
    old = n / (time.perf_counter() - t0)
    schema = SCHEMAS["captions"]
    t0 = time.perf_counter()
    with pq.ParquetWriter(tmp / "append.parquet", schema) as out:
        for i in range(0, n, 256):
            out.write_table(pa.Table.from_pylist(rows[i : i + 256], schema=schema))
    base = n / (time.perf_counter() - t0)
    emit("append_captions_per_s", ours, "captions/s", rows=n, method="store_writer_parquet_parts")
    emit("append_captions_per_s", base, "captions/s", rows=n, method="baseline_pyarrow_batched")
    emit("append_captions_per_s", old, "captions/s", rows=n, method="old_baseline_jsonl_flush_per_row")


def build_store(tmp: Path, n: int) -> CaptionStore:
    store = CaptionStore.create(tmp / "big")
    rng = random.Random(1)
    for shard in range(8):  # eight shards, as on a cluster
        writer = store.writer(f"shard{shard}", flush_rows=2048, flush_seconds=1e9)
        for i in range(shard, n, 8):
            writer.add("captions", caption_row(i, rng, f"shard{shard}"))
        writer.close()
    return store


def bench_resume_and_summary(tmp: Path, n: int) -> None:
    t0 = time.perf_counter()
    build_store(tmp, n)
    build_s = time.perf_counter() - t0
    root = tmp / "big"
    t0 = time.perf_counter()
    done = CaptionStore.open(root).done_ids()
    ours = time.perf_counter() - t0
    assert len(done) == n
    t0 = time.perf_counter()
    ids = CaptionStore.open(root).connect().execute("SELECT caption_id FROM captions").fetchall()
    base = time.perf_counter() - t0
    assert len(ids) == n
    parts = len(list(root.glob("captions/*/part-*.parquet")))
    emit("resume_startup_s", ours, "s", captions=n, parts=parts, method="done_ids", build_s=round(build_s, 1))
    emit("resume_startup_s", base, "s", captions=n, parts=parts, method="baseline_duckdb_view_ids")

    t0 = time.perf_counter()
    summary = summarize(CaptionStore.open(root))
    ours = time.perf_counter() - t0
    assert summary["captions"] == n
    t0 = time.perf_counter()
    cursor = CaptionStore.open(root).connect().execute("SELECT * FROM captions")
    command = [d[0] for d in cursor.description].index("command")
    counts: dict[str, int] = {}
    for row in cursor.fetchall():
        counts[row[command]] = counts.get(row[command], 0) + 1
    old = time.perf_counter() - t0
    t0 = time.perf_counter()
    duckdb.sql(
        "SELECT dataset, split, category, speed, command, count(*) "
        f"FROM read_parquet('{root}/captions/*/*.parquet') GROUP BY ALL"
    ).fetchall()
    base = time.perf_counter() - t0
    emit("inspect_summary_s", ours, "s", captions=n, method="summarize_duckdb")
    emit("inspect_summary_s", base, "s", captions=n, method="baseline_duckdb_group_by")
    emit("inspect_summary_s", old, "s", captions=n, method="old_baseline_rows_into_python")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--captions", type=int, default=240_000, help="store size for resume and summary")
    parser.add_argument("--append", type=int, default=20_000, help="rows for the append benchmark")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bench_append(Path(tmp), args.append)
        bench_resume_and_summary(Path(tmp), args.captions)


if __name__ == "__main__":
    main()
