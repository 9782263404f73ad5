"""Trainer recipes written beside the data: what every format's recipe shares.

Hand-written trainer commands drifted from the trainers four times, so each format writes its
recipe from the export it trains on (:meth:`FormatWriter.write_recipe`): the export's real paths,
length limits that cover this export's longest sample and prompt, each stage's output feeding the
next, a pip line that installs poutine-label beside the trainer, and the version the recipe was
checked against. ``python -m bench.trainer_smoke`` runs the recipes in a fresh environment per
trainer, with the versions of :data:`TRAINERS` (the one table the script, the README and the
recipes read): a version bump is one edit here followed by one run of the script.

A recipe covers every export of its format in the folder (the manifest lists them), so an SFT
and a GRPO export into one folder give one recipe with both stages.
"""

from __future__ import annotations

import json
import math
import pprint
import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from poutine_label import __version__
from poutine_label.budget import BYTE_BOUND
from poutine_label.export.formats.base import write_text_file
from poutine_label.export.lengths import TRAINED_MODEL


@dataclass(frozen=True)
class Trainer:
    """One trainer as its recipe names it: the pip requirement, the version checked and when."""

    title: str
    package: str
    version: str
    checked: str  # the date python -m bench.trainer_smoke last ran this version (YYYY-MM-DD)
    extras: tuple[str, ...] = ()  # what the recipe needs beside the trainer's own requirements

    @property
    def requirement(self) -> str:
        return f"{self.package}=={self.version}"

    def pip_line(self) -> str:
        """The install line of the recipe: the trainer, what it lacks, and poutine-label (its rewards)
        as this export's poutine-label was installed (:func:`poutine_label_requirement`)."""
        extras = " ".join(self.extras)
        return (
            f"pip install '{self.requirement}' {extras + ' ' if extras else ''}{poutine_label_requirement()}"
        )


def poutine_label_requirement() -> str:
    """How to install the poutine-label that wrote the recipe: ``-e DIR`` for a checkout installed
    editable (its folder, from the distribution's ``direct_url.json``, PEP 610), a quoted local
    folder or URL it was installed from, else ``poutine-label==VERSION``."""
    try:
        text = metadata.distribution("poutine-label").read_text("direct_url.json")
        direct = json.loads(text) if text else {}
    except (metadata.PackageNotFoundError, ValueError):
        direct = {}
    url = direct.get("url") if isinstance(direct, dict) else None
    if isinstance(url, str) and url.startswith("file://"):
        folder = shlex.quote(url.removeprefix("file://"))
        return f"-e {folder}" if (direct.get("dir_info") or {}).get("editable") else folder
    return f"'poutine-label=={__version__}'"


# The versions table (format -> trainer). Bump a version here, then run python -m bench.trainer_smoke.
TRAINERS: dict[str, Trainer] = {
    "trl": Trainer("TRL", "trl", "1.20.0", "2026-12-18"),
    "llamafactory": Trainer("LLaMA-Factory", "llamafactory", "0.9.5", "2026-12-18"),
    "swift": Trainer("ms-swift", "ms-swift", "4.6.0", "2026-12-18", ("qwen-vl-utils", "msgspec")),
    "verl": Trainer(
        "verl", "verl", "0.9.1", "2026-12-18", ("qwen-vl-utils", "msgspec", "uvicorn", "fastapi")
    ),
}
SAMPLE_LIMIT = 4096  # the least whole-sample limit a recipe sets (trainer defaults cut at 1024-2048)
PROMPT_LIMIT = 2048  # the least GRPO prompt limit
LIMIT_STEP = 512  # limits are rounded up to a multiple of this, above the longest figure
RUNS = "runs"  # each stage writes under EXPORT/runs/<trainer>-<task>


def limit_for(longest: int, least: int) -> int:
    """A limit that covers ``longest`` (never below ``least``)."""
    return max(least, math.ceil(longest / LIMIT_STEP) * LIMIT_STEP)


@dataclass(frozen=True)
class Limits:
    """The exports' longest figures and the limits a recipe sets from them."""

    longest_sample: int
    longest_prompt: int
    counted: str  # "tokenizer NAME" or "upper bound (UTF-8 bytes)"

    @property
    def exact(self) -> bool:
        return self.counted.startswith("tokenizer")

    @property
    def sample_limit(self) -> int:
        return limit_for(self.longest_sample, SAMPLE_LIMIT)

    @property
    def prompt_limit(self) -> int:
        return limit_for(self.longest_prompt, PROMPT_LIMIT)

    def comment(self) -> str:
        """Where the limits come from, said plainly (an upper bound is called one)."""
        how = (
            f"counted with the {self.counted}"
            if self.exact
            else "an UPPER BOUND (UTF-8 bytes; pass --tokenizer MODEL_DIR to export for the exact count)"
        )
        return (
            f"longest sample {self.longest_sample} tokens, longest prompt {self.longest_prompt} "
            f"({how}): sample limit {self.sample_limit}, prompt limit {self.prompt_limit}"
        )


