"""A new user's first hour (issue 26), through the CLI and offline (``HF_HUB_OFFLINE=1``, an empty
``HF_HOME``): a model that is not here is one line naming it, the dry run then bounds the text
tokens and says so, the README's first commands print no warning, and ``inspect sql`` errors say
SQL and list the public views only.

The commands that may reach for a model run in a subprocess, so that the hub's settings are read
from this environment when huggingface_hub is imported.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from poutine_label.cli.main import app
from poutine_label.export.selection import PAPER_CAPTION_SHARE, default_caption_share, select_scenario
from poutine_label.frames import FrameKey
from poutine_label.store import VIEWS

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text(encoding="utf-8")
UNCACHED = "poutine-label-tests/no-such-model"  # a hub id no empty cache holds
BOUND = "upper bound (UTF-8 bytes)"


def _bash_commands(block: str) -> list[list[str]]:
    """The ``poutine-label`` commands of a bash block, continuation lines joined, comments dropped."""
    joined = re.sub(r"\\\n\s*", " ", block)
    commands = [shlex.split(line, comments=True) for line in joined.splitlines()]
    return [argv for argv in commands if argv and argv[0] == "poutine-label"]


def _readme_block(containing: str) -> list[list[str]]:
    blocks = re.findall(r"```bash\n(.*?)```", README, re.S)
    return _bash_commands(next(b for b in blocks if containing in b))


def _offline(tmp_path: Path) -> dict[str, str]:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"), "NO_COLOR": "1"}
    env.update(COLUMNS="200", POUTINE_LABEL_CACHE=str(tmp_path / "cache"))
    for name in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE", "POUTINE_LABEL_DEBUG"):
        env.pop(name, None)
    return env


def _cli(tmp_path: Path, argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "poutine_label", *argv],
        env=_offline(tmp_path),
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )


def _messages(stderr: str) -> list[str]:
    """What a person reads on stderr: the lines that are not the progress log's JSON events."""
    return [line for line in stderr.splitlines() if line.strip() and not line.startswith("{")]


def _with_option(argv: list[str], option: str, value: str) -> list[str]:
    i = argv.index(option)
    return [*argv[: i + 1], value, *argv[i + 2 :]]


# --------------------------------------------------------------- a model that is not here


@pytest.mark.slow
def test_the_readme_dry_run_on_demo_data_offline_bounds_the_text_and_says_so(tmp_path):
    from poutine_label_wod_e2e.synthetic import write_wod_e2e_dataset

    (argv,) = _readme_block("--dry-run")
    assert "--model" in argv and "Qwen/Qwen2.5-VL-72B-Instruct" in argv
    root = tmp_path / "wod-e2e"
    write_wod_e2e_dataset(root)
    argv = _with_option(_with_option(argv, "--root", str(root)), "--store", str(tmp_path / "unused"))
    result = _cli(tmp_path, [*argv[1:], "--format", "json"])
    assert result.returncode == 0, result.stderr
    budget = json.loads(result.stdout)
    assert budget["frames"] > 0 and budget["text_tokens_counted"] == BOUND
    assert budget["text_tokens"] > 0 and budget["prompt_tokens"] > budget["image_tokens"]
    assert budget["estimate_counts_text"] and budget["gpu_hours"] > 0
    (line,) = _messages(result.stderr)  # one line: the bound, why, and how to count exactly
    assert line.startswith(f"text tokens are an {BOUND}: model 'Qwen/Qwen2.5-VL-72B-Instruct'")
    assert str(tmp_path / "hf" / "hub") in line and "HF_HUB_OFFLINE=1" in line
    assert "`hf download Qwen/Qwen2.5-VL-72B-Instruct`" in line
    assert not (tmp_path / "unused").exists()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("model", "says"),
    [
        (UNCACHED, "is not a local folder, and its files are not in the hub cache {cache}"),
        ("{tmp}/models/no-such-folder", "no such folder, and not a hub id"),
    ],
    ids=["uncached-hub-id", "missing-folder"],
)
def test_a_run_with_a_model_that_is_not_here_is_one_line_naming_it(demo_dataset, tmp_path, model, says):
    model = model.format(tmp=tmp_path)
    argv = ["run", "-d", "frames-jsonl", "--root", str(demo_dataset.root), "--store", str(tmp_path / "s")]
    result = _cli(tmp_path, [*argv, "--model", model, "--log-format", "json", "--format", "json"])
    assert result.returncode == 1, result.stderr
    error, next_step = _messages(result.stderr)
    assert error.startswith(f"error (model not available): model '{model}'")
    assert says.format(cache=tmp_path / "hf" / "hub") in error
    assert next_step.startswith("  next step: ") and "unexpected" not in result.stderr
    if model == UNCACHED:
        assert f"`hf download {UNCACHED}`" in next_step and "HF_HOME" in next_step


