"""Poison records: one bad record among good ones must cost that record only, never the run.

Each record below once made every run exit 1 (some discarding the captions buffered with them).
Now each is a named issue (file and line), the run exits 0 and every good frame is captioned; a
fuzz test throws random malformed records at ``frames-jsonl`` with the same assertions.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import struct
import zlib
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from poutine_label.cli.main import app
from poutine_label.columns import MAX_KEY_PART_CHARS, InvalidValue, KeyColumns, validate_job_columns
from poutine_label.frames import Frame, FrameKey, ReaderIssue, validate_frame
from poutine_label.pipeline import RunConfig, run
from poutine_label.plugins import ReaderOptions, open_reader
from poutine_label.store import CaptionStore
from poutine_label.store.tables import CAPTIONS, FRAMES

GOOD = 6  # the demo dataset's train frames (its 2 test frames have no future: skipped)


def _lines(root: Path) -> list[str]:
    return (root / "frames.jsonl").read_text(encoding="utf-8").splitlines()


@pytest.fixture
def dataset(demo_dataset, tmp_path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(demo_dataset.root, root)
    return root


def _good_record(root: Path) -> dict:
    return json.loads(_lines(root)[0])


def _with(root: Path, poison: bytes | str, at: int = 3) -> int:
    """Insert one poison line after ``at`` good lines; returns its line number."""
    lines = [line.encode("utf-8") for line in _lines(root)]
    lines.insert(at, poison.encode("utf-8") if isinstance(poison, str) else poison)
    (root / "frames.jsonl").write_bytes(b"\n".join(lines) + b"\n")
    return at + 1


def _bomb_png(path: Path, width: int = 20_000, height: int = 20_000) -> None:
    """A tiny PNG whose header says ``width x height`` (what a decompression bomb looks like)."""
    buf = io.BytesIO()
    Image.new("RGB", (1, 1)).save(buf, "PNG")
    data = bytearray(buf.getvalue())
    ihdr = 8 + 8  # signature, then length + b"IHDR"
    data[ihdr : ihdr + 8] = struct.pack(">II", width, height)
    crc = zlib.crc32(bytes(data[ihdr - 4 : ihdr + 13]))
    data[ihdr + 13 : ihdr + 17] = struct.pack(">I", crc)
    path.write_bytes(bytes(data))


def _poison(name: str, root: Path) -> bytes | str:
    rec = _good_record(root)
    rec["frame_index"] = 999  # a frame of its own: the good frames all stay
    if name.startswith("frame_index="):
        rec["frame_index"] = json.loads(name.split("=", 1)[1])
    elif name == "category=list":
        rec["category"] = ["a", {"b": 1}]
    elif name == "category=5":
        rec["category"] = 5
    elif name == "category=surrogate":
        return json.dumps(rec).replace('"category": "Demo"', '"category": "\\ud800"')
    elif name in ("speed=NaN", "speed=Infinity", "speed=1e308", "speed='8.4'"):
        rec["speed_mps"] = {"speed=NaN": math.nan, "speed=Infinity": math.inf, "speed=1e308": 1e308}.get(
            name, "8.4"
        )
    elif name == "accel=NaN":
        rec["accel_mps2"] = math.nan
    elif name == "past=1e308":
        rec["past"][3] = [1e308, 0.0]
    elif name == "split=3":
        rec["split"] = 3
    elif name == "scenario_id=slash":
        rec["scenario_id"] = "a/b"
    elif name == "prompt_variant=nope":
        rec["prompt_variant"] = "nope"
    elif name == "unknown field":
        rec["futre"] = rec.pop("future")
    elif name == "bomb png":
        _bomb_png(root / "images" / "bomb.png")
        rec["views"][0]["path"] = "images/bomb.png"
    elif name == "declared size lies":
        rec["views"][0]["width"], rec["views"][0]["height"] = 1, 1
    elif name == "non-utf-8":
        return json.dumps(rec).encode("utf-8").replace(b'"Demo"', b'"De\xffmo"')
    elif name == "deep nesting":
        return "[" * 100_000 + "]" * 100_000
    else:
        raise AssertionError(name)
    return json.dumps(rec)


POISONS = [
    "frame_index=2147483648",
    "frame_index=1e20",
    "frame_index=1.7",
    "frame_index=true",
    'frame_index="7"',
    "frame_index=-1",
    "category=list",
    "category=5",
    "category=surrogate",
    "speed=NaN",
    "speed=Infinity",
    "speed=1e308",
    "speed='8.4'",
    "accel=NaN",
    "past=1e308",
    "split=3",
    "scenario_id=slash",
    "prompt_variant=nope",
    "unknown field",
    "bomb png",
    "declared size lies",
    "non-utf-8",
    "deep nesting",
]


@pytest.mark.parametrize("name", POISONS)
def test_a_poison_record_is_named_and_every_good_frame_is_captioned(
    name, dataset, tmp_path, runner, scripted_engine
):
    line = _with(dataset, _poison(name, dataset))
    store = tmp_path / "store"
    args = [
        "run",
        "--dataset",
        "frames-jsonl",
        "--root",
        str(dataset),
        "--store",
        str(store),
        "--workers",
        "0",
    ]
    result = runner.invoke(app, [*args, "--engine", "scripted", "--model", "m", "--format", "json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert (report["captions"], report["bad_input"], report["status"]) == (GOOD, 1, "completed")
    (issue,) = report["issues"]
    assert f"frames.jsonl [line {line}]" in issue
    frames = CaptionStore.open(store).connect()
    bad = frames.sql("SELECT source, reason FROM frames WHERE status = 'bad_input'").fetchall()
    assert len(bad) == 1 and bad[0][0].endswith(f"frames.jsonl [line {line}]") and bad[0][1]
    # --strict stops at it, naming it (exit 1, one line)
    strict = runner.invoke(app, [*args, "--engine", "scripted", "--model", "m", "--strict"])
    assert strict.exit_code == 1 and f"line {line}" in strict.output and "unexpected" not in strict.output


def test_poison_records_with_feeder_workers(dataset, tmp_path, scripted_engine, monkeypatch):
    """With worker processes every bad record is still named once, and no traceback is printed."""
    good_lines = len(_lines(dataset))
    names = ["speed=NaN", "frame_index=2147483648", "category=list", "bomb png", "non-utf-8"]
    for name in names:
        _with(dataset, _poison(name, dataset), at=good_lines)
    monkeypatch.setenv("PYTHONPATH", str(scripted_engine.SITE))  # the spawned workers import it
    report = run(
        RunConfig(
            dataset="frames-jsonl",
            root=dataset,
            store=tmp_path / "store",
            engine="scripted",
            model="m",
            workers=2,
        )
    )
    assert (report.captions, report.bad_input, report.status) == (GOOD, len(names), "completed")
    assert sorted(int(i.split("[line ")[1].split("]")[0]) for i in report.issues) == list(
        range(good_lines + 1, good_lines + 1 + len(names))
    )


def test_an_empty_frames_file_is_named(dataset, tmp_path, runner, scripted_engine):
    (dataset / "frames.jsonl").write_text("\n\n")
    args = ["run", "--dataset", "frames-jsonl", "--root", str(dataset), "--store", str(tmp_path / "s")]
    result = runner.invoke(app, [*args, "--workers", "0", "--engine", "scripted", "--model", "m"])
    assert result.exit_code == 0
    assert "holds no records" in result.output and "yielded no frames" in result.output


def test_an_undecodable_byte_costs_its_line_only(dataset):
    line = _with(dataset, _poison("non-utf-8", dataset))
    items = list(open_reader("frames-jsonl", dataset).iter_frames())
    issues = [i for i in items if isinstance(i, ReaderIssue)]
    assert [(i.record, "not UTF-8" in i.reason) for i in issues] == [(f"line {line}", True)]
    assert len(items) - len(issues) == len(_lines_bytes(dataset)) - 1


def _lines_bytes(root: Path) -> list[bytes]:
    return [b for b in (root / "frames.jsonl").read_bytes().splitlines() if b.strip()]


def test_the_pixel_limit_is_configurable(dataset, tmp_path):
    """A limit below the demo's 960 x 600 front view refuses it; the default accepts it."""
    small = open_reader("frames-jsonl", dataset, ReaderOptions(max_image_pixels=500_000))
    issues = [i for i in small.iter_frames() if isinstance(i, ReaderIssue)]
    assert issues and all("over the limit of 500,000 px" in i.reason for i in issues)
    assert not [i for i in open_reader("frames-jsonl", dataset).iter_frames() if isinstance(i, ReaderIssue)]


