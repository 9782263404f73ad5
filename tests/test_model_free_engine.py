"""The model-free ``placeholder`` engine: deterministic, schema-valid, honest about what it is, and
enough, with the core alone installed (no torch), to store a new reader's captions end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from test_plugin_guide import GUIDE_KEYS, _blocks, _dataset
from test_plugins import _core_metadata

from poutine_label.answers import validate_answer
from poutine_label.chat import ChatMessage
from poutine_label.errors import ConfigError
from poutine_label.plugins import EngineConfig, GenerationRequest, SamplingParams
from poutine_label.plugins.engines.placeholder_engine import (
    PLACEHOLDER_EXPLANATION,
    PlaceholderEngine,
    placeholder_answer,
)
from poutine_label.schemas import EXPLANATION_MAX_CHARS, Annotation
from poutine_label.store import CaptionStore

REPO = Path(__file__).resolve().parent.parent


def _messages(text: str, uuid: str = "front.jpg@320x200") -> list[ChatMessage]:
    return [
        {"role": "system", "content": [{"type": "text", "text": "You caption driving frames."}]},
        {
            "role": "user",
            "content": [{"type": "image", "image": None, "uuid": uuid}, {"type": "text", "text": text}],
        },
    ]


def _request(request_id: str, messages: list[ChatMessage]) -> GenerationRequest:
    return GenerationRequest(request_id, messages, SamplingParams())


def test_answers_are_schema_valid_deterministic_and_differ_between_frames():
    engine = PlaceholderEngine(EngineConfig("placeholder"))
    prompts = [_messages(f"frame {i}: the ego speed is {i * 0.5} m/s") for i in range(40)]
    first = engine.generate([_request(str(i), m) for i, m in enumerate(prompts)])
    again = PlaceholderEngine(EngineConfig("placeholder")).generate(
        [_request(f"other-{i}", m) for i, m in reversed(list(enumerate(prompts)))]
    )
    assert [r.request_id for r in first] == [str(i) for i in range(40)]
    # the same messages get the same answer, whatever the request id, order or engine instance
    assert [r.text for r in first] == [r.text for r in reversed(again)]
    answers = []
    for result in first:
        verdict = validate_answer(result.text, result.finish_reason)
        assert verdict.annotation is not None, verdict
        answers.append(Annotation.model_validate_json(result.text or ""))
    assert {a.explanation for a in answers} == {PLACEHOLDER_EXPLANATION}
    assert "placeholder" in PLACEHOLDER_EXPLANATION and "not a model's answer" in PLACEHOLDER_EXPLANATION
    # different prompts: different but reproducible labels, spread over the schema's choices
    assert len({r.text for r in first}) > 20
    assert (
        len({a.meta_behaviour.command for a in answers}) > 3
        and len({a.meta_behaviour.speed for a in answers}) > 1
    )
    assert any(a.critical_objects.yes_classes() for a in answers)
    assert any(not a.critical_objects.yes_classes() for a in answers)


def test_the_image_id_is_part_of_the_request_the_answer_is_derived_from():
    texts = {
        json.dumps(placeholder_answer(_messages("same text", uuid=f"front-{i}.jpg@320x200")))
        for i in range(20)
    }
    assert len(texts) > 5


def test_options_override_the_explanation_and_are_checked():
    engine = PlaceholderEngine(
        EngineConfig("placeholder", {"explanation": "smoke test", "yes_fraction": "1"})
    )
    (result,) = engine.generate([_request("a", _messages("x"))])
    answer = Annotation.model_validate_json(result.text or "")
    assert answer.explanation == "smoke test"
    assert len(answer.critical_objects.yes_classes()) == len(type(answer.critical_objects).model_fields)
    # an empty option is unset (the default); one the schema would refuse is refused before any run
    assert (
        PlaceholderEngine(EngineConfig("placeholder", {"explanation": ""})).options.explanation
        == PLACEHOLDER_EXPLANATION
    )
    with pytest.raises(ConfigError, match="explanation"):
        PlaceholderEngine(EngineConfig("placeholder", {"explanation": "x" * (EXPLANATION_MAX_CHARS + 1)}))
    with pytest.raises(ConfigError, match="yes_fraction"):
        PlaceholderEngine(EngineConfig("placeholder", {"yes_fraction": "2"}))


def test_it_names_itself_as_provenance_and_passes_the_contract_kit():
    from poutine_label.testing import check_engine

    engine = PlaceholderEngine(EngineConfig("placeholder"))
    info = engine.info()
    assert info["model"] == "placeholder" and info["revision"] == "placeholder"
    assert "placeholder engine (no model)" in info["engine"]
    assert len(check_engine(engine).results) == 3
    engine.close()


@pytest.fixture
def checkout_core(tmp_path):
    """The core's entry points as this checkout's pyproject.toml declares them, seen first (the
    installed metadata may predate them)."""
    from poutine_label.plugins import ENGINES_GROUP, plugins
    from poutine_label.testing.distributions import uninstall

    site = tmp_path / "core-site"
    _core_metadata(site)
    sys.path.insert(0, str(site))
    plugins(ENGINES_GROUP, refresh=True)
    yield
    uninstall(site)


def test_it_is_a_builtin_engine_listed_with_its_options(checkout_core, runner):
    from poutine_label.cli.main import app
    from poutine_label.plugins import ENGINES_GROUP, get_engine, plugins

    info = plugins(ENGINES_GROUP)["placeholder"]
    assert info.builtin and get_engine("placeholder") is PlaceholderEngine
    result = runner.invoke(app, ["engines", "list", "--options", "--format", "json"])
    assert result.exit_code == 0, result.output
    row = next(r for r in json.loads(result.stdout) if r["name"] == "placeholder")
    assert row["distribution"] == "poutine-label" and "model-free" in row["description"]
    assert [o["name"] for o in row["options"]] == ["explanation", "yes_fraction"]
    assert all(o["description"] for o in row["options"])


# ------------------------------------------------------------------------------ the core alone, no torch
BLOCKED = """
import importlib.abc, sys

