"""Trainer formats: each module turns neutral samples into one trainer's records and files.

==============  =====  ====  =======================================================================
format          SFT    GRPO  file
==============  =====  ====  =======================================================================
``swift``       yes    yes   ``NAME.jsonl``: messages + images (+ ``rfs_*`` columns for GRPO)
``llamafactory`` yes   no    ``NAME.json`` (sharegpt) + an entry in ``dataset_info.json``
``trl``         yes    yes   ``NAME.trl.parquet``: typed blocks, images embedded
``verl``        yes    yes   ``NAME.verl.parquet``: RL rows (prompt, reward_model, extra_info) or SFT
==============  =====  ====  =======================================================================
"""

from __future__ import annotations

from poutine_label.errors import ConfigError
from poutine_label.export.formats.base import FormatWriter, typed_blocks, typed_messages
from poutine_label.export.formats.llamafactory import LlamaFactoryWriter
from poutine_label.export.formats.swift import SwiftWriter
from poutine_label.export.formats.trl import TrlWriter
from poutine_label.export.formats.verl import VerlWriter

WRITERS: dict[str, type[FormatWriter]] = {
    w.name: w for w in (SwiftWriter, LlamaFactoryWriter, TrlWriter, VerlWriter)
}

__all__ = ["WRITERS", "FormatWriter", "typed_blocks", "typed_messages", "writer_class"]


def writer_class(name: str, task: str) -> type[FormatWriter]:
    cls = WRITERS.get(name)
    if cls is None:
        raise ConfigError(f"no export format {name!r}", hint=f"formats: {', '.join(WRITERS)}")
    if task not in cls.tasks:
        other = [n for n, w in WRITERS.items() if task in w.tasks]
        hint = f"formats for {task}: {', '.join(other)}"
        if task in cls.missing_tasks:
            hint = f"{cls.missing_tasks[task]}; {hint}"
        raise ConfigError(f"the {name} format does not take {task} samples", hint=hint)
    return cls
