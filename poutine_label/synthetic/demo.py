"""The demo folder: synthetic datasets in the real layouts and a tiny random-weight checkpoint.

``frames-jsonl`` (the core's own reader) is always written; every other installed reader that
ships a generator (:meth:`~poutine_label.plugins.Reader.write_sample`: the first-party CoVLA and
WOD-E2E plugins do) writes its sample beside it.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from pathlib import Path

from poutine_label.errors import MissingExtraError
from poutine_label.plugins import READERS_GROUP, get_reader, iter_plugins
from poutine_label.synthetic.frames_jsonl import write_frames_jsonl_dataset

CORE_READER = "frames-jsonl"


@dataclass(frozen=True)
class Demo:
    root: Path
    frames_jsonl: Path
    model: Path
    store: Path
    export: Path
    # reader name -> the --root of its sample (installed readers with a generator)
    datasets: dict[str, Path] = field(default_factory=dict)


def write_demo(directory: Path) -> Demo:
    from poutine_label.synthetic.tiny_qwen import build_tiny_qwen25vl

    for package in ("torch", "transformers", "tokenizers"):  # the tiny model, before any data is written
        if importlib.util.find_spec(package) is None:
            raise MissingExtraError(package, "transformers")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    frames = directory / "data" / CORE_READER
    write_frames_jsonl_dataset(frames)
    datasets: dict[str, Path] = {}
    for info in iter_plugins(READERS_GROUP):
        if info.name != CORE_READER:
            root = get_reader(info.name).write_sample(directory / "data" / info.name)
            if root is not None:
                datasets[info.name] = root
    model = build_tiny_qwen25vl(directory / "models" / "tiny-qwen2.5-vl-random")
    return Demo(directory, frames, model, directory / "store", directory / "export", datasets)