def test_two_readers_in_one_process_keep_their_own_pixel_limits(dataset):
    """The limit is the reader's, passed to what it opens and to its frames: no process-wide state."""
    small = open_reader("frames-jsonl", dataset, ReaderOptions(max_image_pixels=500_000))
    large = open_reader("frames-jsonl", dataset)  # opened after the small one, read before it
    frames = [f for f in large.iter_frames() if isinstance(f, Frame)]
    assert frames and not [i for i in large.iter_frames() if isinstance(i, ReaderIssue)]
    assert {f.max_image_pixels for f in frames} == {large.max_image_pixels}
    small_items = list(small.iter_frames())
    assert small_items and all(isinstance(i, ReaderIssue) for i in small_items)
    # the large reader's images still decode after the small one refused them, and a frame keeps
    # its reader's limit when it is checked again (as the feeder does)
    frame = next(f for f in large.iter_frames() if isinstance(f, Frame))
    assert frame.current_front.load(None).size == (frame.current_front.width, frame.current_front.height)
    validate_frame(frame)
    with pytest.raises(ValueError, match="over the limit of 500,000 px"):
        validate_frame(frame, 500_000)
    with pytest.raises(ValueError, match="over the limit of 500,000 px"):
        small.resolve_image(frame.current_front.source.ref).load(None)


