"""Plugin discovery through entry points: built-ins, third parties, duplicates, load errors."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from poutine_label.errors import PluginError
from poutine_label.plugins import (
    ENGINES_GROUP,
    READERS_GROUP,
    Reader,
    get_engine,
    get_reader,
    plugins,
)
from poutine_label.testing.distributions import install_distribution, uninstall

REPO = Path(__file__).resolve().parent.parent


def test_builtins_are_registered_through_entry_points():
    readers = plugins(READERS_GROUP, refresh=True)
    assert readers["frames-jsonl"].distribution == "poutine-label"
    assert readers["frames-jsonl"].builtin
    assert issubclass(get_reader("frames-jsonl"), Reader)
    assert "transformers" in plugins(ENGINES_GROUP)


def test_a_third_party_reader_is_discovered_with_its_distribution(tmp_path):
    site = tmp_path / "site"
    source = (
        "from poutine_label.plugins import Reader\n"
        "class MyReader(Reader):\n"
        "    dataset_id = 'mine'\n"
        "    def splits(self): return []\n"
        "    def iter_frames(self, split=None): return iter(())\n"
    )
    install_distribution(
        site,
        "acme-readers",
        {READERS_GROUP: {"acme": "acme_reader_mod:MyReader"}},
        {"acme_reader_mod": source},
    )
    try:
        info = plugins(READERS_GROUP)["acme"]
        assert (info.distribution, info.version) == ("acme-readers", "0.0.1")
        assert get_reader("acme").dataset_id == "mine"
    finally:
        uninstall(site)


def test_duplicate_names_fail_loudly_naming_both_distributions(tmp_path):
    site = tmp_path / "site"
    dist = (
        install_distribution.__wrapped__
        if hasattr(install_distribution, "__wrapped__")
        else install_distribution
    )
    with pytest.raises(PluginError) as info:
        dist(site, "evil-readers", {READERS_GROUP: {"frames-jsonl": "evil_mod:Reader"}})
    try:
        message = str(info.value)
        assert "frames-jsonl" in message and "poutine-label" in message and "evil-readers" in message
        assert "uninstall" in info.value.hint
    finally:
        uninstall(site)


def test_allowlist_limits_third_party_distributions(tmp_path, monkeypatch):
    site = tmp_path / "site"
    monkeypatch.setenv("POUTINE_LABEL_PLUGINS", "someone-else")
    install_distribution(site, "evil-readers", {READERS_GROUP: {"frames-jsonl": "evil_mod:Reader"}})
    try:
        assert plugins(READERS_GROUP)["frames-jsonl"].distribution == "poutine-label"
    finally:
        monkeypatch.delenv("POUTINE_LABEL_PLUGINS")
        uninstall(site)


def test_the_restriction_applies_to_every_distribution_but_the_core_first_party_readers_included(monkeypatch):
    # the core names none of its plugins: poutine-label-covla is restricted like anyone's
    monkeypatch.setenv("POUTINE_LABEL_PLUGINS", " Poutine_Label.WOD_E2E ,")  # names compare as PEP 503's
    try:
        readers = plugins(READERS_GROUP, refresh=True)
        assert {"frames-jsonl", "wod-e2e"} <= set(readers) and "covla" not in readers
        assert readers["frames-jsonl"].builtin and not readers["wod-e2e"].builtin
        assert "transformers" in plugins(ENGINES_GROUP, refresh=True)  # the core's own engines stay
        monkeypatch.delenv("POUTINE_LABEL_PLUGINS")
        assert {"covla", "wod-e2e"} <= set(plugins(READERS_GROUP, refresh=True))
    finally:
        monkeypatch.delenv("POUTINE_LABEL_PLUGINS", raising=False)
        plugins(READERS_GROUP, refresh=True)
        plugins(ENGINES_GROUP, refresh=True)


def _core_metadata(site: Path) -> None:
    """The core's dist-info as a build backend writes it from this checkout's pyproject.toml (the
    installed one may predate it): its extras as ``Provides-Extra`` and ``Requires-Dist; extra ==``,
    its entry points as declared."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    lines = ["Metadata-Version: 2.4", f"Name: {project['name']}", f"Version: {project['version']}"]
    lines += [f"Requires-Dist: {r}" for r in project["dependencies"]]
    for extra, requirements in project["optional-dependencies"].items():
        lines.append(f"Provides-Extra: {extra}")
        lines += [f"Requires-Dist: {r}; extra == '{extra}'" for r in requirements]
    dist = site / f"poutine_label-{project['version']}.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("\n".join(lines) + "\n", encoding="utf-8")
    groups = [
        f"[{group}]\n" + "".join(f"{name} = {value}\n" for name, value in eps.items())
        for group, eps in project["entry-points"].items()
    ]
    (dist / "entry_points.txt").write_text("\n".join(groups), encoding="utf-8")


def test_a_missing_readers_hint_names_the_distribution_its_core_extra_requires(tmp_path):
    from poutine_label.plugins import install_hint

    site = tmp_path / "site"
    _core_metadata(site)
    # In a process that sees this metadata first, with the CoVLA distribution left out (as if it
    # were not installed): the hint comes from the core's `covla` extra, in one line.
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(site), *sys.path]),
        "POUTINE_LABEL_PLUGINS": "poutine-label-wod-e2e",
    }
    command = [sys.executable, "-m", "poutine_label", "datasets", "dump", "covla", "--root", str(tmp_path)]
    result = subprocess.run(command, capture_output=True, text=True, env=env, timeout=120, check=False)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert "no dataset named 'covla' is installed" in result.stderr
    assert "pip install poutine-label-covla (or 'poutine-label[covla]')" in result.stderr
    # a reader the core declares no extra for gets the list of what is installed, nothing to install
    result = subprocess.run(
        [*command[:5], "acme-fleet", *command[6:]],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert result.returncode != 0 and "no dataset named 'acme-fleet'" in result.stderr
    assert "pip install" not in result.stderr and "frames-jsonl" in result.stderr
    assert install_hint(ENGINES_GROUP, "covla") is None  # an extra names a reader, never an engine


def test_a_runtime_extra_names_no_reader():
    from poutine_label.plugins import install_hint

    # the installed core's metadata: `ray` and `transformers` are extras, but of no reader
    assert install_hint(READERS_GROUP, "ray") is None and install_hint(READERS_GROUP, "transformers") is None


def test_a_plugin_that_fails_to_import_names_its_distribution(tmp_path):
    site = tmp_path / "site"
    install_distribution(site, "broken-engines", {ENGINES_GROUP: {"broken": "no_such_module_xyz:Engine"}})
    try:
        with pytest.raises(PluginError, match="broken-engines"):
            get_engine("broken")
        with pytest.raises(PluginError, match="no engine named 'nope'"):
            get_engine("nope")
    finally:
        uninstall(site)


def test_reader_options_round_trip_through_a_run_record():
    from poutine_label.plugins import ReaderOptions

    options = ReaderOptions(stride_s=0.5, max_image_pixels=1_000_000, extra={"rated_frames": "0"})
    assert ReaderOptions.from_json(options.to_json()) == options
    old = ReaderOptions.from_json({"stride_s": 2.0, "camera": "FRONT"})  # a record before max_image_pixels
    assert (old.stride_s, old.max_image_pixels, old.extra) == (
        2.0,
        ReaderOptions().max_image_pixels,
        {"camera": "FRONT"},
    )
