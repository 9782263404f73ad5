"""Ten times the paper: the commands after a run, at 240 K and 2.4 M captions, in flat memory?

Run from the repository root: ``python -m bench.bench_scale --out DIR [--sizes 240000 2400000]``.
For each size N it builds (once; a second call reuses them) a ``frames-jsonl`` dataset of N
frames in ``DIR/data-<N/1000>k`` (20 frames a scenario, every frame's one view one of a few
shared JPEGs, so the disk holds N JSON lines, not N images) and the store a real
``poutine-label run`` with the model-free ``placeholder`` engine writes from it in
``DIR/store-<N/1000>k`` (its run record names the dataset, so ``export sft --store DIR/store-240k
--out X`` and every ``inspect`` command need no other argument). Then it runs each command as a
user would, in its own process, and prints one JSON line per figure: wall time and peak RSS
(``ru_maxrss`` of the child) of ``export sft``, ``inspect summary``, ``inspect flags``,
``inspect audit --all``, resume start-up (``CaptionStore.done_ids``, what a re-run does before its
first frame) and ``store check``, each with the ratio to the smallest size (``ratio_to``);
``inspect summary`` against one equivalent DuckDB ``GROUP BY`` over the same parts from a plain
Python process; and CLI start-up (``poutine-label --help``) against ``python -c "import duckdb,
pyarrow.parquet"``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Collection
from pathlib import Path
from typing import Any

SCENARIO_FRAMES = 20
SHARED_IMAGES = 8
STEP_S = 0.25  # the future's and past's sample period in frames-jsonl


def emit(figure: str, value: float, unit: str, **extra: Any) -> None:
    print(
        json.dumps({"bench": "scale", "figure": figure, "value": round(value, 4), "unit": unit, **extra}),
        flush=True,
    )


def label(n: int) -> str:
    return f"{n // 1000}k" if n % 1000 == 0 else str(n)


def _record(i: int) -> dict[str, Any]:
    """Frame ``i``: scenario ``i // 20``, a steady speed that differs per scenario, straight ahead."""
    scenario, frame = divmod(i, SCENARIO_FRAMES)
    speed = 2.0 + (scenario % 13)
    return {
        "split": "train",
        "scenario_id": f"drive-{scenario:07d}",
        "frame_index": frame * 10,
        "intent": "GO_STRAIGHT",
        "speed_mps": speed,
        "accel_mps2": 0.0,
        "category": ("Pedestrian", "Intersection", None)[scenario % 3],
        "past": [[round(-speed * STEP_S * (15 - k), 3), 0.0] for k in range(16)],
        "future": [[round(speed * STEP_S * (k + 1), 3), 0.0] for k in range(20)],
        "views": [{"camera": "FRONT", "t_s": 0.0, "path": f"images/shared-{i % SHARED_IMAGES}.jpg"}],
    }


def write_dataset(root: Path, n: int) -> Path:
    """A frames-jsonl dataset of ``n`` frames sharing :data:`SHARED_IMAGES` images (idempotent)."""
    done = root / "frames.jsonl"
    if done.is_file():
        return root
    from PIL import Image

    (root / "images").mkdir(parents=True, exist_ok=True)
    for k in range(SHARED_IMAGES):
        Image.new("RGB", (640, 400), (30 * k % 256, 90, 160)).save(
            root / "images" / f"shared-{k}.jpg", quality=80
        )
    (root / "dataset.json").write_text(
        json.dumps({"name": "fleet", "front_camera": "FRONT"}), encoding="utf-8"
    )
    tmp = root / "frames.jsonl.tmp"
    with tmp.open("w", encoding="utf-8") as fh:
        for i in range(n):
            fh.write(json.dumps(_record(i)) + "\n")
    tmp.rename(done)
    return root


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "poutine_label", *args]


def measure(argv: list[str]) -> tuple[float, float]:
    """Wall seconds and peak RSS (MiB, ``ru_maxrss`` of this child alone, from ``wait4``)."""
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        child = subprocess.Popen(
            argv, stdout=subprocess.DEVNULL, stderr=err, env={**os.environ, "NO_COLOR": "1"}
        )
        _, status, usage = os.wait4(child.pid, 0)
        wall = time.perf_counter() - t0
        child.returncode = os.waitstatus_to_exitcode(status)
        if child.returncode != 0:
            err.seek(0)
            tail = err.read().decode(errors="replace")[-2000:]
            raise SystemExit(f"{' '.join(argv)} failed ({child.returncode}): {tail}")
    return wall, usage.ru_maxrss / 1024


