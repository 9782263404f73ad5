"""The options of ``run`` are declared once (``pipeline/options.py:RunOptions``): its Typer
parameters, the :class:`RunConfig` and the run record's ``config`` all come from that declaration."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
import typer

from poutine_label.cli.main import app
from poutine_label.errors import ConfigError
from poutine_label.pipeline.config import ExecutorName, RunConfig
from poutine_label.pipeline.options import Group, RunOptions, declared_options
from poutine_label.store import CaptionStore

OPTIONS = declared_options(RunOptions)


def _run_command() -> Any:
    return typer.main.get_command(app).commands["run"]  # type: ignore[attr-defined]


def _lookup(data: dict[str, Any], path: str) -> Any:
    """``data["a"]["b"]`` for ``path`` ``a.b``; a KeyError when a key is missing."""
    for key in path.split("."):
        data = data[key]
    return data


def test_the_typer_parameters_of_run_are_exactly_the_declared_options():
    params = {p.name: p for p in _run_command().params}
    assert list(params) == [o.name for o in OPTIONS]
    for spec in OPTIONS:
        param = params[spec.name]
        assert tuple(param.opts + param.secondary_opts) == spec.flags, spec.name
        assert param.help == spec.help and param.required == spec.required, spec.name
        if not spec.required and not param.multiple:
            assert param.default == spec.default, spec.name
    assert {o.group for o in OPTIONS} == set(Group)
    ray_only = [o.name for o in OPTIONS if o.help.startswith("ray:")]
    assert ray_only and all(o.group is Group.executor for o in OPTIONS if o.name in ray_only)
    assert next(o for o in OPTIONS if o.name == "endpoint").group is Group.engine


def test_every_declared_option_is_in_run_help_under_its_group(runner):
    result = runner.invoke(app, ["run", "--help"])
    assert result.exit_code == 0, result.output
    for spec in OPTIONS:
        assert spec.flags[0] in result.output, spec.flags[0]
    for group in Group:
        assert f"─ {group.value} ─" in result.output, group  # rich's help panels


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--executor", "spark"),
        ("--log-format", "xml"),
        ("--redo", "everything"),
        ("--format", "yaml"),
        ("--top-p", "1.5"),
        ("--workers", "-1"),
    ],
)
def test_a_bad_closed_choice_or_bound_is_a_usage_error_naming_the_option(runner, tmp_path, flag, value):
    args = ["run", "-d", "frames-jsonl", "--root", str(tmp_path), "--store", str(tmp_path / "s"), flag, value]
    result = runner.invoke(app, [*args, "-m", "m"])
    assert result.exit_code == 2, result.output
    assert f"Invalid value for '{flag}'" in result.output and "Usage:" in result.output
    assert not (tmp_path / "s").exists()


def test_every_recorded_option_reaches_the_run_record(runner, demo_dataset, tmp_path):
    """A real run (the model-free engine): each declared option that is not the command's alone
    lands under its declared key of the record's ``config``, with the value given."""
    store = tmp_path / "store"
    args = [
        "run", "-d", "frames-jsonl", "--root", str(demo_dataset.root), "--store", str(store),
        "-e", "placeholder", "-m", "placeholder", "--split", "train",
        "--limit", "2", "--stride-s", "1.5", "--strict", "--redo", "failed",
        "--engine-opt", "explanation=hi", "--max-in-flight", "3", "--max-attempts", "2",
        "--current-front-pixels", "256x256", "--other-max-size", "128x96", "--max-image-pixels", "9000000",
        "--temperature", "0.25", "--top-p", "0.5", "--max-tokens", "400", "--seed", "7",
        "--shard", "0/1", "--workers", "0", "--queue-size", "8", "--grace-s", "5",
        "--flush-rows", "16", "--flush-seconds", "2", "--log-format", "text", "--format", "json",
    ]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    [record] = CaptionStore.open(store).run_records()
    config = record["config"]
    expected = {
        "model_revision": None, "split": "train", "limit": 2, "reader_options.stride_s": 1.5,
        "strict": True, "redo": ["failed"], "engine_options": {"explanation": "hi"},
        "max_in_flight": 3, "retry.max_attempts": 2, "image_policy.current_front.max_pixels": 65536,
        "image_policy.other_max": [128, 96], "reader_options.max_image_pixels": 9000000,
        "sampling.temperature": 0.25, "sampling.top_p": 0.5, "sampling.max_tokens": 400, "sampling.seed": 7,
        "shard": {"index": 0, "count": 1}, "workers": 0, "queue_size": 8, "grace_s": 5.0,
        "flush_rows": 16, "flush_seconds": 2.0, "executor": "local", "engine": "placeholder",
        "model": "placeholder", "dataset": "frames-jsonl", "root": str(demo_dataset.root), "store": str(store),
    }  # fmt: skip
    for spec in OPTIONS:
        if spec.record is None or spec.help.startswith("ray:"):
            continue
        _lookup(config, spec.record)  # present (frames-jsonl takes no --reader-opt: see the round trip)
    for path, value in expected.items():
        assert _lookup(config, path) == value, path
    # the options without a record key are the command's alone: how it shows, and the dry run
    assert {o.group for o in OPTIONS if o.record is None} == {Group.output, Group.dry_run}