@pytest.mark.slow
@pytest.mark.parametrize("dry_run", [True, False], ids=["dry-run", "run"])
def test_the_root_is_checked_before_the_model(tmp_path, dry_run):
    argv = ["run", "-d", "frames-jsonl", "--root", str(tmp_path / "nowhere"), "--store", str(tmp_path / "s")]
    result = _cli(tmp_path, [*argv, "--model", UNCACHED, *(["--dry-run"] if dry_run else [])])
    assert result.returncode == 1
    assert (
        _messages(result.stderr)[0] == f"error (configuration): --root {tmp_path / 'nowhere'}: no such folder"
    )
    assert UNCACHED not in result.stderr and not (tmp_path / "s").exists()


def test_the_byte_bound_is_never_below_the_tokenizers_count(runner, demo_dataset, tiny_model_dir, tmp_path):
    base = ["run", "-d", "frames-jsonl", "--root", str(demo_dataset.root), "--store", str(tmp_path / "s")]
    base += ["--dry-run", "--format", "json"]
    exact = runner.invoke(app, [*base, "--model", str(tiny_model_dir)])
    bound = runner.invoke(app, base)
    assert exact.exit_code == bound.exit_code == 0, exact.output + bound.output
    exact_data, bound_data = json.loads(exact.stdout), json.loads(bound.stdout)
    assert exact_data["text_tokens_counted"] == f"tokenizer {tiny_model_dir}"
    assert bound_data["text_tokens_counted"] == BOUND and "upper bound" not in exact.stderr
    pairs = zip(exact_data["per_frame"], bound_data["per_frame"], strict=True)
    for e, b in pairs:
        assert e["key"] == b["key"] and e["image_tokens"] == b["image_tokens"]
        assert b["text_tokens"] >= e["text_tokens"] > 0
    assert bound_data["prompt_tokens"] >= exact_data["prompt_tokens"]


# --------------------------------------------------------------- the demo prints no warning


@pytest.mark.slow
def test_the_readme_first_commands_print_no_warning(runner, tmp_path, monkeypatch):
    """The README's first block as a newcomer types it, then the demo's own export line in a store
    that also holds another dataset's run."""
    monkeypatch.chdir(tmp_path)
    commands = _readme_block("poutine-label demo")
    assert [argv[1] for argv in commands] == ["demo", "run", "inspect", "export"]
    printed: list[str] = []
    for argv in commands:
        result = runner.invoke(app, argv[1:])
        assert result.exit_code == 0, (argv, result.output)
        assert "warning" not in result.stderr.lower(), (argv, result.stderr)
        if argv[1] == "demo":
            printed = result.stdout.splitlines()
        if argv[1] == "export":
            summary = json.loads(result.stdout)
            used = summary["datasets"]["frames-jsonl"]
            assert summary["warnings"] == [] and used["captions_used"] == used["captions_available"] > 0
    wod = ["run", "-d", "wod-e2e", "--root", "demo/data/wod-e2e", "--store", "demo/store"]
    other = runner.invoke(app, [*wod, "--engine", "placeholder", "--model", "placeholder"])
    assert other.exit_code == 0, other.output
    (export_line,) = [line for line in printed if line.startswith("poutine-label export sft")]
    result = runner.invoke(app, shlex.split(export_line)[1:])
    assert result.exit_code == 0, result.output
    assert "warning" not in result.stderr.lower(), result.stderr


def test_the_default_share_takes_every_caption_only_where_every_pool_frame_has_one():
    frames = [SimpleNamespace(key=FrameKey("ds", "train", "s", i)) for i in range(10)]
    every = {str(f.key) for f in frames}
    some = {str(f.key) for f in frames[::2]}
    assert default_caption_share(frames, every) == 1.0
    assert default_caption_share(frames, some) == PAPER_CAPTION_SHARE == 0.5
    whole = select_scenario("s", frames, every, fraction=1, caption_share=None, seed=0)
    assert sum(c.use_caption for c in whole) == 10 and whole.caption_share == 1.0
    half = select_scenario("s", frames, some, fraction=1, caption_share=None, seed=0)
    assert sum(c.use_caption for c in half) == 5 == sum(not c.use_caption for c in half)
    assert half.trajectory_at_captioned == 0 and half.caption_share == 0.5
    # a share given is kept, even where every frame has a caption
    given = select_scenario("s", frames, every, fraction=1, caption_share=0.5, seed=0)
    assert sum(c.use_caption for c in given) == 5 and given.trajectory_at_captioned == 5


# --------------------------------------------------------------- inspect sql errors


def test_an_sql_error_says_sql_and_lists_the_public_views_with_the_named_views_columns(runner, tmp_path):
    store = tmp_path / "store"
    assert runner.invoke(app, ["store", "init", "--store", str(store)]).exit_code == 0
    result = runner.invoke(app, ["inspect", "sql", "--store", str(store), "SELECT nope FROM captions"])
    assert result.exit_code == 1
    error, next_step = result.stderr.splitlines()
    assert error.startswith("error (SQL): Binder Error: ") and '"nope"' in error
    assert "error (error)" not in result.stderr and "_empty" not in result.stderr
    views, captions = next_step.removeprefix("  next step: ").split("; ")
    assert views == "the views: " + ", ".join(VIEWS)
    assert not any(view.startswith("_") for view in VIEWS)
    assert captions.startswith("captions has caption_id, frame_key, ") and "explanation" in captions