def _template(out: Path) -> tuple[dict[int, dict[str, list[dict[str, Any]]]], dict[str, Any]]:
    """What a real run writes for one scenario (the first :data:`SCENARIO_FRAMES` frames, with the
    ``placeholder`` engine, audited on write): its rows by frame index and table, and its run record."""
    import pyarrow.dataset as pads

    data = write_dataset(out / "template-data", SCENARIO_FRAMES)
    store = out / "template-store"
    if not (store / "runs").is_dir() or not any((store / "runs").glob("*.json")):
        args = ["run", "--dataset", "frames-jsonl", "--root", str(data), "--store", str(store)]
        args += ["--engine", "placeholder", "--model", "placeholder", "--format", "json", "--workers", "0"]
        subprocess.run(cli(*args), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    by_frame: dict[int, dict[str, list[dict[str, Any]]]] = {}
    for table in ("captions", "checks", "frames"):
        files = sorted(str(p) for p in (store / table).rglob("part-*.parquet"))
        for row in pads.dataset(files, format="parquet").to_table().to_pylist():
            frame_index = int(row["frame_key"].rsplit("/", 1)[1])
            by_frame.setdefault(frame_index, {}).setdefault(table, []).append(row)
    record = json.loads(next((store / "runs").glob("*.json")).read_text(encoding="utf-8"))
    return by_frame, record


def _scaled(
    template: dict[str, list[dict[str, Any]]], i: int, run_id: str
) -> dict[str, list[dict[str, Any]]]:
    """The template's rows of frame ``i``'s index made frame ``i``'s (key, scenario, trajectory, ids)."""
    from poutine_label.hashing import content_hash

    record = _record(i)
    scenario = record["scenario_id"]
    key = f"fleet/train/{scenario}/{record['frame_index']}"
    ids: dict[str, str] = {}
    out: dict[str, list[dict[str, Any]]] = {"captions": [], "frames": [], "checks": []}
    for row in template.get("captions", []):
        cid = ids[row["caption_id"]] = content_hash({"bench_scale": row["caption_id"], "frame": key})
        out["captions"].append(
            row
            | {"caption_id": cid, "frame_key": key, "scenario_id": scenario, "run_id": run_id}
            | {"base_caption_id": cid if row.get("base_caption_id") == row["caption_id"] else None}
            | {k: record[k] for k in ("past", "future", "speed_mps", "category")}
        )
    for row in template.get("frames", []):
        out["frames"].append(
            row
            | {"frame_key": key, "scenario_id": scenario, "run_id": run_id}
            | {k: record[k] for k in ("speed_mps", "category")}
        )
    for row in template.get("checks", []):
        out["checks"].append(
            row | {"frame_key": key, "caption_id": ids.get(row["caption_id"], row["caption_id"])}
        )
    return out


def build_store(out: Path, n: int, shards: int = 4) -> tuple[Path, Path]:
    """The dataset and its store (idempotent): the template's rows for every frame, written by the
    store's own writer in ``shards`` interleaved runs, each with the template's run record."""
    from poutine_label.store import CaptionStore

    data = write_dataset(out / f"data-{label(n)}", n)
    root = out / f"store-{label(n)}"
    if (root / "runs").is_dir() and len(list((root / "runs").glob("*.json"))) == shards:
        return data, root
    t0 = time.perf_counter()
    rows, record = _template(out)
    store = CaptionStore.create(root)
    for shard in range(shards):
        run_id = f"bench-scale-{label(n)}-s{shard}of{shards}"
        writer = store.writer(run_id, flush_rows=16384, flush_seconds=1e9)
        for i in range(shard, n, shards):
            for table, table_rows in _scaled(rows[_record(i)["frame_index"]], i, run_id).items():
                writer.add_many(table, table_rows)
        writer.close()
        config = {
            **record["config"],
            "root": str(data),
            "store": str(root),
            "shard": {"index": shard, "count": shards},
        }
        store.write_run({**record, "run_id": run_id, "config": config, "locks": [], "shard": config["shard"]})
    emit(
        "build_store_s",
        time.perf_counter() - t0,
        "s",
        captions=n,
        method="template run rows through StoreWriter",
    )
    return data, root


RESUME = "import sys; from poutine_label.store import CaptionStore; CaptionStore.open(sys.argv[1]).done_ids()"
GROUP_BY = (
    'import sys, duckdb; duckdb.sql("SELECT dataset, split, category, speed, command, count(*) FROM '
    'read_parquet(\'" + sys.argv[1] + "/captions/*/*.parquet\') GROUP BY ALL").fetchall()'
)


def commands(out: Path, n: int, store: Path, audit: bool) -> dict[str, list[str]]:
    """What each figure runs, in the order run (the audit last: it writes new checks)."""
    py = sys.executable
    runs = {
        "export_sft": cli("export", "sft", "--store", str(store), "--out", str(out / f"export-{label(n)}")),
        "inspect_summary": cli("inspect", "summary", "--store", str(store)),
        "baseline_duckdb_group_by": [py, "-c", GROUP_BY, str(store)],
        "inspect_flags": cli("inspect", "flags", "--store", str(store)),
        "resume_startup": [py, "-c", RESUME, str(store)],
        "store_check": cli("store", "check", "--store", str(store)),
    }
    if audit:
        runs["inspect_audit_all"] = cli("inspect", "audit", "--store", str(store), "--all")
    return runs


def bench_size(
    out: Path,
    n: int,
    audit: bool,
    first: dict[str, tuple[float, float]] | None,
    first_n: int,
    skip: Collection[str] = (),
) -> dict[str, tuple[float, float]]:
    """Measure every command on the store of ``n`` captions, printing each figure as it comes
    (with its ratio to the figures of ``first_n`` captions, when given)."""
    # built in a child: a child's ru_maxrss starts at its parent's, so this process stays small
    subprocess.run(
        [sys.executable, "-m", "bench.bench_scale", "--out", str(out), "--build", str(n)], check=True
    )
    store = out / f"store-{label(n)}"
    shutil.rmtree(out / f"export-{label(n)}", ignore_errors=True)
    figures = {}
    for figure, argv in commands(out, n, store, audit).items():
        if figure in skip:
            continue
        wall, rss = figures[figure] = measure(argv)
        ratio = {}
        if first is not None and figure in first:
            ratio = {
                "ratio_to": first_n,
                "wall_ratio": round(wall / first[figure][0], 3),
                "rss_ratio": round(rss / first[figure][1], 3),
            }
        emit(figure, wall, "s", captions=n, peak_rss_mib=round(rss, 1), **ratio)
    if "inspect_summary" in figures and "baseline_duckdb_group_by" in figures:
        summary, group_by = figures["inspect_summary"][0], figures["baseline_duckdb_group_by"][0]
        emit("inspect_summary_vs_group_by", summary / group_by, "x", captions=n)
    return figures


def bench_startup(repeat: int = 5) -> None:
    """``poutine-label --help`` against importing DuckDB and pyarrow.parquet: the best of ``repeat``."""
    ours = min(measure(cli("--help")) for _ in range(repeat))
    base = min(measure([sys.executable, "-c", "import duckdb, pyarrow.parquet"]) for _ in range(repeat))
    emit("cli_startup_s", ours[0], "s", peak_rss_mib=round(ours[1], 1), method="poutine-label --help")
    emit(
        "cli_startup_s", base[0], "s", peak_rss_mib=round(base[1], 1), method="baseline_import_duckdb_pyarrow"
    )
    emit("cli_startup_ratio", ours[0] / base[0], "x", method="--help / import duckdb, pyarrow.parquet")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="where the datasets and stores stay")
    parser.add_argument(
        "--sizes", type=int, nargs="+", default=[240_000, 2_400_000], help="captions per store"
    )
    parser.add_argument("--no-audit", action="store_true", help="skip inspect audit --all (2.7 ms a caption)")
    parser.add_argument(
        "--skip",
        nargs="+",
        default=[],
        metavar="FIGURE",
        help="figures not to measure (export_sft, inspect_flags, ...)",
    )
    parser.add_argument("--build", type=int, help=argparse.SUPPRESS)  # build one size, measure nothing
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.build:
        build_store(args.out, args.build)
        return
    bench_startup()
    sizes = sorted(args.sizes)
    first = bench_size(args.out, sizes[0], not args.no_audit, None, sizes[0], args.skip)
    for n in sizes[1:]:
        bench_size(args.out, n, not args.no_audit, first, sizes[0], args.skip)


if __name__ == "__main__":
    main()
