"""CoVLA's prompt variant ships with the CoVLA reader (``Reader.prompt_variants``), not in the core's
``prompts/``: the rendered prompts and the caption ids are those the core's folder gave before the move.

The golden digests below were computed by running :func:`_digests` on the commit before the move
(89966e0, when ``prompts/*/prompt.toml`` still held ``[variants.covla]``), then again after it: the
same values. They are digests of real renders, not written by hand; a change of any CoVLA prompt
text, of the variant's name or of its variables changes them (and every CoVLA caption id).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

from poutine_label_covla.reader import PROMPT_VARIANT, CovlaReader
from poutine_label_covla.synthetic import write_covla_dataset

from poutine_label.export.sft import load_sft_prompts
from poutine_label.frames import Frame
from poutine_label.identity import caption_id
from poutine_label.images import ImagePolicy
from poutine_label.plugins import SamplingParams, open_reader
from poutine_label.prompts import load_prompt, render_annotation_prompt
from poutine_label.resources import prompts_dir

GOLDEN = {
    "annotation_hash": "b2:4ff690adebc1f7472c12d6605411977b93cb6208fd33f9dfa0d5e3c79d15778b",
    "annotation_system": "585b2a630721317745ff768b187617b73d244b78d050567f1fc6d9e27d46dbac",
    "sft_cot_system": "094329541c85b9affebef8fd7b94c93fe71977e60b887648d71747a5083f2087",
    "sft_trajectory_system": "73d3a7a051b501778b7213835173117e33fbbe18d980ee2dd47a87e12f463aa5",
    "messages": "17db331b38d1917fa3dd61c5843db32ddf581942737e710d94025a09387d6e75",
    "ids": "35969275a5e2048c38dc8040d586984bec2d4541c4d899be8dadc11f99476e4d",
}


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _digests(directory: Path) -> dict[str, Any]:
    """The CoVLA prompts rendered (annotation system and user turns of three frames, the SFT system
    prompts) and the caption ids of three frames of a generated release, as digests."""
    template = load_prompt("annotation", PROMPT_VARIANT)
    sft = load_sft_prompts(PROMPT_VARIANT)
    truth = write_covla_dataset(directory, scenarios=("straight_speed",))
    frames = [f for f in open_reader("covla", truth.root).iter_frames() if isinstance(f, Frame)][:3]
    policy = ImagePolicy()
    messages = [render_annotation_prompt(f, policy, decode_images=False).text_only_messages() for f in frames]
    model = {"name": "m", "revision": "r"}
    ids = [caption_id(f, template, "schema", model, SamplingParams(), policy) for f in frames]
    return {
        "annotation_hash": template.hash,
        "annotation_system": _sha(template.render_system()),
        "sft_cot_system": _sha(sft.cot_system),
        "sft_trajectory_system": _sha(sft.trajectory_system),
        "messages": _sha(json.dumps(messages, sort_keys=True)),
        "ids": _sha(json.dumps(ids)),
    }


def test_the_covla_prompts_and_caption_ids_are_those_of_before_the_move(tmp_path):
    assert _digests(tmp_path) == GOLDEN


def test_the_variant_ships_with_the_reader_and_the_core_folder_has_none():
    assert set(CovlaReader.prompt_variants) == {"annotation", "sft"}
    for name in ("annotation", "sft"):
        assert set(CovlaReader.prompt_variants[name]) == {PROMPT_VARIANT}
        manifest = tomllib.loads((prompts_dir() / name / "prompt.toml").read_text(encoding="utf-8"))
        assert set(manifest["variants"]) == {"default"}, manifest["variants"]


LAZY = """
import json, sys
from poutine_label.prompts import load_prompt
from poutine_label.export.sft import load_sft_prompts
load_prompt("annotation", "covla").render_system()
load_sft_prompts("covla")
print(json.dumps(sorted(m for m in sys.modules if m.startswith("poutine_label_"))))
"""


def test_the_covla_variant_loads_the_covla_reader_alone():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    result = subprocess.run(
        [sys.executable, "-c", LAZY], capture_output=True, text=True, env=env, timeout=120, check=False
    )
    assert result.returncode == 0, result.stderr
    loaded = json.loads(result.stdout.strip().splitlines()[-1])
    assert "poutine_label_covla.reader" in loaded
    assert not [m for m in loaded if m.startswith("poutine_label_wod_e2e")], loaded