def test_the_ray_options_are_recorded_for_a_ray_run_only(tmp_path):
    base = {"dataset": "frames-jsonl", "root": tmp_path, "store": tmp_path / "s", "model": "m"}
    ray = RunOptions(
        **base, executor=ExecutorName.ray, engine_actors=3, ray_address="auto", gpus_per_actor=0.5
    )
    recorded = ray.config().to_json()
    ray_only = [o for o in OPTIONS if o.help.startswith("ray:")]
    assert len(ray_only) == 6
    for spec in ray_only:
        assert spec.record in recorded, spec.name
    assert (recorded["engine_actors"], recorded["ray_address"], recorded["gpus_per_actor"]) == (
        3,
        "auto",
        0.5,
    )
    local = RunOptions(**base).config().to_json()
    assert not any(spec.record in local for spec in ray_only)


def test_the_declaration_round_trips_through_run_config_and_its_json(tmp_path):
    options = RunOptions(
        dataset="frames-jsonl",
        root=tmp_path / "data",
        store=tmp_path / "store",
        model="org/m",
        engine="openai",
        endpoint=["http://a:8000/v1", "http://b:8000/v1"],
        engine_opt=["max_retries=1"],
        redo=["flagged"],  # type: ignore[list-item]  # a plain string, as a caller from Python writes it
        executor="ray",  # type: ignore[arg-type]
        shard="1/4",
        top_p=0.9,
        model_revision="v2",
        reader_opt=["camera=front"],
    )
    config = options.config()
    assert isinstance(config, RunConfig)
    assert config.executor == "ray" and config.executor is ExecutorName.ray
    assert config.redo == frozenset({"flagged"}) and config.shard.index == 1 and config.shard.count == 4
    assert config.engine_options == {"max_retries": "1", "endpoints": "http://a:8000/v1,http://b:8000/v1"}
    assert config.sampling.top_p == 0.9 and config.sampling.max_tokens > 0  # the schema's bound
    data = json.loads(json.dumps(config.to_json()))
    assert data == config.to_json()  # plain JSON (enums and paths as strings)
    assert data["root"] == str(tmp_path / "data") and data["executor"] == "ray"
    assert data["model_revision"] == "v2" and data["reader_options"]["camera"] == "front"
    copied = [o for o in OPTIONS if o.record == o.name]
    assert {o.name for o in copied} <= set(data)
    # a RunConfig built from Python (no declaration) writes the same keys
    direct = RunConfig(
        dataset="frames-jsonl", root=tmp_path / "data", store=tmp_path / "store", executor="ray"
    )
    assert set(direct.to_json()) == set(data)


def test_the_library_checks_the_declared_bounds_and_the_model(tmp_path: Path):
    base = {"dataset": "frames-jsonl", "root": tmp_path, "store": tmp_path / "s"}
    with pytest.raises(ConfigError, match=re.escape("--top-p must be in 0.0 .. 1.0")):
        RunOptions(**base, top_p=2.0)
    with pytest.raises(ConfigError, match="--model is required"):
        RunOptions(**base).config()
    with pytest.raises(ConfigError, match="--endpoint and --engine-opt endpoints="):
        RunOptions(**base, model="m", endpoint=["http://a"], engine_opt=["endpoints=http://b"]).config()
