"""Install throwaway distributions with entry points, to exercise real plugin discovery in tests.

``install_distribution`` writes a dist-info with entry points (and modules) into a folder on
``sys.path``, so a plugin is found exactly as an installed one; ``FAKE_ENGINE_SOURCE`` is the
``scripted`` engine, which answers schema-valid captions by a deterministic policy (options
``mode``, ``fail_after``, ``delay_s``, ...), for end-to-end runs without a model.
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

from poutine_label.plugins import plugins

FAKE_ENGINE_SOURCE = '''
"""A scripted engine for tests: answers from a deterministic policy, counts its calls."""
import json
from pydantic import Field
from poutine_label.plugins import Engine, GenerationResult
from poutine_label.plugins.options import PluginOptions

VALID = {
    "critical_objects": {k: "no" for k in (
        "nearby_vehicle", "pedestrian", "cyclist", "construction", "traffic_element", "weather_condition",
        "road_hazard", "emergency_vehicle", "animal", "special_vehicle", "conflicting_vehicle",
        "door_opening_vehicle")},
    "explanation": "The road ahead is clear, so the expert keeps a steady speed in its lane.",
    "meta_behaviour": {"speed": "keep", "command": "lane_follow"},
}
CALLS = []


class ScriptedOptions(PluginOptions):
    mode: str = Field("valid", description="valid, garbage, length or flaky answers")
    fail_after: int = Field(-1, description="raise an EngineError after this many requests (-1: never)")
    delay_s: float = Field(0.0, ge=0, description="sleep per request")
    wait_for: str | None = Field(None, description="block each call until this file exists")
    # answer options (audit tests)
    explanation: str = Field(VALID["explanation"], description="the answer's explanation")
    explanation_hot: str | None = Field(None, description="the explanation at temperature > 0")
    yes: list[str] = Field([], description="critical objects answered yes")
    speed: str | None = Field(None, description="the answer's meta_behaviour.speed")
    command: str | None = Field(None, description="the answer's meta_behaviour.command")


class ScriptedEngine(Engine):
    description = "test engine with scripted answers"
    Options = ScriptedOptions

    def __init__(self, config):
        super().__init__(config)
        opts = self.options
        self.mode = opts.mode
        self.fail_after = opts.fail_after
        self.delay_s = opts.delay_s
        self.wait_for = opts.wait_for
        self.calls = 0
        self.answer = json.loads(json.dumps(VALID))
        for key in ("speed", "command"):
            if getattr(opts, key) is not None:
                self.answer["meta_behaviour"][key] = getattr(opts, key)
        for name in opts.yes:
            self.answer["critical_objects"][name] = "yes"
        self.answer["explanation"] = opts.explanation
        self.hot = opts.explanation_hot

    def generate(self, requests):
        from poutine_label.errors import EngineError
        import time
        import os
        while self.wait_for and not os.path.exists(self.wait_for):
            time.sleep(0.05)
        out = []
        for req in requests:
            if self.delay_s:
                time.sleep(self.delay_s)
            self.calls += 1
            CALLS.append((req.request_id, req.sampling.temperature))
            if self.fail_after >= 0 and self.calls > self.fail_after:
                raise EngineError("scripted engine failure")
            if self.mode == "garbage":
                text, finish = "not json at all", "stop"
            elif self.mode == "length":
                text, finish = json.dumps(VALID)[:40], "length"
            elif self.mode == "flaky" and req.sampling.temperature == 0.0:
                text, finish = json.dumps({**VALID, "extra": 1}), "stop"
            elif self.hot is not None and req.sampling.temperature > 0:
                text, finish = json.dumps({**self.answer, "explanation": self.hot}), "stop"
            else:
                text, finish = json.dumps(self.answer), "stop"
            out.append(GenerationResult(req.request_id, text, finish, prompt_tokens=100, completion_tokens=50,
                                        latency_s=0.01))
        return out

    def info(self):
        return {"model": self.config.model, "revision": "scripted", "versions": {"scripted": "1"}}
'''


def install_distribution(
    site: Path, name: str, entry_points: dict[str, dict[str, str]], modules: dict[str, str] | None = None
) -> Path:
    """Write ``name``'s dist-info (and modules) under ``site``, put it on sys.path, refresh discovery."""
    site.mkdir(parents=True, exist_ok=True)
    for module, source in (modules or {}).items():
        (site / f"{module}.py").write_text(textwrap.dedent(source), encoding="utf-8")
    dist = site / f"{name.replace('-', '_')}-0.0.1.dist-info"
    dist.mkdir(exist_ok=True)
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.0.1\n", encoding="utf-8")
    lines = []
    for group, eps in entry_points.items():
        lines.append(f"[{group}]")
        lines += [f"{ep} = {value}" for ep, value in eps.items()]
    (dist / "entry_points.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    if str(site) not in sys.path:
        sys.path.insert(0, str(site))
    plugins("poutine_label.readers", refresh=True)
    plugins("poutine_label.engines", refresh=True)
    return dist


def uninstall(site: Path) -> None:
    if str(site) in sys.path:
        sys.path.remove(str(site))
    for mod in [
        m for m, v in sys.modules.items() if getattr(v, "__file__", "") and str(site) in str(v.__file__)
    ]:
        del sys.modules[mod]
    plugins("poutine_label.readers", refresh=True)
    plugins("poutine_label.engines", refresh=True)