def test_datasets_dump_names_a_bomb(dataset, runner):
    line = _with(dataset, _poison("bomb png", dataset))
    result = runner.invoke(app, ["datasets", "dump", "frames-jsonl", "--root", str(dataset)])
    assert result.exit_code == 0, result.output
    assert f"line {line}" in result.output and "pixel limit" in result.output


def test_a_frame_key_takes_what_the_store_key_columns_take():
    """``FrameKey`` and the store's key columns share one pattern and one length limit (columns.py)."""
    longest = "x" * MAX_KEY_PART_CHARS
    key = FrameKey("demo", "train", longest, 0)
    KeyColumns.model_validate(
        {"frame_key": str(key), "dataset": "demo", "split": "train", "scenario_id": longest, "frame_index": 0}
    )
    bad_parts: list[Any] = [longest + "x", "a/b", "", 3]
    for bad in bad_parts:
        with pytest.raises(ValueError, match=r"FrameKey\.scenario_id must match"):
            FrameKey("demo", "train", bad, 0)
        with pytest.raises(InvalidValue, match=r"^key: scenario_id"):
            validate_job_columns(
                {"frame_key": "k", "dataset": "demo", "split": "train", "scenario_id": bad, "frame_index": 0},
                {},
            )


def test_the_store_schema_is_derived_from_the_validation_model():
    """The frame columns of the store come from ``columns``: the same types as every part written so far."""
    xy = pa.list_(pa.list_(pa.float64(), 2))
    expected = {
        "frame_index": pa.int32(),
        "speed_mps": pa.float64(),
        "past": xy,
        "future": xy,
        "preference": pa.list_(pa.struct([("score", pa.float64()), ("trajectory", xy)])),
        "category": pa.string(),
    }
    for name, type_ in expected.items():
        assert CAPTIONS.field(name).type == type_
    assert CAPTIONS.field("images").type.value_type.field("tokens").type == pa.int32()
    assert [f.name for f in FRAMES][:5] == list(KeyColumns.model_fields)


def test_job_columns_that_pass_validation_convert_to_the_store_schema(demo_dataset):
    """The feeder's check is the store's: what passes converts; what fails is named."""
    from poutine_label.images import ImagePolicy
    from poutine_label.pipeline.jobs import prepare_job

    frame = next(
        f for f in open_reader("frames-jsonl", demo_dataset.root).iter_frames() if f.future_xy is not None
    )
    job = prepare_job(frame, "cid", ImagePolicy())
    validate_job_columns(job.key, job.inputs)
    row = {**job.key, **job.inputs}
    pa.Table.from_pylist([row], schema=pa.schema([CAPTIONS.field(k) for k in row]))
    bad = {**job.inputs, "images": [{**job.inputs["images"][0], "tokens": 2**31}]}
    with pytest.raises(InvalidValue, match=r"images\.0\.tokens"):
        validate_job_columns(job.key, bad)


# ------------------------------------------------------------------------------------ fuzz
_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
)
_VALUES = st.recursive(
    _SCALARS,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=12,
)
_FIELDS = [
    "split",
    "scenario_id",
    "frame_index",
    "intent",
    "speed_mps",
    "accel_mps2",
    "category",
    "past",
    "future",
    "preference",
    "front_camera",
    "prompt_variant",
    "views",
    "calibrations",
]


