"""Front images for the report, re-read from the dataset a caption came from.

A caption's ``run_id`` names a run record, whose configuration names the reader and root the run
read (``--dataset`` / ``--root`` override them when the data moved). The reader re-opens the image
by the ``ref`` its view carried (``Reader.resolve_image``), decoded straight to the report's size
and embedded as a JPEG data URI, so the report is one self-contained file.

Anything that fails (no run record, the dataset gone, an image that does not decode) is a reason,
never an exception: the report still renders, with a placeholder and the reason.
"""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import duckdb

from poutine_label.audit.figures import front_image
from poutine_label.images import Resize
from poutine_label.plugins import Reader, ReaderOptions, open_reader
from poutine_label.store import CaptionStore

REPORT_IMAGE_SIZE = (640, 400)
JPEG_QUALITY = 80


@dataclass(frozen=True)
class EmbeddedImage:
    data_uri: str | None  # None: a placeholder is drawn
    width: int  # displayed size
    height: int
    reason: str | None = None


class ReportImages:
    """Resolves and embeds the current front image of captions; one reader per dataset and root."""

    def __init__(
        self,
        store: CaptionStore,
        root: Path | None = None,
        dataset: str | None = None,
        max_size: tuple[int, int] = REPORT_IMAGE_SIZE,
    ) -> None:
        self.root_override = root
        self.dataset_override = dataset
        self.max_size = max_size
        self.runs = _run_configs(store)
        self._readers: dict[tuple[str, str], Reader | str] = {}
        self.missing: dict[str, int] = {}  # reason -> count

    def _reader(self, run_id: str) -> Reader | str:
        config = self.runs.get(run_id, {})
        dataset = self.dataset_override or config.get("dataset")
        root = str(self.root_override) if self.root_override else config.get("root")
        if not (
            isinstance(dataset, str) and isinstance(root, str) and dataset and root
        ):  # a record from outside
            return f"run {run_id} has no dataset record (pass --dataset and --root)"
        key = (dataset, root)
        if key not in self._readers:
            try:
                self._readers[key] = open_reader(
                    dataset, Path(root), ReaderOptions.from_json(config.get("reader_options"))
                )
            except Exception as exc:  # the dataset moved or is not mounted here
                self._readers[key] = f"dataset {dataset} at {root} unavailable: {_reason(exc)}"
        return self._readers[key]

    def embed(self, caption: dict[str, Any]) -> EmbeddedImage:
        img_entry = front_image(caption)
        if img_entry is None:
            return self._missing(None, "the caption has no current front view")
        fit = Resize("fit", *self.max_size)
        size = fit.output_size(int(img_entry["native_width"]), int(img_entry["native_height"]))
        reader = self._reader(caption["run_id"])
        if isinstance(reader, str):
            return self._missing(size, reader)
        try:
            img = reader.resolve_image(img_entry["ref"]).load(fit)
        except Exception as exc:
            return self._missing(size, f"image {img_entry['ref']} unreadable: {_reason(exc)}")
        buf = io.BytesIO()
        img.convert("RGB").save(buf, format="JPEG", quality=JPEG_QUALITY)
        uri = "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")
        return EmbeddedImage(uri, img.width, img.height)

    def _missing(self, size: tuple[int, int] | None, reason: str) -> EmbeddedImage:
        self.missing[reason] = self.missing.get(reason, 0) + 1
        width, height = size or self.max_size
        return EmbeddedImage(None, width, height, reason)


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _run_configs(store: CaptionStore) -> dict[str, dict[str, Any]]:
    try:
        rows = store.connect().execute("SELECT run_id, config FROM runs").fetchall()
    except duckdb.Error:  # no run records (the empty stub view has no config column)
        return {}
    return {run_id: config for run_id, config in rows if isinstance(config, dict)}
