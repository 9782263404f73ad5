"""Benchmark: preparing WOD-E2E annotation frames on one core, against full-size decoding.

Run as ``python -m bench.bench_wod_reader``. Prints one JSON line per figure:

* ``prepare_frames_per_s`` for ``method = "dct_scaled"``: the reader's path. Read the three records of a
  frame (CRC-checked, parsed), then decode the 24 views straight to the paper's sizes (current front
  476 x 532 W x H under the 512 x 512 pixel budget, others within 256 x 256) with JPEG DCT scaling;
* ``prepare_frames_per_s`` for ``method = "pillow_draft"``: the baseline, measured in the same run
  on the same frames: what a Pillow user would write. The same records are read, every JPEG is
  opened with Pillow, ``Image.draft`` picks its DCT scale (1/2, 1/4 or 1/8) covering the target,
  and the result is resized to the same target size with the same filter;
* ``prepare_frames_per_s`` for ``method = "old_baseline_full_decode_then_resize"``: the old
  baseline (every JPEG decoded at full size, then resized), kept under that label;
* ``speedup``: the reader's rate over ``pillow_draft`` (``speedup_over_old_baseline``: over the
  full decode, the figure the earlier issue's 2.5x target was set against);
* ``index_scan_records_per_s`` and ``index_open_s``: building the index, and re-opening it from the
  cache.

Frame rates and the speedup are per CPU second of the benchmark's thread (``clock = "cpu"``: what
one core delivers, and robust to other processes on a shared machine), and again per wall-clock
second (the ``*_wall`` figures); each is the median over every frame of every round.

The process is pinned to one core (``os.sched_setaffinity``, before any work starts) and decoding
is single-threaded (Pillow's JPEG decoder is; nothing here uses a thread pool). The dataset is
generated with camera-like texture so that JPEG sizes (``jpeg_kb_mean``) come close to the real
release (~2.27 MB per 8-camera frame, ~280 KB per image): entropy decoding costs the same at any DCT
scale, so flat synthetic images would flatter the draft path. Rounds alternate between the methods.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import PIL
from PIL import Image
from poutine_label_wod_e2e import WodE2EReader
from poutine_label_wod_e2e.synthetic import SequenceSpec, write_wod_e2e_dataset

from poutine_label.frames import Frame
from poutine_label.images import ImagePolicy, Resize, apply_resize
from poutine_label.plugins import ReaderOptions

BENCH = "wod_reader"


def pin_one_core() -> int | None:
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


METHODS = ("dct_scaled", "pillow_draft", "old_baseline_full_decode_then_resize")


def _pillow_draft(view: Any, resize: Resize) -> Image.Image:
    """A Pillow user's scaled decode: ``draft`` to the DCT scale covering the target, then resize."""
    source = view.source  # the reader's record image: its bytes, as a Pillow user would get them
    data = source.cache.get(source.path, source.offset).images[source.camera]
    img = Image.open(io.BytesIO(data))
    target = resize.output_size(*img.size)
    img.draft("RGB", target)
    return apply_resize(img, Resize("exact", *target))


def _load(view: Any, resize: Resize, method: str) -> Image.Image:
    if method == "dct_scaled":
        return view.load(resize)
    if method == "pillow_draft":
        return _pillow_draft(view, resize)
    return apply_resize(view.load(None), resize)


def prepare_frames(
    reader: WodE2EReader, policy: ImagePolicy, *, method: str
) -> Iterator[tuple[float, float]]:
    """Prepare every frame (read its records, decode + resize its 24 views); yield (CPU s, wall s) per frame."""
    frames = iter(reader.iter_frames())
    while True:
        cpu, wall = time.thread_time(), time.perf_counter()
        frame = next(frames, None)
        if frame is None:
            return
        if not isinstance(frame, Frame):
            raise RuntimeError(f"unexpected bad input in the benchmark dataset: {frame}")
        current = frame.current_front
        for view in frame.view_order():
            resize = policy.resize_for(is_current_front=view is current)
            img = _load(view, resize, method)
            assert img.size == resize.output_size(view.width, view.height)
        yield time.thread_time() - cpu, time.perf_counter() - wall


