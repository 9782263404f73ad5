"""The dataset an export walks: which reader, which root, which splits, frames grouped by scenario.

Exports walk the dataset, not the store, because trajectory-only samples come from frames that
have no caption. The reader and root are given (``--dataset``, ``--root``), or taken from the
store's run records when the store was captioned from one dataset; the run's reader options
(``--stride-s``, ``--reader-opt``) are reused so that frame keys match the captions' keys.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from poutine_label.errors import ConfigError
from poutine_label.export.images import fit_policy
from poutine_label.frames import Frame, ReaderIssue
from poutine_label.plugins import FramePurpose, Reader, ReaderOptions, get_reader, open_reader
from poutine_label.store import CaptionStore

TRAIN_SPLITS = ("train", "training")


@dataclass(frozen=True)
class DatasetSpec:
    """A reader name, its root and options."""

    dataset: str
    root: Path
    stride_s: float = 1.0
    extra: dict[str, str] = field(default_factory=dict)

    def reader_class(self) -> type[Reader]:
        return get_reader(self.dataset)

    def open(
        self,
        max_size: tuple[int, int],
        *,
        purpose: FramePurpose = "annotation",
        stride_s: float | None = None,
    ) -> Reader:
        options = ReaderOptions(
            stride_s=self.stride_s if stride_s is None else stride_s,
            image_policy=fit_policy(max_size),
            extra=dict(self.extra),
            purpose=purpose,
        )
        return open_reader(self.dataset, self.root, options)

    def open_training_pool(self, max_size: tuple[int, int]) -> tuple[Reader, float]:
        """The SFT pool: every frame with the training inputs at the dataset's native rate
        (``native_stride_s``; a reader without one: the run's stride). Returns the reader and stride."""
        stride = self.reader_class().native_stride_s or self.stride_s
        return self.open(max_size, purpose="training", stride_s=stride), stride


def _runs(store: CaptionStore) -> list[dict[str, Any]]:
    out = []
    for record in store.run_records():  # a broken record is a StoreError, not skipped
        config = record.get("config") or {}
        if isinstance(config, dict) and config.get("dataset") and config.get("root"):
            out.append(config)
    return out


def resolve_dataset(
    store: CaptionStore | None,
    dataset: str | None,
    root: Path | None,
    reader_opts: dict[str, str] | None = None,
    stride_s: float | None = None,
) -> DatasetSpec:
    """The dataset to walk, from the options, else from the store's runs (one dataset, one root)."""
    runs = _runs(store) if store is not None else []
    if dataset is None:
        names = sorted({r["dataset"] for r in runs})
        if len(names) != 1:
            found = f"its runs captioned {', '.join(names)}" if names else "it has no run records"
            raise ConfigError(
                "which dataset to export? " + (found if store is not None else "no --store given"),
                hint="pass --dataset NAME --root DIR (one export per dataset; --name keeps them apart)",
            )
        dataset = names[0]
    matching = [r for r in runs if r["dataset"] == dataset]
    if root is None:
        roots = sorted({r["root"] for r in matching})
        if len(roots) != 1:
            raise ConfigError(
                f"which {dataset} root? "
                + (f"the store's runs used {', '.join(roots)}" if roots else "no run of the store used it"),
                hint="pass --root DIR",
            )
        root = Path(roots[0])
    run_opts = ReaderOptions.from_json(matching[-1].get("reader_options") if matching else None)
    run_stride, extra = run_opts.stride_s, dict(run_opts.extra)
    if reader_opts:  # given options replace the run's (a run's options are all or nothing)
        extra = dict(reader_opts)
    return DatasetSpec(dataset, Path(root), stride_s if stride_s is not None else run_stride, extra)


def choose_splits(
    reader: Reader, requested: Sequence[str] | None, default: Sequence[str] | None
) -> list[str]:
    """Requested splits (checked), else the default ones present, else every split."""
    present = reader.splits()
    if requested:
        unknown = [s for s in requested if s not in present]
        if unknown:
            raise ConfigError(
                f"the dataset has no split {', '.join(unknown)}", hint=f"splits: {', '.join(present)}"
            )
        return list(requested)
    chosen = [s for s in present if default is None or s in default]
    return chosen or list(present)


@dataclass
class WalkStats:
    frames: int = 0
    reader_issues: int = 0
    issues: list[str] = field(default_factory=list)  # the first few, for the summary

    def add_issue(self, text: str) -> None:
        self.reader_issues += 1
        if len(self.issues) < 20:
            self.issues.append(text)


def scenario_groups(
    reader: Reader, splits: Sequence[str], stats: WalkStats
) -> Iterator[tuple[str, list[Frame]]]:
    """Consecutive frames of one scenario, as ``(split/scenario_id, frames)``.

    Readers yield a scenario's frames together (WOD-E2E by sequence, CoVLA by clip); a frames-jsonl
    file that interleaves scenarios gives one group per run of consecutive frames. Holding one
    scenario at a time keeps memory flat, and CoVLA's decoded clip is still in memory when its
    images are written.
    """
    for split in splits:
        group: list[Frame] = []
        for item in reader.iter_frames(split):
            if isinstance(item, ReaderIssue):
                stats.add_issue(str(item))
                continue
            stats.frames += 1
            if group and _scenario(group[0]) != _scenario(item):
                yield _scenario(group[0]), group
                group = []
            group.append(item)
        if group:
            yield _scenario(group[0]), group


def _scenario(frame: Frame) -> str:
    return f"{frame.key.split}/{frame.key.scenario_id}"
