"""Inside one trainer's virtual environment: load an export through the trainer's own dataset code
and call the reward on one sample the way the trainer calls it; one JSON line on stdout.

Run by ``python -m bench.trainer_smoke`` (never in the project's environment): ``python -m
bench.trainer_probe TRAINER TASK EXPORT_DIR MODEL_DIR``. The recipe's settings are read from the
recipe the export wrote (verl's ``data.*``), so the probe checks the recipe, not a copy of it.
"""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path
from typing import Any


def _module(path: Path) -> Any:
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def recipe_settings(recipe: Path, stage: str, prefix: str) -> dict[str, str]:
    """The ``PREFIX.key=value`` settings of one stage of a bash recipe."""
    text = recipe.read_text(encoding="utf-8")
    body = text.split(f"\n{stage})\n", 1)[1].split("\n  ;;\n", 1)[0]
    return dict(re.findall(rf"(?<![\w.]){re.escape(prefix)}\.([\w.]+)=(\S+)", body))


def _value(text: str) -> Any:
    try:
        return json.loads(text.lower() if text in ("True", "False") else text)
    except json.JSONDecodeError:
        return text


def verl_probe(task: str, export: Path, model: str) -> dict[str, Any]:
    from omegaconf import OmegaConf
    from transformers import AutoProcessor, AutoTokenizer

    data = {k: _value(v) for k, v in recipe_settings(export / "verl_train.sh", task, "data").items()}
    config = OmegaConf.create(data)
    tokenizer, processor = AutoTokenizer.from_pretrained(model), AutoProcessor.from_pretrained(model)
    files = [data["train_files"]] if isinstance(data["train_files"], str) else data["train_files"]
    if task == "sft":
        from verl.utils.dataset.multiturn_sft_dataset import MultiTurnSFTDataset

        sft = MultiTurnSFTDataset(files, tokenizer, config, processor=processor)
        sft[0]  # tokenises the first conversation with its images
        return {"dataset_rows": len(sft), "reward": None}
    from verl.utils.dataset.rl_dataset import RLHFDataset

    rl = RLHFDataset(data_files=files, tokenizer=tokenizer, config=config, processor=processor)
    row = rl[0]
    reward = _module(export / "verl_reward.py").compute_score(
        data_source=row["data_source"],
        solution_str=_solution(row["reward_model"]["ground_truth"]),
        ground_truth=row["reward_model"]["ground_truth"],
        extra_info=row.get("extra_info"),
    )
    return {"dataset_rows": len(rl), "reward": reward["score"] if isinstance(reward, dict) else reward}


def _solution(ground_truth: str) -> str:
    """The top-rated trajectory of a row's ground truth, as the model would answer it."""
    from poutine_label.export.sft import load_sft_prompts, trajectory_text
    from poutine_label.metrics import top_rated_trajectory

    truth = json.loads(ground_truth)
    prompts = load_sft_prompts()
    top = top_rated_trajectory(truth["trajectories"], truth["scores"])
    return prompts.trajectory_prefix + trajectory_text(top, prompts.decimals)


def swift_probe(export: Path) -> dict[str, Any]:
    """ms-swift GRPO up to the dataset and the reward plugin (its CPU rollout does not run)."""
    try:
        from swift.dataset import load_dataset  # ms-swift 4
    except ImportError:
        from swift.llm import load_dataset  # ms-swift 3
    train, _ = load_dataset([str(export / "grpo-train.jsonl")])
    _module(export / "swift_rfs_plugin.py")
    from swift.rewards import orms

    row = json.loads((export / "grpo-train.jsonl").read_text().splitlines()[0])
    columns = {k: [v] for k, v in row.items() if k.startswith("rfs_")}
    reward = orms["rfs"]()(completions=[row["solution"]], **columns)
    return {"dataset_rows": len(train), "reward": float(reward[0])}


def trl_reward(export: Path) -> float:
    import pyarrow.parquet as pq

    from poutine_label.rewards import rfs_reward

    row = pq.read_table(export / "grpo-train.trl.parquet").to_pylist()[0]
    columns = {k: [v] for k, v in row.items() if k.startswith("rfs_")}
    return float(rfs_reward([row["solution"]], **columns)[0])


def main(argv: list[str]) -> None:
    trainer, task, export, model = argv
    out: dict[str, Any]
    if trainer == "verl":
        out = verl_probe(task, Path(export), model)
    elif trainer == "swift":
        out = swift_probe(Path(export))
    else:
        out = {"reward": trl_reward(Path(export))}
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1:])
