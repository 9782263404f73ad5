"""Run the recipes ``export`` writes, per trainer, in a fresh virtual environment: one JSON line per
(trainer, task) on stdout.

``python -m bench.trainer_smoke [--trainers trl,llamafactory,swift,verl] [--keep-venvs]``

For each trainer: a venv under ``$POUTINE_TRAINER_VENVS`` (default ``build/trainer-venvs``), torch
from the local wheels first, then the trainer at the version of the versions table
(:data:`poutine_label.export.formats.recipes.TRAINERS`), then poutine-label from this checkout;
the demo's WOD-E2E data is exported in the trainer's format (counted with the demo model's
tokenizer) and the recipe the export wrote is run with only :data:`OVERRIDES` (one step, fp32, the
CPU, the demo model, batches a CPU holds). Where a stage cannot train on a CPU (ms-swift's GRPO
rollout, verl), it is checked up to the trainer's own dataset code and the reward
(:mod:`bench.trainer_probe`). Keys: trainer, task, version, steps, loss, dataset_rows, reward,
error (the exact line, or null). Too heavy for ``.ci/run``: run it whenever export or a recipe changes.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from poutine_label.export.formats.recipes import TRAINERS

REPO = Path(__file__).resolve().parent.parent
TORCH = ["torch==2.14.1", "torchvision==0.29.1"]  # on this machine kind's disk (pip takes them from there)
DEMO_MODEL = "{model}"  # replaced by the demo's tiny model folder
# Every change a CPU and the tiny model need, and nothing else: (trainer, task) -> recipe arguments.
OVERRIDES: dict[tuple[str, str], list[str]] = {
    ("trl", "sft"): [
        f"model={DEMO_MODEL}",
        "max_steps=1",
        "bf16=false",
        "use_cpu=true",
        "per_device_train_batch_size=2",
        "save_strategy=no",
        "report_to=[]",
    ],
    ("trl", "grpo"): [
        "max_steps=1",
        "bf16=false",
        "use_cpu=true",
        "per_device_train_batch_size=2",
        "num_generations=2",
        "max_completion_length=8",
        "save_strategy=no",
        "report_to=[]",
    ],
    ("llamafactory", "sft"): [
        f"model_name_or_path={DEMO_MODEL}",
        "max_steps=1",
        "bf16=false",
        "per_device_train_batch_size=1",
        "report_to=none",
        "overwrite_output_dir=true",
    ],
    ("swift", "sft"): [
        "--model",
        DEMO_MODEL,
        "--max_steps",
        "1",
        "--torch_dtype",
        "float32",
        "--per_device_train_batch_size",
        "1",
        "--report_to",
        "none",
    ],
}
# Stages checked up to the dataset and the reward (no CPU path): (trainer, task).
PROBED = {("swift", "grpo"), ("verl", "sft"), ("verl", "grpo")}
TASKS = {"trl": ["sft", "grpo"], "llamafactory": ["sft"], "swift": ["sft", "grpo"], "verl": ["sft", "grpo"]}
RECIPES = {
    "trl": "trl_train.py",
    "llamafactory": "llamafactory_sft.yaml",
    "swift": "swift_train.sh",
    "verl": "verl_train.sh",
}


def sh(cmd: list[str], log: Path, env: dict[str, str] | None = None, cwd: Path = REPO) -> tuple[int, str]:
    """Run ``cmd`` with its output in ``log``; the exit code and the output."""
    with log.open("a", encoding="utf-8") as fh:
        fh.write(f"$ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.run(
            cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        fh.write(proc.stdout)
    return proc.returncode, proc.stdout


def error_line(output: str) -> str:
    """The line that says what failed (the last exception line, else the last line)."""
    lines = [line for line in output.splitlines() if line.strip()]
    for line in reversed(lines):
        if re.match(r"^[\w.]*(Error|Exception)\b", line) or line.startswith("error:"):
            return line.strip()
    return lines[-1].strip() if lines else "no output"


def demo(work: Path, log: Path) -> tuple[Path, Path, Path]:
    """The demo folder with the WOD-E2E captions stored (kept between runs: the tiny model is slow)."""
    folder = work / "demo"
    store, model, root = (
        folder / "store",
        folder / "models" / "tiny-qwen2.5-vl-random",
        folder / "data" / "wod-e2e",
    )
    if not (folder / "captioned").is_file():
        shutil.rmtree(folder, ignore_errors=True)
        cli = [sys.executable, "-m", "poutine_label"]
        for cmd in (
            [*cli, "demo", str(folder)],
            [
                *cli,
                "run",
                "--dataset",
                "wod-e2e",
                "--root",
                str(root),
                "--store",
                str(store),
                "--model",
                str(model),
            ],
        ):
            code, out = sh(cmd, log)
            if code:
                raise SystemExit(f"the demo failed: {error_line(out)} (see {log})")
        (folder / "captioned").write_text("")
    return store, model, root


def export(trainer: str, work: Path, demo_dirs: tuple[Path, Path, Path], log: Path) -> Path:
    store, model, root = demo_dirs
    out = work / f"export-{trainer}"
    shutil.rmtree(out, ignore_errors=True)
    cli = [sys.executable, "-m", "poutine_label", "export"]
    common = ["--out", str(out), "--format", trainer, "--tokenizer", str(model)]
    cmds = [[*cli, "sft", "--store", str(store), "--dataset", "wod-e2e", *common]]
    if "grpo" in TASKS[trainer]:
        cmds.append([*cli, "grpo", "--dataset", "wod-e2e", "--root", str(root), "--held-out", "1", *common])
    for cmd in cmds:
        code, output = sh(cmd, log)
        if code:
            raise SystemExit(f"export failed: {error_line(output)} (see {log})")
    return out


def venv(trainer: str, base: Path, log: Path) -> tuple[Path | None, str | None]:
    """A fresh venv with torch, the trainer at its table version, and poutine-label; or the error."""
    spec = TRAINERS[trainer]
    path = base / f"{trainer}-{spec.version}"
    shutil.rmtree(path, ignore_errors=True)
    py = path / "bin" / "python"
    steps = [
        [sys.executable, "-m", "venv", str(path)],
        [str(py), "-m", "pip", "install", "-q", *TORCH],
        [str(py), "-m", "pip", "install", "-q", spec.requirement, *spec.extras],
        [str(py), "-m", "pip", "install", "-q", "-e", str(REPO)],
    ]
    for cmd in steps:
        code, output = sh(cmd, log)
        if code:
            return None, error_line(output)
    return path, None


def _trainer_state(run_dir: Path) -> dict[str, Any]:
    states = sorted(glob.glob(f"{run_dir}/**/trainer_state.json", recursive=True), key=os.path.getmtime)
    return json.loads(Path(states[-1]).read_text()) if states else {}


def _rows(output: str) -> int | None:
    """The rows the trainer's dataset code loaded, as the trainer logs them (HF Trainer, ms-swift)."""
    found = re.findall(r"Num examples = ([\d,]+)", output) or re.findall(
        r"(?s)train_dataset: Dataset\(\{.*?num_rows: (\d+)", output
    )
    return int(found[0].replace(",", "")) if found else None


