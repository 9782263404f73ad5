"""Bad WOD-E2E input: each case is reported with shard, byte offset and reason; nothing else is lost."""

from __future__ import annotations

import json

import numpy as np
import pytest
import wod_fixtures
from poutine_label_wod_e2e import proto
from poutine_label_wod_e2e.tfrecord import HEADER_SIZE
from typer.testing import CliRunner

from poutine_label.cli.main import app
from poutine_label.frames import Frame, ReaderIssue
from poutine_label.plugins import open_reader


@pytest.fixture(scope="session")
def wod(tmp_path_factory):
    return wod_fixtures.dataset(tmp_path_factory)


@pytest.fixture
def root(wod, tmp_path, monkeypatch):
    monkeypatch.setenv("POUTINE_LABEL_CACHE", str(tmp_path / "cache"))
    return wod_fixtures.copy_dataset(wod, tmp_path / "download")


def first_training(wod, suffix: str):
    """The record ``<first training sequence>-<suffix>`` (index 15 is needed only by frame 20)."""
    seq = sorted(s for s, spec in wod.sequences.items() if spec.split == "training")[0]
    return wod.records[f"{seq}-{suffix}"]


def read(root):
    items = list(open_reader("wod-e2e", root).iter_frames())
    return [i for i in items if isinstance(i, Frame)], [i for i in items if isinstance(i, ReaderIssue)]


def assert_rest_intact(wod, frames, lost: set[str]):
    expected = [t for t in wod.frames if t.key not in lost]
    assert [str(f.key) for f in frames] == [t.key for t in expected]
    for frame, truth in zip(frames, expected, strict=True):
        np.testing.assert_array_equal(frame.past_xy, truth.past)
        assert frame.speed_mps == truth.speed_mps


def key_of(wod, name: str) -> str:
    seq, index = name.rsplit("-", 1)
    return f"wod_e2e/{wod.sequences[seq].split}/{seq}/{int(index)}"


def test_a_length_crc_mismatch_skips_only_that_record(wod, root):
    rec = first_training(wod, "015")
    shard = root / rec.shard
    wod_fixtures.flip_byte(shard, rec.offset + 8)  # the length CRC
    frames, issues = read(root)
    current = wod.records[rec.name[:-3] + "020"]
    assert [(i.file, i.record, i.key) for i in issues] == [
        (str(shard), f"offset {rec.offset}", key_of(wod, rec.name)),
        (str(root / current.shard), f"offset {current.offset}", key_of(wod, current.name)),
    ]
    assert "length CRC mismatch" in issues[0].reason and "the record is skipped" in issues[0].reason
    assert issues[1].reason == f"history frame {rec.name} (t = -0.5 s) is absent"
    assert_rest_intact(wod, frames, {key_of(wod, current.name)})


def test_a_corrupt_length_resyncs_at_the_next_valid_record(wod, root):
    rec = min(
        (r for r in wod.records.values() if r.split == "training" and r.name.endswith("-015")),
        key=lambda r: r.offset,
    )
    shard = root / rec.shard
    wod_fixtures.flip_byte(shard, rec.offset + 2)  # the length itself: it now points far past the end
    frames, issues = read(root)
    following = rec.offset + HEADER_SIZE + rec.length + 4
    first = issues[0]
    assert (first.file, first.record) == (str(shard), f"offset {rec.offset}")
    assert (
        "length CRC mismatch" in first.reason and f"next valid record at offset {following}" in first.reason
    )
    assert {i.key for i in issues[1:]} == wod_fixtures.dependent_keys(wod, rec.name)
    assert_rest_intact(wod, frames, wod_fixtures.dependent_keys(wod, rec.name))


