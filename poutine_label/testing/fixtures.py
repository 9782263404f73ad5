"""pytest fixtures for plugin tests: import them into your ``conftest.py``.

    from poutine_label.testing.fixtures import runner, scripted_engine, tiny_model_dir  # noqa: F401

* ``runner``: Typer's ``CliRunner`` with the CLI's output pinned (no colour, a fixed width, no
  debug tracebacks), for ``runner.invoke(poutine_label.cli.main.app, [...])``;
* ``tiny_model_dir`` (session): a tiny randomly initialised Qwen2.5-VL checkpoint with a locally
  trained tokenizer (needs the ``transformers`` extra), for runs through a real engine;
* ``scripted_engine``: registers the ``scripted`` engine (schema-valid answers, no model) through a
  real entry point of a throwaway distribution, and yields its module (``CALLS``, ``SITE``);
* ``scripted_site``: the folder of that distribution, for ``PYTHONPATH`` of subprocesses.

Nothing here downloads anything.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


@pytest.fixture
def runner(monkeypatch: pytest.MonkeyPatch):
    """Click's runner with the CLI's output pinned: no colour, a fixed width, no debug tracebacks."""
    from typer.testing import CliRunner

    monkeypatch.setenv("NO_COLOR", "1")
    monkeypatch.setenv("COLUMNS", "200")
    monkeypatch.delenv("POUTINE_LABEL_DEBUG", raising=False)
    return CliRunner()


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny randomly initialised Qwen2.5-VL checkpoint with a locally trained tokenizer."""
    from poutine_label.synthetic.tiny_qwen import build_tiny_qwen25vl

    return build_tiny_qwen25vl(tmp_path_factory.mktemp("tiny-qwen2.5-vl"))


@pytest.fixture
def scripted_engine(tmp_path: Path):
    """Registers the ``scripted`` engine through a real entry point of a throwaway distribution."""
    from poutine_label.testing.distributions import FAKE_ENGINE_SOURCE, install_distribution, uninstall

    site = tmp_path / "site"
    install_distribution(
        site,
        "poutine-label-testplugins",
        {"poutine_label.engines": {"scripted": "scripted_engine_mod:ScriptedEngine"}},
        {"scripted_engine_mod": FAKE_ENGINE_SOURCE},
    )
    # written under ``site`` just now (nothing declares its attributes): imported by name, as the
    # entry point will
    scripted_engine_mod: Any = importlib.import_module("scripted_engine_mod")
    scripted_engine_mod.CALLS.clear()
    scripted_engine_mod.SITE = site
    yield scripted_engine_mod
    uninstall(site)


@pytest.fixture
def scripted_site(scripted_engine) -> Path:
    """The folder holding the scripted engine's distribution, for ``PYTHONPATH`` of subprocesses."""
    return scripted_engine.SITE
