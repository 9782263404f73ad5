"""The recipes ``export`` writes beside the data (no trainer installed: the files, their paths,
their limits and the chaining of stages; ``python -m bench.trainer_smoke`` runs them)."""

from __future__ import annotations

import ast
import re
import shlex
import subprocess
from pathlib import Path

import pytest
from export_fixtures import export, wod_dataset, wod_store

from bench.trainer_probe import recipe_settings
from bench.trainer_smoke import OVERRIDES, PROBED, RECIPES, TASKS
from poutine_label.export.formats import WRITERS
from poutine_label.export.formats.recipes import (
    PROMPT_LIMIT,
    SAMPLE_LIMIT,
    TRAINERS,
    limit_for,
    poutine_label_requirement,
)

REPO = Path(__file__).parent.parent


def _export_both(out: Path, fmt: str, factory, *tokenizer: str) -> list[dict]:
    sft = export(
        "sft",
        "--store",
        str(wod_store(factory)),
        "--out",
        str(out),
        "-f",
        fmt,
        "--name",
        "wod_sft",
        *tokenizer,
    )
    if "grpo" not in WRITERS[fmt].tasks:
        return [sft]
    root = str(wod_dataset(factory).root)
    return [
        sft,
        export(
            "grpo",
            "-d",
            "wod-e2e",
            "--root",
            root,
            "--out",
            str(out),
            "-f",
            fmt,
            "--held-out",
            "2",
            *tokenizer,
        ),
    ]


@pytest.fixture(scope="module", params=sorted(RECIPES))
def exported(request, tmp_path_factory, tiny_model_dir):
    fmt = request.param
    out = tmp_path_factory.mktemp(f"recipe-{fmt}")
    summaries = _export_both(out, fmt, tmp_path_factory, "--tokenizer", str(tiny_model_dir))
    return fmt, out, summaries


def _absolute_paths(text: str, out: Path) -> set[str]:
    return set(re.findall(rf"{re.escape(str(out.resolve()))}[^\s'\",\]\)]*", text))


def test_every_export_writes_its_recipe_and_the_recipe_covers_every_export_of_the_folder(exported):
    fmt, out, summaries = exported
    recipe = out / RECIPES[fmt]
    assert all(s["recipe"]["file"] == recipe.name for s in summaries) and recipe.is_file()
    text = recipe.read_text()
    for s in summaries:
        files = s["files"] if isinstance(s["files"], list) else list(s["files"].values())
        data = [f for f in files if f != "dataset_info.json"]
        if fmt == "llamafactory":  # by its dataset_info.json entry
            data = [f'dataset: "{s["name"]}"']
        assert all(f in text for f in data), (data, fmt)  # both stages' data, by name
    runs = out.resolve() / "runs"
    for path in _absolute_paths(text, out):  # every path it names exists, but the stages' outputs
        assert Path(path).exists() or Path(path).is_relative_to(runs), path
    version = TRAINERS[fmt]
    assert f"{version.title} {version.version}" in text and f"'{version.requirement}'" in text
    # the rewards and the recipe import poutine-label: installed as this one was
    assert re.search(r"pip install .* " + re.escape(poutine_label_requirement()) + "\n", text)


def test_the_recipe_installs_poutine_label_as_it_was_installed():
    """An editable checkout (as here, and in CI) is ``-e`` its folder, the folder this package is in."""
    import poutine_label

    line = poutine_label_requirement()
    assert line.startswith("-e ")
    assert Path(shlex.split(line)[1]).resolve() == Path(poutine_label.__file__).resolve().parents[1]


def _limits(fmt: str, text: str) -> tuple[list[int], list[int]]:
    """The sample and prompt limits a recipe sets."""
    patterns = {
        "trl": (r"'max_length': (\d+)", None),
        "llamafactory": (r"cutoff_len: (\d+)", None),
        "swift": (r"(?s)swift sft .*?--max_length (\d+)", r"(?s)swift rlhf .*?--max_length (\d+)"),
        "verl": (r"data\.max_length=(\d+)", r"data\.max_prompt_length=(\d+)"),
    }[fmt]
    return [[int(n) for n in re.findall(p, text)] if p else [] for p in patterns]  # type: ignore[return-value]


