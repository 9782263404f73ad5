"""Every format loads with Hugging Face ``datasets`` and renders through Qwen2.5-VL's chat template."""

from __future__ import annotations

import json

import numpy as np
import pytest

datasets = pytest.importorskip("datasets")
pytest.importorskip("transformers")

from export_fixtures import (  # noqa: E402
    DEFAULT_SYSTEM,
    VISION_BLOCK,
    export,
    processor,
    render,
    string_to_typed,
    wod_dataset,
    wod_store,
)

from poutine_label.export.formats import typed_blocks  # noqa: E402
from poutine_label.export.formats.llamafactory import dataset_info_entry  # noqa: E402
from poutine_label.export.sft import load_sft_prompts  # noqa: E402

PAPER_COT = load_sft_prompts().cot_system
PAPER_TRAJECTORY = load_sft_prompts().trajectory_system
SFT_FILES = {
    "swift": "sft.jsonl",
    "llamafactory": "sft.json",
    "trl": "sft.trl.parquet",
    "verl": "sft.verl.parquet",
}
GRPO_FILES = {"swift": "grpo-train.jsonl", "trl": "grpo-train.trl.parquet", "verl": "grpo-train.verl.parquet"}


def _load(path):
    kind = "parquet" if path.suffix == ".parquet" else "json"
    return datasets.load_dataset(kind, data_files=str(path), split="train")


@pytest.fixture(scope="module")
def sft_exports(tmp_path_factory):
    """All four SFT formats into one folder: half the frames, captions on half of those."""
    out = tmp_path_factory.mktemp("formats-sft")
    store = str(wod_store(tmp_path_factory))
    summaries = {}
    for fmt in SFT_FILES:
        summaries[fmt] = export(
            "sft",
            "--store",
            store,
            "--out",
            str(out),
            "-f",
            fmt,
            "--fraction",
            "0.7",
            "--caption-share",
            "0.5",
        )
    return out, summaries


@pytest.fixture(scope="module")
def grpo_exports(tmp_path_factory):
    out = tmp_path_factory.mktemp("formats-grpo")
    root = str(wod_dataset(tmp_path_factory).root)
    summaries = {
        fmt: export("grpo", "-d", "wod-e2e", "--root", root, "--out", str(out), "-f", fmt)
        for fmt in GRPO_FILES
    }
    return out, summaries


def _typed(fmt: str, messages):
    return messages if fmt == "trl" else string_to_typed(messages)


def _pil_count(images) -> int:
    return sum(hasattr(img, "size") for img in images)


@pytest.mark.parametrize("fmt", list(SFT_FILES))
def test_sft_format_loads_and_renders_with_one_image_block_per_image(fmt, sft_exports, tiny_model_dir):
    out, summaries = sft_exports
    summary = summaries[fmt]
    extra = ["dataset_info.json"] if fmt == "llamafactory" else []  # the writer's extra file
    assert summary["files"] == [SFT_FILES[fmt], *extra] and summary["cot"] > 0 and summary["trajectory"] > 0
    ds = _load(out / SFT_FILES[fmt])
    assert len(ds) == summary["samples"]
    proc = processor(tiny_model_dir)
    kinds = set()
    for row in ds:
        messages = row["messages"]
        if fmt in ("trl", "verl"):
            assert _pil_count(row["images"]) == len(row["images"]) == 3  # embedded bytes -> PIL
            assert all(max(img.size) <= 512 for img in row["images"])
        else:
            assert all((out / p).is_file() and not p.startswith("/") for p in row["images"])
        text = render(proc, _typed(fmt, messages))
        assert text.count(VISION_BLOCK) == len(row["images"]) == 3
        assert DEFAULT_SYSTEM not in text
        system = messages[0]["content"] if fmt != "trl" else messages[0]["content"][0]["text"]
        assert system in (PAPER_COT, PAPER_TRAJECTORY) and system in text
        assert "front view, t=0.0s <|vision_start|><|image_pad|><|vision_end|>, front-left view" in text
        kinds.add(len(messages))
    assert kinds == {3, 9}


