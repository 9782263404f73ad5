"""Plugin discovery through entry points: built-ins, third parties, duplicates, load errors."""

from __future__ import annotations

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
