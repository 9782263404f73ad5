"""``--model-revision`` is the revision the engine loads, and the one the caption identity names.

It fills the engine's ``revision`` option (vllm's engine arguments, transformers' ``from_pretrained``,
the openai engine's unverified record); ``--engine-opt revision=`` alone becomes the run's revision;
the two, different, are one ConfigError before the store exists.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from poutine_label.cli.main import app
from poutine_label.errors import ConfigError
from poutine_label.identity import model_identity
from poutine_label.pipeline.runner import CaptionRun, RunConfig, resolve_revision
from poutine_label.plugins import Engine, EngineConfig, GenerationRequest, GenerationResult
from poutine_label.plugins.engines.openai_engine import OpenAIEngine
from poutine_label.plugins.engines.vllm_engine import VllmOptions


class NoRevisionEngine(Engine):
    """An engine with no ``revision`` option (the default ``Options`` take none)."""

    def generate(self, requests: list[GenerationRequest]) -> list[GenerationResult]:
        raise AssertionError("never asked")


def _config(tmp_path: Path, **kwargs: Any) -> RunConfig:
    kwargs.setdefault("engine", "transformers")
    kwargs.setdefault("model", "org/some-model")
    return RunConfig(dataset="frames-jsonl", root=tmp_path / "root", store=tmp_path / "store", **kwargs)


def test_the_model_revision_fills_the_engine_option_and_names_the_identity(tmp_path: Path) -> None:
    config = resolve_revision(_config(tmp_path, model_revision="v1.2", engine_options={"device": "cpu"}))
    assert config.engine_options == {"device": "cpu", "revision": "v1.2"}
    assert config.model_revision == "v1.2"
    assert resolve_revision(config) == config  # idempotent (the Ray actors resolve it again)
    run = CaptionRun(_config(tmp_path, model_revision="v1.2"))
    assert (
        run.model
        == model_identity("org/some-model", "v1.2")
        == {"name": "org/some-model", "revision": "v1.2"}
    )
    assert run.config.to_json()["engine_options"]["revision"] == "v1.2"


def test_an_engine_option_alone_is_the_runs_revision(tmp_path: Path) -> None:
    run = CaptionRun(_config(tmp_path, engine_options={"revision": "refs/pr/7"}))
    assert run.config.model_revision == "refs/pr/7"
    assert run.model["revision"] == "refs/pr/7"  # before: "default", though refs/pr/7 answered
    same = resolve_revision(_config(tmp_path, model_revision="abc", engine_options={"revision": "abc"}))
    assert same.model_revision == same.engine_options["revision"] == "abc"
    assert resolve_revision(_config(tmp_path)) == _config(tmp_path)  # no revision: unchanged


def test_two_different_revisions_are_one_error_before_the_store(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        CaptionRun(_config(tmp_path, model_revision="main", engine_options={"revision": "v2"}))
    message = str(info.value)
    assert "--model-revision main" in message and "--engine-opt revision=v2" in message
    assert "\n" not in message
    assert not (tmp_path / "store").exists()


def test_an_engine_that_cannot_load_a_revision_refuses_it(tmp_path: Path) -> None:
    engine = NoRevisionEngine(EngineConfig("some-model"))
    with pytest.raises(ConfigError, match="engine 'norev' cannot load a chosen revision"):
        CaptionRun(_config(tmp_path, engine="norev", model_revision="v1"), engine=engine)
    assert CaptionRun(_config(tmp_path, engine="norev"), engine=engine).model["revision"] == "default"


def test_a_given_engine_counts_with_the_revision_it_was_built_with(tmp_path: Path) -> None:
    engine = OpenAIEngine(
        EngineConfig("served", {"endpoints": "http://127.0.0.1:9/v1", "revision": "built-with"})
    )
    with pytest.raises(ConfigError, match="--engine-opt revision=built-with"):
        CaptionRun(_config(tmp_path, engine="openai", model_revision="other"), engine=engine)
    run = CaptionRun(_config(tmp_path, engine="openai"), engine=engine)
    assert run.model["revision"] == "built-with"


def test_vllm_engine_arguments_carry_the_revision(tmp_path: Path) -> None:
    config = resolve_revision(_config(tmp_path, engine="vllm", model_revision="0123abcd"))
    options = VllmOptions.parse(config.engine_options)
    assert options.llm_kwargs("org/some-model", images_per_prompt=3)["revision"] == "0123abcd"
    plain = VllmOptions.parse(_config(tmp_path, engine="vllm").engine_options)
    assert "revision" not in plain.llm_kwargs("org/some-model", images_per_prompt=3)


def test_openai_records_the_revision_as_unverified(tmp_path: Path) -> None:
    config = resolve_revision(
        _config(
            tmp_path,
            engine="openai",
            model_revision="v3",
            engine_options={"endpoints": "http://127.0.0.1:9/v1"},
        )
    )
    info = OpenAIEngine(EngineConfig(config.model, config.engine_options)).info()
    assert info["revision"] == "v3" and info["revision_verified"] is False
    bare = OpenAIEngine(EngineConfig("m", {"endpoints": "http://127.0.0.1:9/v1"})).info()
    assert "revision" not in bare and "revision_verified" not in bare


def test_the_cli_names_both_revisions_in_one_line(runner, demo_dataset, tmp_path: Path) -> None:
    store = tmp_path / "store"
    result = runner.invoke(
        app,
        [
            "run",
            "-d",
            "frames-jsonl",
            "--root",
            str(demo_dataset.root),
            "--store",
            str(store),
            "-m",
            "org/some-model",
            "--model-revision",
            "main",
            "--engine-opt",
            "revision=v2",
        ],
    )
    assert result.exit_code != 0
    first = result.stderr.strip().splitlines()[0]
    assert "--model-revision main" in first and "--engine-opt revision=v2" in first
    assert "Traceback" not in result.output
    assert not store.exists()


def test_the_revision_reaches_from_pretrained(tmp_path: Path, tiny_model_dir: Path, monkeypatch) -> None:
    """The transformers engine the run builds loads with the revision the caption identity names
    (a local folder ignores it; the spy sees what a hub id would be loaded with)."""
    transformers = pytest.importorskip("transformers")
    pytest.importorskip("torch")
    pytest.importorskip("xgrammar")
    seen: list[tuple[str, Any]] = []
    for name in ("AutoProcessor", "AutoConfig", "Qwen2_5_VLForConditionalGeneration"):
        cls = getattr(transformers, name)
        original = cls.from_pretrained

        def spy(*args: Any, _original: Any = original, _name: str = name, **kwargs: Any) -> Any:
            seen.append((_name, kwargs.get("revision")))
            return _original(*args, **kwargs)

        monkeypatch.setattr(cls, "from_pretrained", spy)
    config = _config(
        tmp_path, model=str(tiny_model_dir), model_revision="pinned", engine_options={"device": "cpu"}
    )
    run = CaptionRun(config)
    engine = run._engine_for_run()
    try:
        assert {name for name, _ in seen} == {
            "AutoProcessor",
            "AutoConfig",
            "Qwen2_5_VLForConditionalGeneration",
        }
        assert {revision for _, revision in seen} == {"pinned"}
        assert run.model["revision"] == "pinned"
        assert run._build_provenance().model_revision == engine.info()["revision"]
    finally:
        engine.close()