def test_the_limits_cover_the_longest_sample_and_prompt_the_export_counted(exported):
    fmt, out, summaries = exported
    text = (out / RECIPES[fmt]).read_text()
    sample_limits, prompt_limits = _limits(fmt, text)
    assert sample_limits
    longest_sample = max(s["lengths"]["longest_sample_tokens"] for s in summaries)
    longest_prompt = max(s["lengths"]["longest_prompt_tokens"] for s in summaries)
    assert min(sample_limits) >= longest_sample > 0
    if "grpo" in WRITERS[fmt].tasks and fmt != "trl":  # TRL 1.20's GRPO has no prompt limit
        assert prompt_limits and min(prompt_limits) >= longest_prompt > 0
    assert all(s["lengths"]["text_tokens"].startswith("tokenizer ") for s in summaries)
    assert "counted with the tokenizer" in text and "UPPER BOUND" not in text


def test_without_a_tokenizer_the_recipe_says_upper_bound_and_its_limits_cover_the_bound(tmp_path_factory):
    out = tmp_path_factory.mktemp("recipe-bound")
    summaries = _export_both(out, "swift", tmp_path_factory)
    text = (out / "swift_train.sh").read_text()
    assert "UPPER BOUND" in text and all(s["lengths"]["tokenizer"] is None for s in summaries)
    sample_limits, prompt_limits = _limits("swift", text)
    assert min(sample_limits) >= max(s["lengths"]["longest_sample_tokens"] for s in summaries)
    assert min(prompt_limits) >= max(s["lengths"]["longest_prompt_tokens"] for s in summaries)
    assert "--model Qwen/Qwen2.5-VL-3B-Instruct" in text  # no model folder given: the paper's base


def test_a_limit_covers_any_figure_and_never_drops_below_the_least():
    assert limit_for(10, SAMPLE_LIMIT) == SAMPLE_LIMIT and limit_for(10, PROMPT_LIMIT) == PROMPT_LIMIT
    for longest in (4096, 4097, 4798, 9000):
        assert limit_for(longest, SAMPLE_LIMIT) >= longest
    assert limit_for(4798, SAMPLE_LIMIT) == 5120


def test_the_export_prints_no_figure_above_the_limit_its_recipe_sets(runner, tmp_path_factory):
    from poutine_label.cli.main import app

    out = tmp_path_factory.mktemp("recipe-printed")
    root = str(wod_dataset(tmp_path_factory).root)
    result = runner.invoke(
        app, ["export", "grpo", "-d", "wod-e2e", "--root", root, "--out", str(out), "-f", "verl"]
    )
    assert result.exit_code == 0, result.output
    printed = [int(n) for n in re.findall(r"longest prompt (\d+)", result.stderr)]
    limit = re.search(r"data\.max_prompt_length=(\d+)", (out / "verl_train.sh").read_text())
    assert printed and limit and max(printed) <= int(limit.group(1))
    assert (
        "recipe verl_train.sh: sample limit" in result.stderr
        and f"prompt limit {limit.group(1)}" in result.stderr
    )