@st.composite
def _malformed(draw, good: dict) -> str | bytes:
    """A good record with one to three fields replaced, deleted or nested values broken."""
    rec = json.loads(json.dumps(good))
    rec["frame_index"] = draw(st.integers(min_value=1_000, max_value=100_000))
    for name in draw(st.lists(st.sampled_from(_FIELDS), min_size=1, max_size=3, unique=True)):
        action = draw(st.sampled_from(["replace", "delete", "nested"]))
        if action == "delete":
            rec.pop(name, None)
        elif action == "nested" and isinstance(rec.get(name), list) and rec[name]:
            i = draw(st.integers(min_value=0, max_value=len(rec[name]) - 1))
            rec[name][i] = draw(_VALUES)
        else:
            rec[name] = draw(_VALUES)
    text = json.dumps(rec)  # NaN and Infinity as JavaScript literals, as Python's json reads them
    if draw(st.booleans()) and draw(st.booleans()):
        cut = draw(st.integers(min_value=0, max_value=len(text)))
        return text.encode("utf-8")[:cut] + draw(st.binary(max_size=3)).replace(b"\n", b"")
    return text


# Derandomized: CI sees the same examples every time (POUTINE_FUZZ_EXAMPLES=2000 for a longer hunt).
@settings(
    max_examples=int(os.environ.get("POUTINE_FUZZ_EXAMPLES", "60")),
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_fuzz_malformed_records_never_crash_and_good_ones_are_all_captioned(
    data, demo_dataset, tmp_path_factory, scripted_engine
):
    root = tmp_path_factory.mktemp("fuzz") / "ds"
    shutil.copytree(demo_dataset.root, root)
    good = _good_record(root)
    lines = [line.encode("utf-8") for line in _lines(root)]
    poison = [data.draw(_malformed(good)) for _ in range(data.draw(st.integers(min_value=1, max_value=4)))]
    numbered = lines + [p.encode("utf-8") if isinstance(p, str) else p for p in poison]
    (root / "frames.jsonl").write_bytes(b"\n".join(numbered) + b"\n")
    report = run(
        RunConfig(
            dataset="frames-jsonl", root=root, store=root.parent / "store", engine="scripted", model="m"
        )
    )
    assert report.status == "completed"
    # every good frame captioned, whatever the poison did
    store = CaptionStore.open(root.parent / "store")
    captioned = {r[0] for r in store.connect().sql("SELECT frame_index FROM captions").fetchall()}
    assert {json.loads(line)["frame_index"] for line in lines if json.loads(line)["future"]} <= captioned
    # every bad record named by its line (a malformed record may still be a good frame: then it is captioned)
    named = {int(i.split("[line ")[1].split("]")[0]) for i in report.issues}
    for lineno in range(len(lines) + 1, len(numbered) + 1):
        raw = numbered[lineno - 1]
        assert lineno in named or _blank(raw) or _is_a_frame(raw, captioned, report)


def _blank(raw: bytes) -> bool:
    """A line the reader passes over, as it does blank lines (no record, nothing to name)."""
    try:
        return not raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        return False


def _is_a_frame(raw: bytes, captioned: set[int], report) -> bool:
    """A fuzzed line that is still a valid frame: captioned, or skipped for having no future."""
    try:
        rec = json.loads(raw)
        index = rec["frame_index"]
    except (ValueError, KeyError, TypeError):
        return False
    return index in captioned or (isinstance(rec, dict) and rec.get("future") is None and report.skipped > 2)


def test_export_names_an_image_that_does_not_decode_and_writes_the_rest(dataset, tmp_path, runner):
    """A JPEG cut in its data (its header still reads) costs the samples that need it, not the export."""
    rec = json.loads(_lines(dataset)[0])
    image = dataset / rec["views"][-1]["path"]
    image.write_bytes(image.read_bytes()[:700])
    args = [
        "export",
        "sft",
        "--dataset",
        "frames-jsonl",
        "--root",
        str(dataset),
        "--out",
        str(tmp_path / "o"),
    ]
    result = runner.invoke(app, [*args, "--format", "llamafactory"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["reader_issues"] >= 1
    assert any("frames.jsonl [line 1]" in i and "image preparation failed" in i for i in summary["issues"])
