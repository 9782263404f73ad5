"""The base install is the core alone: the dataset plugins' heavy dependencies are theirs.

The CoVLA and WOD-E2E readers are distributions of their own under ``plugins/``; the core declares
neither PyAV nor protobuf nor google-crc32c, and every core module imports, and the CLI lists and
reads ``frames-jsonl``, in a process where those packages (and the plugin packages) cannot be
imported at all.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
HEAVY = ("av", "protobuf", "google-crc32c")
PLUGINS = {
    "covla": ("poutine-label-covla", "poutine_label_covla", {"av"}),
    "wod-e2e": ("poutine-label-wod-e2e", "poutine_label_wod_e2e", {"protobuf", "google-crc32c"}),
}


def _names(requirements: list[str]) -> set[str]:
    return {re.split(r"[<>=!~ \[;]", r, maxsplit=1)[0].strip().lower() for r in requirements}


def test_the_core_declares_none_of_the_plugins_dependencies_and_the_plugins_declare_theirs():
    core = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    assert not _names(core["dependencies"]) & set(HEAVY)
    assert set(core["entry-points"]["poutine_label.readers"]) == {"frames-jsonl"}
    for folder, (dist, package, deps) in PLUGINS.items():
        project = tomllib.loads((REPO / "plugins" / folder / "pyproject.toml").read_text(encoding="utf-8"))
        meta = project["project"]
        assert meta["name"] == dist and (REPO / "plugins" / folder / "README.md").is_file()
        assert deps <= _names(meta["dependencies"]) and "poutine-label" in _names(meta["dependencies"])
        assert meta["entry-points"]["poutine_label.readers"] == {folder: f"{package}:{_reader(package)}"}
        assert (REPO / "plugins" / folder / "tests").is_dir()


def _reader(package: str) -> str:
    return {"poutine_label_covla": "CovlaReader", "poutine_label_wod_e2e": "WodE2EReader"}[package]


BLOCKED = """
import importlib.abc, sys

BLOCKED = {"av", "google.protobuf", "google_crc32c", "poutine_label_covla", "poutine_label_wod_e2e"}


class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + ".") for b in BLOCKED):
            raise ImportError(f"{name} is not installed (blocked by the test)")
        return None


sys.meta_path.insert(0, Block())
"""

IMPORT_ALL = """
import importlib, pkgutil, json, sys
import poutine_label

failed = {}
for mod in pkgutil.walk_packages(poutine_label.__path__, "poutine_label."):
    try:
        importlib.import_module(mod.name)
    except ImportError as exc:
        failed[mod.name] = str(exc)
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("av", "google", "google_crc32c"))
print(json.dumps({"failed": failed, "loaded": loaded}))
"""


def _python(code: str, tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    (tmp_path / "sitecustomize.py").write_text(BLOCKED, encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)])}
    return subprocess.run(
        [sys.executable, *(["-c", code] if code else []), *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )


def test_every_core_module_imports_without_the_plugins_dependencies(tmp_path):
    result = _python(IMPORT_ALL, tmp_path)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report == {"failed": {}, "loaded": []}


def test_the_cli_reads_frames_jsonl_without_the_plugins_dependencies(tmp_path, demo_dataset):
    result = _python("", tmp_path, "-m", "poutine_label", "datasets", "dump", "frames-jsonl", "--root",
                     str(demo_dataset.root), "--limit", "2")  # fmt: skip
    assert result.returncode == 0, result.stderr
    rows = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(rows) == 2 and rows[0]["key"].startswith("demo/train/")
    # Loading a plugin whose package is missing is one clear line naming its distribution.
    result = _python(
        "", tmp_path, "-m", "poutine_label", "datasets", "dump", "covla", "--root", str(tmp_path)
    )
    assert result.returncode != 0
    assert "poutine-label-covla" in result.stderr and "Traceback" not in result.stderr