def test_each_stage_starts_from_the_previous_stages_output(exported):
    fmt, out, _ = exported
    text = (out / RECIPES[fmt]).read_text()
    runs = out.resolve() / "runs"
    if fmt == "trl":
        tree = ast.parse(text)
        values = {
            t.id: ast.literal_eval(n.value)
            for n in tree.body
            if isinstance(n, ast.Assign)
            for t in n.targets
            if isinstance(t, ast.Name) and t.id in ("SFT", "GRPO")
        }
        assert values["GRPO"]["model"] == values["SFT"]["output_dir"] == str(runs / "trl-sft")
        assert 'trainer.save_model(args["output_dir"])' in text
    elif fmt == "swift":
        assert f"--output_dir {runs / 'swift-sft'}" in text
        assert f"ls -td {runs / 'swift-sft'}/checkpoint-*" in text and '--model "$MODEL"' in text
        assert text.count("--model_type qwen2_5_vl") == text.count("--template qwen2_5_vl") == 2
    elif fmt == "verl":
        assert f"trainer.default_local_dir={runs / 'verl-sft'}" in text and "hf_model" in text
        assert f"{runs / 'verl-sft'}/global_step_*/huggingface" in text
        assert 'actor_rollout_ref.model.path="$MODEL"' in text
    else:
        assert f'output_dir: "{runs / "llamafactory-sft"}"' in text
        assert 'dataset: "wod_sft"' in text and f'dataset_dir: "{out.resolve()}"' in text


def test_the_recipes_parse_as_their_language(exported):
    fmt, out, _ = exported
    recipe = out / RECIPES[fmt]
    if fmt == "trl":
        compile(recipe.read_text(), str(recipe), "exec")
    elif fmt == "llamafactory":
        yaml = pytest.importorskip("yaml")
        settings = yaml.safe_load(recipe.read_text())
        assert isinstance(settings["learning_rate"], float) and settings["cutoff_len"] >= 4096
    else:
        assert subprocess.run(["bash", "-n", str(recipe)]).returncode == 0
        usage = subprocess.run(["bash", str(recipe)], capture_output=True, text=True)
        assert usage.returncode == 2 and "usage: bash" in usage.stderr


def test_the_probe_reads_verls_data_settings_from_the_recipe(tmp_path_factory, tiny_model_dir):
    out = tmp_path_factory.mktemp("recipe-verl-probe")
    _export_both(out, "verl", tmp_path_factory, "--tokenizer", str(tiny_model_dir))
    grpo = recipe_settings(out / "verl_train.sh", "grpo", "data")
    sft = recipe_settings(out / "verl_train.sh", "sft", "data")
    assert grpo["prompt_key"] == "prompt" and grpo["filter_overlong_prompts"] == "True"
    assert Path(grpo["train_files"]).is_file() and Path(sft["train_files"]).is_file()
    assert sft["messages_key"] == "messages" and "max_prompt_length" not in sft


def test_the_smoke_script_overrides_only_steps_precision_device_model_and_batches():
    allowed = re.compile(
        r"^-*(model|model_name_or_path|max_steps|bf16|use_cpu|torch_dtype|per_device_train_batch_size|"
        r"num_generations|max_completion_length|save_strategy|report_to|overwrite_output_dir)\b"
    )
    for (trainer, task), args in OVERRIDES.items():
        assert task in TASKS[trainer] and (trainer, task) not in PROBED
        flags = [a for a in args if a.startswith("-") or "=" in a]
        assert flags and all(allowed.match(a) for a in flags), (trainer, task, flags)
    assert {k for k in TASKS} == set(TRAINERS) == set(RECIPES)
    trained = set(OVERRIDES) | PROBED
    assert trained == {(t, task) for t, tasks in TASKS.items() for task in tasks}


def test_the_readme_and_the_trainers_guide_name_the_versions_of_the_table():
    readme = (REPO / "README.md").read_text()
    guide = (REPO / "docs" / "trainers.md").read_text()
    for trainer in TRAINERS.values():
        row = f"| {trainer.title} | `{trainer.requirement}` | {trainer.checked} |"
        assert row in guide, row
    assert "python -m bench.trainer_smoke" in guide and "poutine_label/export/formats/recipes.py" in guide
    assert "docs/trainers.md" in readme and "recipe" in readme
    for text in (readme, guide):  # no hand-written commands left to drift
        assert "swift sft --model" not in text and "SFTTrainer(model=" not in text
        assert "transformers==5.9.0" not in text
    assert shlex.split("python -m bench.trainer_smoke")[0] == "python"