def timed_round(root: Path, cache: Path, policy: ImagePolicy, *, method: str) -> list[tuple[float, float]]:
    reader = WodE2EReader(root, ReaderOptions(cache_dir=cache))  # a fresh record cache: records are re-read
    return list(prepare_frames(reader, policy, method=method))


def emit(figure: str, value: float, **extra: Any) -> None:
    print(json.dumps({"bench": BENCH, "figure": figure, "value": round(value, 4), **extra}), flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="rounds per method (median reported)")
    parser.add_argument(
        "--sequences", type=int, default=2, help="generated sequences of 31 frames (3 annotation frames each)"
    )
    parser.add_argument("--texture", type=float, default=20.0, help="camera-like detail added to the images")
    parser.add_argument("--quality", type=int, default=90, help="JPEG quality of the generated images")
    parser.add_argument(
        "--dir", type=Path, default=None, help="where to write the dataset (default: a temp folder)"
    )
    args = parser.parse_args(argv)

    core = pin_one_core()
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        root, cache = Path(tmp) / "download", Path(tmp) / "cache"
        specs = tuple(SequenceSpec("training", "straight", 0, 30) for _ in range(args.sequences))
        truth = write_wod_e2e_dataset(
            root,
            sequences=specs,
            shards_per_split={"training": 1},
            texture=args.texture,
            quality=args.quality,
        )
        jpeg_kb = statistics.mean(r.length for r in truth.records.values()) / 8 / 1024
        common = {
            "unit": "frames/s",
            "cores": 1,
            "pinned_core": core,
            "images_per_frame": 24,
            "jpeg_kb_mean": round(jpeg_kb, 1),
            "record_mb_mean": round(jpeg_kb * 8 / 1024, 2),
            "python": platform.python_version(),
            "pillow": PIL.__version__,
        }

        WodE2EReader(root, ReaderOptions(cache_dir=Path(tmp) / "warm-up")).index()  # imports, page cache
        start = time.perf_counter()
        WodE2EReader(root, ReaderOptions(cache_dir=cache)).index()
        scan_s = time.perf_counter() - start
        start = time.perf_counter()
        WodE2EReader(root, ReaderOptions(cache_dir=cache)).index()
        open_s = time.perf_counter() - start

        policy = ImagePolicy()
        timed_round(root, cache, policy, method="dct_scaled")  # warm the page cache and the imports
        samples: dict[str, list[tuple[float, float]]] = {m: [] for m in METHODS}
        for _ in range(args.rounds):
            for method in METHODS:
                samples[method].extend(timed_round(root, cache, policy, method=method))
        rates = {}
        for method in METHODS:
            cpu = 1.0 / statistics.median(c for c, _ in samples[method])
            wall = 1.0 / statistics.median(w for _, w in samples[method])
            rates[method] = (cpu, wall)
            emit(
                "prepare_frames_per_s",
                cpu,
                method=method,
                clock="cpu",
                samples=len(samples[method]),
                **common,
            )
            emit(
                "prepare_frames_per_s_wall",
                wall,
                method=method,
                clock="wall",
                samples=len(samples[method]),
                **common,
            )
        for figure, base in (("speedup", "pillow_draft"), ("speedup_over_old_baseline", METHODS[2])):
            for clock, k in (("cpu", 0), ("wall", 1)):
                name = figure if clock == "cpu" else f"{figure}_wall"
                emit(name, rates["dct_scaled"][k] / rates[base][k], unit="x", clock=clock, baseline=base)
        emit(
            "index_scan_records_per_s",
            len(truth.records) / scan_s,
            unit="records/s",
            records=len(truth.records),
            cores=1,
        )
        emit("index_open_s", open_s, unit="s", records=len(truth.records), cores=1)


if __name__ == "__main__":
    main()