@dataclass(frozen=True)
class RecipeInput:
    """What a recipe is written from: the export folder and its exports of one format."""

    out_dir: Path
    exports: tuple[Mapping[str, Any], ...]

    @property
    def export_dir(self) -> Path:
        return self.out_dir.resolve()

    def of_task(self, task: str) -> list[Mapping[str, Any]]:
        return [e for e in self.exports if e.get("task") == task]

    def sft_files(self) -> list[str]:
        return [f for e in self.of_task("sft") for f in e["files"][:1]]

    def sft_names(self) -> list[str]:
        return [str(e["name"]) for e in self.of_task("sft")]

    def grpo_files(self, split: str) -> list[str]:
        return [e["files"][split] for e in self.of_task("grpo") if split in e["files"]]

    def reward_file(self) -> str | None:
        found = [e["files"]["reward"] for e in self.of_task("grpo") if "reward" in e["files"]]
        return found[0] if found else None

    def limits(self) -> Limits:
        lengths = [e["lengths"] for e in self.exports]
        counted = {str(n["text_tokens"]) for n in lengths}
        return Limits(
            max(int(n["longest_sample_tokens"]) for n in lengths),
            max(int(n["longest_prompt_tokens"]) for n in lengths),
            counted.pop() if len(counted) == 1 else BYTE_BOUND,
        )

    def base_model(self) -> str:
        """The model the first stage trains: the tokenizer folder the export counted with, if it is
        a model folder (the model to be trained), else the paper's base model on the hub."""
        for e in self.exports:
            name = e["lengths"].get("tokenizer")
            if name and (Path(name) / "config.json").is_file():
                return str(Path(name).resolve())
        return TRAINED_MODEL

    def run_dir(self, trainer: str, task: str) -> Path:
        return self.export_dir / RUNS / f"{trainer}-{task}"

    def path(self, name: str) -> str:
        return str(self.export_dir / name)


def header(trainer: Trainer, usage: str, limits: Limits, comment: str = "#") -> str:
    """The lines every recipe starts with: what wrote it, the version checked, the install line."""
    lines = [
        f"{trainer.title} {trainer.version} recipe, written by poutine-label export "
        f"(checked against {trainer.title} {trainer.version} on {trainer.checked} by python -m bench.trainer_smoke)",
        f"install (its own virtual environment): {trainer.pip_line()}",
        f"run: {usage}",
        limits.comment(),
    ]
    return "".join(f"{comment} {line}\n" for line in lines)


def write_recipe(out_dir: Path, file_name: str, text: str, **settings: Any) -> dict[str, Any]:
    """Write a recipe; the summary's ``recipe`` entry (its file and the limits it sets)."""
    write_text_file(Path(out_dir) / file_name, text)
    return {"file": file_name, **settings}


def exports_of(out_dir: Path, exports: Sequence[Mapping[str, Any]]) -> RecipeInput:
    return RecipeInput(Path(out_dir), tuple(exports))


def py_literal(value: Any) -> str:
    """A Python literal of plain data (the TRL recipe's settings)."""
    return pprint.pformat(value, sort_dicts=False, width=100)


def shell_recipe(trainer: Trainer, inp: RecipeInput, file_name: str, stages: Mapping[str, str]) -> str:
    """A bash recipe: ``bash FILE STAGE [trainer arguments ...]``, the arguments appended to the
    stage's command (the trainer's own override syntax). ``stages`` maps a stage to its lines."""
    usage = f"bash {inp.path(file_name)} {'|'.join(stages)} [ARGS ...]"
    text = "#!/usr/bin/env bash\n" + header(trainer, usage, inp.limits())
    text += f"set -euo pipefail\ncd {shlex.quote(str(inp.export_dir))}  # relative image paths resolve from here\n"
    text += 'stage=${1:-}\nshift || true\ncase "$stage" in\n'
    for stage, body in stages.items():
        text += f"{stage})\n{body.rstrip()}\n  ;;\n"
    text += f'*)\n  echo "usage: {usage}" >&2\n  exit 2\n  ;;\nesac\n'
    return text


def command_lines(*lines: str) -> str:
    """A command, one option a line, ending in the stage's extra arguments (``"$@"``)."""
    return "  " + " \\\n    ".join([*lines, '"$@"']) + "\n"


def option(flag: str, *values: Any) -> str:
    """``--flag value ...`` (or ``key=value`` when ``flag`` ends in ``=``), shell-quoted."""
    quoted = " ".join(shlex.quote(str(v)) for v in values)
    return f"{flag}{quoted}" if flag.endswith("=") else f"{flag} {quoted}".rstrip()


def latest(pattern: str, what: str, before: str) -> str:
    """Bash lines that set MODEL (unless the caller did) to the newest folder matching ``pattern``,
    or stop with the fix."""
    return (
        f"  MODEL=${{MODEL:-$(ls -td {pattern} 2>/dev/null | head -n 1 || true)}}\n"
        f'  [ -n "$MODEL" ] || {{ echo "no {what} ({pattern}): run {before} first, or set MODEL" >&2; exit 1; }}\n'
    )
