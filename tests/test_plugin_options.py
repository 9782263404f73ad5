"""Options declared by the plugin, converted by the core: conversion of CLI strings, one-line errors
naming the plugin and the option (through the CLI too), and ``list --options``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

import pytest
from pydantic import BeforeValidator, Field

from poutine_label.cli.main import app
from poutine_label.cli.output import default_text
from poutine_label.errors import ConfigError
from poutine_label.pipeline.runner import RunConfig
from poutine_label.plugins import (
    ENGINES_GROUP,
    READERS_GROUP,
    Reader,
    ReaderOptions,
    get_engine,
    get_reader,
    plugins,
    registered_name,
)
from poutine_label.plugins.engines.openai_engine import OpenAIEngine, OpenAIOptions
from poutine_label.plugins.engines.transformers_engine import TransformersEngine
from poutine_label.plugins.engines.vllm_engine import VllmEngine
from poutine_label.plugins.options import (
    NoOptions,
    OptionError,
    PluginOptions,
    describe_options,
    lower,
    parse_plugin_options,
    type_label,
)

BUILTIN_ENGINES = ("openai", "placeholder", "transformers", "vllm")


class Sample(PluginOptions):
    flag: bool = Field(True, description="a switch")
    count: int = Field(4, ge=1, description="how many")
    ratio: float | None = Field(None, ge=0.0, le=1.0, description="a share")
    names: list[str] = Field([], description="a list")
    table: dict[str, int] = Field({}, description="a mapping")
    mode: Annotated[Literal["fast", "slow"], BeforeValidator(lower)] = Field("fast", description="a choice")
    label: str = Field("x", description="text, kept as given")
    even: int | None = Field(None, description="an even number")

    def model_post_init(self, context: object) -> None:
        if self.even is not None and self.even % 2:
            raise OptionError(f"{self.even} is odd", hint="give an even number")


def parse(raw: dict) -> Sample:
    return parse_plugin_options("engine", "sample", Sample, raw)


def error(raw: dict, cls: type[PluginOptions] = Sample) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse_plugin_options("engine", "sample", cls, raw)
    assert "\n" not in str(info.value), "one line"
    return info.value


# --------------------------------------------------------------------------------------------- conversion
@pytest.mark.parametrize(
    ("text", "expected"),
    [("true", True), ("yes", True), ("1", True), ("On", True), ("false", False), ("no", False), ("0", False)],
)
def test_cli_strings_become_booleans(text, expected):
    assert parse({"flag": text}).flag is expected


def test_cli_strings_become_numbers_lists_dicts_and_choices():
    opts = parse(
        {
            "count": " 8 ",
            "ratio": "0.25",
            "names": "a, b,,c",
            "table": '{"k": 1}',
            "mode": " SLOW ",
            "label": " as is ",
        }
    )
    assert (opts.count, opts.ratio, opts.names, opts.table) == (8, 0.25, ["a", "b", "c"], {"k": 1})
    assert opts.mode == "slow" and opts.label == " as is "
    assert parse({"names": '["x,y", "z"]'}).names == ["x,y", "z"]  # JSON when a comma is data
    # Python values pass as they are; an empty string or None means the default.
    assert parse({"count": 3, "flag": False, "names": ("p",)}).names == ["p"]
    assert parse({"count": "", "ratio": None}) == Sample()


@pytest.mark.parametrize(
    ("raw", "message", "hint"),
    [
        ({"count": "abc"}, "engine sample: option count='abc' is not an integer", None),
        ({"count": "1.5"}, "engine sample: option count='1.5' is not an integer", None),
        ({"count": "0"}, "engine sample: option count='0' must be >= 1", None),
        ({"ratio": "2"}, "engine sample: option ratio='2' must be between 0.0 and 1.0", None),
        ({"ratio": "half"}, "engine sample: option ratio='half' is not a number", None),
        ({"flag": "maybe"}, "engine sample: option flag='maybe' is not a boolean", "use true or false"),
        ({"mode": "medium"}, "engine sample: option mode='medium' is not supported", "one of: fast, slow"),
        ({"table": "k=1"}, "engine sample: option table='k=1' is not a JSON object", None),
        ({"names": "[1,"}, "engine sample: option names='[1,' is not valid JSON", None),
        ({"even": "3"}, "engine sample: 3 is odd", "give an even number"),
    ],
)
def test_malformed_values_are_one_line_naming_plugin_and_option(raw, message, hint):
    exc = error(raw)
    assert str(exc).startswith(message), str(exc)
    if hint is not None:
        assert exc.hint == hint


def test_unknown_options_name_the_nearest_known_one():
    exc = error({"cuont": "2"})
    assert str(exc) == "engine sample: unknown option 'cuont'"
    assert (
        exc.hint is not None and "did you mean 'count'?" in exc.hint and "engines list --options" in exc.hint
    )
    far = error({"zzz": "1", "yyy": "2"})
    assert str(far) == "engine sample: unknown options 'zzz', 'yyy'"
    assert far.hint == f"known: {', '.join(sorted(Sample.model_fields))}"
    assert error({"x": "1"}, NoOptions).hint == "the engine sample takes no options"


def test_several_problems_are_still_one_line():
    exc = error({"count": "abc", "flag": "maybe"})
    assert str(exc) == "engine sample: option flag='maybe' is not a boolean (and 1 more problem(s))"


def test_builtin_engines_convert_through_their_declared_model():
    vllm = VllmEngine.parse_options({"max_num_seqs": "64", "enforce_eager": "yes", "dtype": "BF16"})
    assert (vllm.max_num_seqs, vllm.enforce_eager, vllm.dtype) == (64, True, "bfloat16")
    with pytest.raises(ConfigError, match=r"^engine vllm: option max_num_seqs='abc' is not an integer$"):
        VllmEngine.parse_options({"max_num_seqs": "abc"})
    with pytest.raises(ConfigError, match=r"^engine vllm: unknown option 'tensor_paralel_size'$") as info:
        VllmEngine.parse_options({"tensor_paralel_size": "2"})
    assert "did you mean 'tensor_parallel_size'?" in (info.value.hint or "")
    with pytest.raises(ConfigError, match=r"^engine transformers: option batch_size='0' must be >= 1$"):
        TransformersEngine.parse_options({"batch_size": "0"})
    with pytest.raises(ConfigError, match=r"^engine openai: option structured='maybe' is not a boolean$"):
        OpenAIEngine.parse_options({"endpoints": "http://a/v1", "structured": "maybe"})
    assert registered_name(ENGINES_GROUP, VllmEngine) == "vllm"


def test_openai_endpoints_are_a_list_from_text_json_or_python():
    for raw in ("http://a:8000/v1, http://b:8000/v1/", '["http://a:8000/v1", "http://b:8000/v1"]'):
        assert OpenAIEngine.parse_options({"endpoints": raw}).endpoints == (
            "http://a:8000/v1",
            "http://b:8000/v1",
        )
    assert OpenAIEngine.parse_options({"endpoints": ["http://a/v1"]}).endpoints == ("http://a/v1",)
    with pytest.raises(ConfigError, match="endpoint 'sftp://host/v1' is not an http") as info:
        OpenAIEngine.parse_options({"endpoints": "http://a/v1,sftp://user:secret@host/v1"})
    assert "secret" not in str(info.value)  # credentials in a URL never reach a message


def test_the_run_record_keeps_options_as_given_and_they_read_back():
    config = RunConfig(
        dataset="frames-jsonl",
        root=Path("d"),
        store=Path("s"),
        engine="openai",
        engine_options={"endpoints": ["http://a/v1", "http://b/v1"], "concurrency": 2},
    )
    recorded = config.to_json()["engine_options"]
    assert recorded == {"endpoints": '["http://a/v1", "http://b/v1"]', "concurrency": "2"}
    again = OpenAIEngine.parse_options(recorded)
    assert isinstance(again, OpenAIOptions)
    assert (again.endpoints, again.concurrency) == (("http://a/v1", "http://b/v1"), 2)


# --------------------------------------------------------------------------------------------- readers
class Undeclared(Reader):
    dataset_id = "undeclared"

    def splits(self):
        return []

    def iter_frames(self, split=None):
        return iter(())


class Declared(Undeclared):
    class Options(PluginOptions):
        rated: bool = Field(True, description="keep rated frames")


def test_a_reader_without_a_model_takes_no_options(tmp_path):
    assert Undeclared(tmp_path, ReaderOptions()).settings == NoOptions()
    with pytest.raises(ConfigError) as info:
        Undeclared(tmp_path, ReaderOptions(extra={"anything": "goes"}))
    assert "unknown option 'anything'" in str(info.value) and "\n" not in str(info.value)
    assert "takes no options" in (info.value.hint or "")


def test_a_reader_with_a_model_gets_them_typed_and_checked(tmp_path):
    reader = Declared(tmp_path, ReaderOptions(extra={"rated": "0"}))
    assert reader.settings.rated is False
    with pytest.raises(ConfigError, match=r"^reader Declared: unknown option 'rate'$"):
        Declared(tmp_path, ReaderOptions(extra={"rate": "0"}))
    with pytest.raises(ConfigError, match=r"^reader frames-jsonl: unknown option 'nope'$") as info:
        get_reader("frames-jsonl")(tmp_path, ReaderOptions(extra={"nope": "1"}))
    assert info.value.hint == "the reader frames-jsonl takes no options"


# --------------------------------------------------------------------------------------------- the CLI
def _run_args(demo_dataset, tmp_path, *extra: str) -> list[str]:
    root, store = str(demo_dataset.root), str(tmp_path / "store")
    return ["run", "--dataset", "frames-jsonl", "--root", root, "--store", store, "--workers", "0", *extra]


def _error_lines(output: str) -> list[str]:
    lines = output.strip().splitlines()
    assert "Traceback" not in output and lines[0].startswith("error (configuration): "), output
    return lines


def test_an_unknown_engine_option_stops_run_with_one_line(runner, demo_dataset, tmp_path):
    args = _run_args(demo_dataset, tmp_path, "--engine", "vllm", "--model", "m")
    result = runner.invoke(app, [*args, "--engine-opt", "tensor_paralel_size=2"])
    assert result.exit_code == 1
    lines = _error_lines(result.output)
    assert lines[0] == "error (configuration): engine vllm: unknown option 'tensor_paralel_size'"
    assert "did you mean 'tensor_parallel_size'?" in lines[1] and len(lines) == 2
    assert not (tmp_path / "store").exists()  # refused before the run touched the store


def test_a_malformed_engine_option_stops_run_with_one_line(runner, demo_dataset, tmp_path):
    args = _run_args(demo_dataset, tmp_path, "--engine", "vllm", "--model", "m")
    result = runner.invoke(app, [*args, "--engine-opt", "max_num_seqs=abc"])
    assert result.exit_code == 1
    assert _error_lines(result.output)[0].endswith("engine vllm: option max_num_seqs='abc' is not an integer")


def test_endpoint_fills_the_openai_engines_endpoints_option(runner, demo_dataset, tmp_path):
    args = _run_args(demo_dataset, tmp_path, "--engine", "openai", "--model", "m")
    result = runner.invoke(app, [*args, "--endpoint", "http://a:8000/v1", "--endpoint", "ftp://b"])
    assert result.exit_code == 1
    assert _error_lines(result.output)[0].endswith(
        "engine openai: option endpoints: endpoint 'ftp://b' is not an http(s) URL"
    )
    both = runner.invoke(app, [*args, "--endpoint", "http://a/v1", "--engine-opt", "endpoints=http://b/v1"])
    assert both.exit_code == 1 and "both name the endpoints" in both.output


def test_an_unknown_reader_option_stops_dump_with_one_line(runner, demo_dataset):
    result = runner.invoke(
        app, ["datasets", "dump", "frames-jsonl", "--root", str(demo_dataset.root), "--reader-opt", "nope=1"]
    )
    assert result.exit_code == 1
    lines = _error_lines(result.output)
    assert lines[0] == "error (configuration): reader frames-jsonl: unknown option 'nope'"


def test_engines_list_options_lists_every_field_of_every_engine(runner):
    result = runner.invoke(app, ["engines", "list", "--options", "--format", "json"])
    assert result.exit_code == 0, result.output
    rows = {r["name"]: r for r in json.loads(result.stdout)}
    for name in BUILTIN_ENGINES:
        model = get_engine(name).Options
        listed = rows[name]["options"]
        assert [o["name"] for o in listed] == list(model.model_fields), name
        for option, (key, field) in zip(listed, model.model_fields.items(), strict=True):
            assert option["type"] == type_label(field) and option["description"] == field.description, key
            assert field.description, f"{name}.{key} has no description"
            default = field.get_default(call_default_factory=True)
            assert option["default"] == (list(default) if isinstance(default, tuple) else default), key
    seqs = next(o for o in rows["vllm"]["options"] if o["name"] == "max_num_seqs")
    assert (seqs["type"], seqs["default"]) == ("int >= 1", None)
    backend = next(o for o in rows["vllm"]["options"] if o["name"] == "structured_backend")
    assert (backend["type"], backend["default"]) == ("xgrammar|guidance", "xgrammar")
    assert "options" not in json.loads(runner.invoke(app, ["engines", "list", "--format", "json"]).stdout)[0]

    table = runner.invoke(app, ["engines", "list", "--options"])
    assert table.exit_code == 0, table.output
    for name in BUILTIN_ENGINES:
        assert f"{name} options" in table.stdout
        for doc in describe_options(get_engine(name).Options):
            assert doc.name in table.stdout, doc.name
    row = next(line for line in table.stdout.splitlines() if " max_num_seqs " in line)
    assert "int >= 1" in row and "(unset)" in row


def test_datasets_list_options_says_which_readers_take_none(runner, tmp_path):
    from poutine_label.testing.distributions import install_distribution, uninstall

    site = tmp_path / "site"
    source = (
        "from poutine_label.plugins import Reader\n"
        "class OldReader(Reader):\n"
        "    dataset_id = 'old'\n"
        "    def splits(self): return []\n"
        "    def iter_frames(self, split=None): return iter(())\n"
    )
    install_distribution(
        site, "old-readers", {READERS_GROUP: {"old": "old_reader_mod:OldReader"}}, {"old_reader_mod": source}
    )
    try:
        assert "old" in plugins(READERS_GROUP)
        data = {
            r["name"]: r
            for r in json.loads(
                runner.invoke(app, ["datasets", "list", "--options", "--format", "json"]).stdout
            )
        }
        assert data["old"]["options"] == [] and data["frames-jsonl"]["options"] == []
        table = runner.invoke(app, ["datasets", "list", "--options"])
        assert table.exit_code == 0, table.output
        assert "old: (no options)" in table.stdout and "frames-jsonl: (no options)" in table.stdout
    finally:
        uninstall(site)


def test_defaults_are_shown_as_they_are_written():
    docs = {d.name: d.to_json() for d in describe_options(Sample)}
    assert [default_text(docs[k]) for k in ("flag", "count", "ratio", "names", "mode")] == [
        "true",
        "4",
        "(unset)",
        "(none)",
        "fast",
    ]
    assert type_label(Sample.model_fields["ratio"]) == "float between 0.0 and 1.0"
    assert type_label(Sample.model_fields["names"]) == "list of text"