def test_a_data_crc_mismatch_is_reported_by_the_frame_that_needs_the_record(wod, root):
    rec = first_training(wod, "015")
    shard = root / rec.shard
    wod_fixtures.flip_byte(shard, rec.offset + HEADER_SIZE + rec.length // 2)  # inside a JPEG
    frames, issues = read(root)
    (issue,) = issues
    assert (issue.file, issue.record) == (str(shard), f"offset {rec.offset}")
    assert issue.reason.startswith("data CRC mismatch") and f"history frame {rec.name}" in issue.reason
    assert issue.key == key_of(wod, rec.name[:-3] + "020")
    assert_rest_intact(wod, frames, {issue.key})


def test_a_truncated_record_at_the_end_of_a_shard(wod, root):
    shard_name = wod.shards[0].name
    last = max((r for r in wod.records.values() if r.shard == shard_name), key=lambda r: r.offset)
    shard = root / shard_name
    shard.write_bytes(shard.read_bytes()[:-10])
    frames, issues = read(root)
    assert (issues[0].file, issues[0].record, issues[0].key) == (
        str(shard),
        f"offset {last.offset}",
        key_of(wod, last.name),
    )
    assert issues[0].reason.startswith("truncated record")
    lost = wod_fixtures.dependent_keys(wod, last.name)
    assert {i.key for i in issues[1:]} == lost and all(last.name in i.reason for i in issues[1:])
    assert_rest_intact(wod, frames, lost)


def test_a_truncated_header_at_the_end_of_a_shard(wod, root):
    shard = root / wod.shards[1].name
    size = shard.stat().st_size
    with shard.open("ab") as fh:
        fh.write(b"\x05\x00\x00\x00\x00")
    frames, issues = read(root)
    assert [(i.file, i.record, i.reason) for i in issues] == [
        (str(shard), f"offset {size}", "truncated record: 5 of 12 header bytes at the end of the file")
    ]
    assert_rest_intact(wod, frames, set())


def test_records_that_are_not_e2ed_frames(wod, root):
    shard = root / wod.shards[2].name
    payloads = [data for _, data in wod_fixtures.shard_records(shard)]
    no_images = proto.E2EDFrame()
    no_images.frame.context.name = "feedbeef-001"
    no_name = proto.E2EDFrame()
    no_name.frame.images.add(name=1, image=b"\xff\xd8")
    bad = [b"this is not an E2EDFrame at all", no_images.SerializeToString(), no_name.SerializeToString()]
    for position, data in zip((1, 3, 5), bad, strict=True):
        payloads.insert(position, data)
    offsets = wod_fixtures.write_shard(shard, payloads)
    frames, issues = read(root)
    assert [(i.file, i.record) for i in issues] == [(str(shard), f"offset {offsets[p]}") for p in (1, 3, 5)]
    assert issues[0].reason.startswith("not an E2EDFrame: protobuf decoding failed")
    assert issues[1].reason == "not an E2EDFrame: frame.images is empty"
    assert issues[2].reason == "not an E2EDFrame: no frame.context.name"
    assert_rest_intact(wod, frames, set())


def _rewrite(root, rec, change):
    """Rewrite the shard holding ``rec`` with ``change(payload)`` applied to it (None drops it)."""
    shard = root / rec.shard
    payloads = []
    for offset, data in wod_fixtures.shard_records(shard):
        new = change(data) if offset == rec.offset else data
        if new is not None:
            payloads.append(new)
    offsets = wod_fixtures.write_shard(shard, payloads)
    return shard, offsets


def offset_of(shard, name: str) -> int:
    """The byte offset of the record of frame ``name`` in a (rewritten) shard."""
    return next(
        off
        for off, d in wod_fixtures.shard_records(shard)
        if proto.E2EDFrame.FromString(d).frame.context.name == name
    )


def the_one_issue(wod, root, shard, name: str):
    """Read the dataset; exactly one issue, naming the shard, the offset of ``name`` and its frame."""
    frames, issues = read(root)
    (issue,) = issues
    assert (issue.file, issue.record, issue.key) == (
        str(shard),
        f"offset {offset_of(shard, name)}",
        key_of(wod, name),
    )
    return frames, issue


def test_a_missing_camera(wod, root):
    rec = first_training(wod, "015")

    def drop_rear(data):
        msg = proto.E2EDFrame.FromString(data)
        kept = [im for im in msg.frame.images if im.name != proto.CAMERA_VALUES["REAR"]]
        del msg.frame.images[:]
        msg.frame.images.extend(kept)
        return msg.SerializeToString()

    shard, _ = _rewrite(root, rec, drop_rear)
    new_offset = offset_of(shard, rec.name)
    frames, issues = read(root)
    (issue,) = issues
    assert (issue.file, issue.record) == (str(shard), f"offset {new_offset}")
    assert issue.reason.startswith("missing camera image: no REAR in frame.images")
    assert issue.key == key_of(wod, rec.name[:-3] + "020")
    assert_rest_intact(wod, frames, {issue.key})


def test_a_missing_history_frame(wod, root):
    rec = first_training(wod, "015")
    _rewrite(root, rec, lambda data: None)
    current = wod.records[rec.name[:-3] + "020"]
    frames, issue = the_one_issue(wod, root, root / current.shard, current.name)
    assert issue.reason == f"history frame {rec.name} (t = -0.5 s) is absent"
    assert_rest_intact(wod, frames, {issue.key})


def test_strict_makes_bad_input_fatal_and_the_run_records_it_otherwise(wod, root, tmp_path, scripted_engine):
    rec = first_training(wod, "015")
    wod_fixtures.flip_byte(root / rec.shard, rec.offset + HEADER_SIZE + rec.length // 2)
    runner = CliRunner()
    strict = runner.invoke(app, ["datasets", "dump", "wod-e2e", "--root", str(root), "--strict"])
    assert strict.exit_code == 1
    assert (
        rec.shard in strict.output
        and f"offset {rec.offset}" in strict.output
        and "data CRC mismatch" in strict.output
    )
    relaxed = runner.invoke(app, ["datasets", "dump", "wod-e2e", "--root", str(root)])
    assert relaxed.exit_code == 0 and len(relaxed.stdout.splitlines()) == len(wod.frames) - 1
    run_args = [
        "run",
        "--dataset",
        "wod-e2e",
        "--root",
        str(root),
        "--engine",
        "scripted",
        "--model",
        "m",
        "--format",
        "json",
    ]
    assert runner.invoke(app, [*run_args, "--store", str(tmp_path / "s1"), "--strict"]).exit_code == 1
    result = runner.invoke(app, [*run_args, "--store", str(tmp_path / "s2")])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["bad_input"] == 1
    from poutine_label.store import CaptionStore

    rows = (
        CaptionStore.open(tmp_path / "s2")
        .connect()
        .execute("SELECT source, reason FROM frames WHERE status = 'bad_input'")
        .fetchall()
    )
    assert rows == [(f"{root / rec.shard} [offset {rec.offset}]", rows[0][1])] and "data CRC" in rows[0][1]


@pytest.mark.parametrize("field", ["vel_x", "pos_y"])
def test_a_non_finite_decoded_value_skips_only_that_frame(wod, root, field):
    """A NaN speed or coordinate in a well-formed record is refused by the frame's column model."""
    rec = first_training(wod, "020")

    def poison(data):
        msg = proto.E2EDFrame.FromString(data)
        values = getattr(msg.past_states, field)
        values[len(values) - 1] = float("nan")
        return msg.SerializeToString()

    shard, _ = _rewrite(root, rec, poison)
    frames, issue = the_one_issue(wod, root, shard, rec.name)
    assert "finite" in issue.reason
    assert_rest_intact(wod, frames, {issue.key})