def test_trl_blocks_are_exact_after_a_round_trip(sft_exports, tiny_model_dir):
    out, _ = sft_exports
    ds = _load(out / SFT_FILES["trl"])
    assert isinstance(ds.features["images"], datasets.List) and isinstance(
        ds.features["images"].feature, datasets.Image
    )
    for row in ds:
        for message in row["messages"]:
            assert set(message) == {"role", "content"}
            for block in message["content"]:
                assert block == {"type": "image"} or (set(block) == {"type", "text"} and block["text"])
    # the same sample as ms-swift's string form, split at the tags
    swift = {r["frame_key"]: r for r in _load(out / SFT_FILES["swift"])}
    row = ds[0]
    assert row["messages"][1]["content"] == typed_blocks(swift[row["frame_key"]]["messages"][1]["content"])
    # and the processor turns the rendered text and the embedded images into matching tokens
    proc = processor(tiny_model_dir)
    inputs = proc(text=[render(proc, row["messages"])], images=row["images"], return_tensors="pt")
    grid = inputs["image_grid_thw"]
    pad = proc.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert grid.shape == (3, 3)
    assert int((inputs["input_ids"] == pad).sum()) == int(grid.prod(dim=1).sum()) // 4


def test_llamafactory_entry_names_the_file_with_the_system_tag(sft_exports):
    out, _ = sft_exports
    info = json.loads((out / "dataset_info.json").read_text())
    assert info == {"sft": dataset_info_entry("sft.json")}
    assert info["sft"]["formatting"] == "sharegpt" and info["sft"]["tags"]["system_tag"] == "system"
    rows = json.loads((out / "sft.json").read_text())  # a JSON array, like LLaMA-Factory's mllm_demo.json
    for row in rows:
        roles = [m["role"] for m in row["messages"]]
        assert roles[0] == "system" and len(roles[1:]) % 2 == 0
        assert sum(m["content"].count("<image>") for m in row["messages"]) == len(row["images"])
    manifest = json.loads((out / "export.json").read_text())
    assert set(manifest["exports"]) == {f"sft.{f}" for f in SFT_FILES}


def test_images_are_written_once_and_shared_by_the_formats(sft_exports):
    out, summaries = sft_exports
    files = {p.relative_to(out).as_posix() for p in (out / "images").rglob("*.jpg")}
    referenced = set()
    for fmt in ("swift", "llamafactory"):
        for row in _load(out / SFT_FILES[fmt]):
            referenced.update(row["images"])
    assert referenced == files
    assert summaries["trl"]["images"] == len(files)


@pytest.mark.parametrize("fmt", list(GRPO_FILES))
def test_grpo_format_loads_and_renders_the_prompt(fmt, grpo_exports, tiny_model_dir, tmp_path_factory):
    out, summaries = grpo_exports
    truth = wod_dataset(tmp_path_factory)
    rated = {f.key: f for f in truth.frames if f.preference}
    ds = _load(out / GRPO_FILES[fmt])
    assert len(ds) == summaries[fmt]["samples"]["train"] == len(rated) == 5
    proc = processor(tiny_model_dir)
    for row in ds:
        prompt = row["prompt"] if fmt != "swift" else row["messages"]
        assert [m["role"] for m in prompt] == ["system", "user"]
        text = render(proc, _typed(fmt, prompt), generation_prompt=True)
        assert text.count(VISION_BLOCK) == len(row["images"]) == 3
        assert DEFAULT_SYSTEM not in text and PAPER_TRAJECTORY in text
        assert text.endswith("<|im_start|>assistant\n")
        if fmt == "verl":
            assert row["data_source"] == "wod_e2e_rfs" and row["ability"] == "driving"
            assert row["reward_model"]["style"] == "rule"
            truth_json = json.loads(row["reward_model"]["ground_truth"])
            key = row["extra_info"]["frame_key"]
            trajectories, scores, speed = (
                truth_json["trajectories"],
                truth_json["scores"],
                truth_json["init_speed"],
            )
            assert (
                row["extra_info"]["split"] == "train"
                and row["extra_info"]["frame_index"] == rated[key].frame_index
            )
        else:
            key = row["frame_key"]
            trajectories, scores, speed = row["rfs_trajectories"], row["rfs_scores"], row["rfs_init_speed"]
            assert row["scenario_id"] == rated[key].seq_id and row["frame_index"] == rated[key].frame_index
            assert row["category"] == rated[key].category
            assert row["solution"].startswith("Future trajectory: [")
        frame = rated[key]
        assert len(trajectories) == len(scores) == 3
        assert all(len(t) == 20 and all(len(p) == 2 for p in t) for t in trajectories)
        assert scores == [s for s, _ in frame.preference]
        assert speed == pytest.approx(frame.speed_mps)
        assert np.allclose(trajectories[0], frame.preference[0][1][:20])
    helper = {"swift": "swift_rfs_plugin.py", "verl": "verl_reward.py"}.get(fmt)
    if helper:
        assert summaries[fmt]["files"]["reward"] == helper and (out / helper).is_file()