BLOCKED = {"torch", "torchvision", "transformers", "vllm", "xgrammar", "accelerate", "ray", "av",
           "google.protobuf", "google_crc32c", "poutine_label_covla", "poutine_label_wod_e2e"}


class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + ".") for b in BLOCKED):
            raise ImportError(f"{name} is not installed (blocked by the test)")
        return None


sys.meta_path.insert(0, Block())
"""


@pytest.mark.slow
def test_a_new_reader_stores_captions_with_the_core_alone_and_the_placeholder_engine(tmp_path):
    """The guide's reader, a distribution of its own, run by ``python -m poutine_label run`` with the
    placeholder engine in a process where no model runtime (torch, transformers, vllm) nor any
    first-party plugin can be imported, seeing the core's entry points as this checkout declares them."""
    from poutine_label.testing.distributions import install_distribution, uninstall

    site = tmp_path / "site"
    _core_metadata(site)
    reader, _ = _blocks()
    install_distribution(
        site,
        "my-fleet",
        {"poutine_label.readers": {"my-fleet": "guide_reader:MyFleetReader"}},
        {"guide_reader": reader},
    )
    uninstall(site)  # only the subprocess sees it
    (tmp_path / "sitecustomize.py").write_text(BLOCKED, encoding="utf-8")
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(tmp_path), str(site), str(REPO)]),
        "POUTINE_LABEL_PLUGINS": "my-fleet",
        "NO_COLOR": "1",
        "COLUMNS": "120",
    }
    root, store = _dataset(tmp_path / "data"), tmp_path / "store"
    command = [sys.executable, "-m", "poutine_label", "run", "-d", "my-fleet", "--root", str(root), "--store",
               str(store), "-e", "placeholder", "-m", "placeholder", "--workers", "0", "--format", "json"]  # fmt: skip

    def run() -> dict:
        result = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300, check=False)
        assert result.returncode == 0, result.stderr
        return json.loads(result.stdout)

    report = run()
    assert (report["status"], report["captions"], report["failures"], report["bad_input"]) == (
        "completed",
        3,
        0,
        1,
    )
    con = CaptionStore.open(store).connect()
    query = (
        "SELECT frame_key, explanation, answer_json, model, model_revision FROM captions ORDER BY frame_key"
    )
    rows = con.sql(query).fetchall()
    assert [row[0] for row in rows] == GUIDE_KEYS
    for _, explanation, answer, model, revision in rows:
        assert explanation == PLACEHOLDER_EXPLANATION and validate_answer(answer).ok
        assert (model, revision) == ("placeholder", "placeholder")  # the caption names what answered
    con.close()
    again = run()  # a second run finds every frame captioned and adds nothing
    assert (again["status"], again["captions"], again["already_done"]) == ("completed", 0, 3)
    con = CaptionStore.open(store).connect()
    assert con.sql("SELECT count(*) FROM captions").fetchall() == [(3,)]
    con.close()