def train(trainer: str, task: str, env_dir: Path, export_dir: Path, model: Path, log: Path) -> dict[str, Any]:
    """Run the recipe's stage with the overrides; steps, loss and rows from the trainer's own records."""
    recipe = export_dir / RECIPES[trainer]
    extra = [a.replace(DEMO_MODEL, str(model)) for a in OVERRIDES[(trainer, task)]]
    env = {**os.environ, "PATH": f"{env_dir / 'bin'}:{os.environ['PATH']}", "CUDA_VISIBLE_DEVICES": ""}
    env.pop("PYTHONPATH", None)
    if trainer == "trl":
        cmd = [str(env_dir / "bin" / "python"), str(recipe), task, *extra]
    elif trainer == "llamafactory":
        cmd = [str(env_dir / "bin" / "llamafactory-cli"), "train", str(recipe), *extra]
    else:
        cmd = ["bash", str(recipe), task, *extra]
    code, output = sh(cmd, log, env, export_dir)
    result: dict[str, Any] = {
        "steps": 0,
        "loss": None,
        "dataset_rows": _rows(output),
        "reward": None,
        "error": None,
    }
    if code:
        result["error"] = error_line(output)
        return result
    reports = [json.loads(line) for line in output.splitlines() if line.startswith('{"stage"')]
    if reports:  # the TRL recipe prints its own
        result |= {k: reports[-1][k] for k in ("steps", "loss", "dataset_rows")}
    else:
        state = _trainer_state(export_dir / "runs" / f"{trainer}-{task}")
        losses = [h.get("train_loss", h.get("loss")) for h in state.get("log_history", [])]
        result |= {
            "steps": state.get("global_step", 0),
            "loss": next((x for x in reversed(losses) if x is not None), None),
        }
    return result


def probe(trainer: str, task: str, env_dir: Path, export_dir: Path, model: Path, log: Path) -> dict[str, Any]:
    """The trainer's own dataset code and the reward, in the trainer's venv (bench.trainer_probe)."""
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": str(REPO)}
    cmd = [
        str(env_dir / "bin" / "python"),
        "-m",
        "bench.trainer_probe",
        trainer,
        task,
        str(export_dir),
        str(model),
    ]
    code, output = sh(cmd, log, env)
    lines = [line for line in output.splitlines() if line.startswith("{")]
    if code or not lines:
        return {"dataset_rows": None, "reward": None, "error": error_line(output)}
    return json.loads(lines[-1])


def run_trainer(
    trainer: str, work: Path, venvs: Path, demo_dirs: tuple[Path, Path, Path], keep: bool
) -> None:
    log = work / f"{trainer}.log"
    log.unlink(missing_ok=True)
    version = TRAINERS[trainer].version
    export_dir = export(trainer, work, demo_dirs, log)
    env_dir, error = venv(trainer, venvs, log)
    for task in TASKS[trainer]:
        line: dict[str, Any] = {
            "trainer": trainer,
            "task": task,
            "version": version,
            "steps": 0,
            "loss": None,
        }
        line |= {"dataset_rows": None, "reward": None, "error": error}
        if env_dir is not None:
            if (trainer, task) in PROBED:
                line |= {"error": None, **probe(trainer, task, env_dir, export_dir, demo_dirs[1], log)}
            else:
                line |= train(trainer, task, env_dir, export_dir, demo_dirs[1], log)
                if task == "grpo" and line["error"] is None:
                    line["reward"] = probe(trainer, task, env_dir, export_dir, demo_dirs[1], log).get(
                        "reward"
                    )
        print(json.dumps(line), flush=True)
    if env_dir is not None and not keep:
        shutil.rmtree(env_dir, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trainers", default="trl,llamafactory,swift,verl")
    parser.add_argument("--keep-venvs", action="store_true", help="keep each trainer's venv")
    parser.add_argument("--work", type=Path, default=REPO / "build" / "trainer-smoke")
    args = parser.parse_args()
    venvs = Path(os.environ.get("POUTINE_TRAINER_VENVS", REPO / "build" / "trainer-venvs"))
    args.work.mkdir(parents=True, exist_ok=True)
    venvs.mkdir(parents=True, exist_ok=True)
    demo_dirs = demo(args.work, args.work / "demo.log")
    for trainer in args.trainers.split(","):
        if trainer not in TASKS:
            raise SystemExit(f"no trainer {trainer!r}: {', '.join(TASKS)}")
        run_trainer(trainer, args.work, venvs, demo_dirs, args.keep_venvs)


if __name__ == "__main__":
    main()
