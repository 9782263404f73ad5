"""``run --executor ray`` on a real local Ray cluster: the local executor's rows, actor deaths, bad input.

One Ray instance serves the module (``ray.init(num_cpus=4)``: logical CPUs, so that two engine
actors and the reader tasks fit; the machine may have fewer cores); the 2-CPU cluster test runs
its own in a subprocess (one Ray per process). Ray's worker processes import
this checkout and the test engines through ``PYTHONPATH`` in the job's runtime environment, as a
cluster's workers import an installed poutine-label.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")

from poutine_label.cli.main import app
from poutine_label.errors import DatasetError
from poutine_label.pipeline import RunConfig, RunInterrupted, run
from poutine_label.pipeline.ray_executor import decode_event, encode_event, engine_resources
from poutine_label.store import CaptionStore
from poutine_label.testing.distributions import FAKE_ENGINE_SOURCE, install_distribution, uninstall

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]

# An engine that, once it has answered ``block_after`` requests, writes its pid into ``pid_dir`` and
# waits to be killed; after the test has written ``pid_dir/killed`` it answers normally (the
# restarted actor).
KILLABLE_SOURCE = """
import os
import time
from ray_scripted_mod import ScriptedEngine, ScriptedOptions


class KillableOptions(ScriptedOptions):
    pid_dir: str
    block_after: int


class KillableEngine(ScriptedEngine):
    Options = KillableOptions

    def __init__(self, config):
        super().__init__(config)
        self.pid_dir = self.options.pid_dir
        self.block_after = self.options.block_after

    def generate(self, requests):
        killed = os.path.join(self.pid_dir, "killed")
        if self.calls >= self.block_after and not os.path.exists(killed):
            with open(os.path.join(self.pid_dir, f"pid-{os.getpid()}"), "w") as fh:
                fh.write(str(os.getpid()))
            deadline = time.monotonic() + 120
            while not os.path.exists(killed) and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(30)  # killed meanwhile
        return super().generate(requests)
"""


@pytest.fixture(scope="module")
def ray_site(tmp_path_factory) -> Path:
    site = tmp_path_factory.mktemp("ray-site")
    install_distribution(
        site,
        "poutine-label-raytestplugins",
        {
            "poutine_label.engines": {
                "ray-scripted": "ray_scripted_mod:ScriptedEngine",
                "ray-killable": "ray_killable_mod:KillableEngine",
            }
        },
        {"ray_scripted_mod": FAKE_ENGINE_SOURCE, "ray_killable_mod": KILLABLE_SOURCE},
    )
    yield site
    uninstall(site)


@pytest.fixture(scope="module")
def ray_cluster(ray_site):
    import ray

    path = os.pathsep.join(p for p in (str(ray_site), str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    ray.init(
        num_cpus=4,
        include_dashboard=False,
        runtime_env={
            "env_vars": {"PYTHONPATH": path, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
        },
        logging_level="warning",
        log_to_driver=False,
    )
    yield ray
    ray.shutdown()


def config(dataset, store, **over) -> RunConfig:
    base = dict(
        dataset="frames-jsonl",
        root=dataset.root,
        store=store,
        engine="ray-scripted",
        model="scripted-model",
        executor="ray",
        ray_partitions=2,
    )
    base.update(over)
    return RunConfig(**base)


def captions(store: Path) -> list[tuple[str, str, str]]:
    con = CaptionStore.open(store).connect()
    return con.execute(
        "SELECT frame_key, caption_id, answer_json FROM captions ORDER BY frame_key"
    ).fetchall()


def stored(store: Path, sql: str) -> list[tuple]:
    return CaptionStore.open(store).connect().execute(sql).fetchall()


def test_an_event_row_carries_the_job_with_its_exact_pixels(demo_dataset):
    from poutine_label.images import ImagePolicy
    from poutine_label.pipeline.feeder import FeedSpec, JobEvent, frame_events
    from poutine_label.plugins import ReaderOptions, SamplingParams

    spec = FeedSpec(
        "frames-jsonl",
        str(demo_dataset.root),
        ReaderOptions(),
        None,
        ImagePolicy(),
        SamplingParams(),
        "h",
        {},
    )
    event = next(e for e in frame_events(spec) if isinstance(e, JobEvent))
    row = encode_event(event)
    assert row["kind"] == "job" and isinstance(row["payload"], bytes)
    back = decode_event(row["payload"])
    images = [p["image"] for m in event.job.messages for p in m["content"] if p.get("type") == "image"]
    again = [p["image"] for m in back.job.messages for p in m["content"] if p.get("type") == "image"]
    assert images and len(images) == len(again)
    assert all(
        a.size == b.size and a.mode == b.mode and a.tobytes() == b.tobytes()
        for a, b in zip(images, again, strict=True)
    )
    assert back.job.caption_id == event.job.caption_id and back.frame_row == event.frame_row


def test_actor_resources_come_from_the_engine(demo_dataset, tmp_path):
    def gpus(engine, options=None, cluster_gpus=0.0, **over):
        cfg = config(demo_dataset, tmp_path, engine=engine, engine_options=options or {}, **over)
        return engine_resources(cfg, cluster_gpus)["num_gpus"]

    assert gpus("vllm") == 1
    assert gpus("vllm", {"tensor_parallel_size": "4", "distributed_executor_backend": "mp"}) == 4
    assert gpus("transformers", {"device": "cpu"}, cluster_gpus=8) == 0
    assert gpus("transformers", {"device": "cpu"}, cluster_gpus=8) == 0
    assert gpus("transformers", {}, cluster_gpus=0) == 0
    assert gpus("transformers", {}, cluster_gpus=2) == 1
    assert gpus("openai", cluster_gpus=2) == 0
    assert gpus("openai", gpus_per_actor=0.5) == 0.5


def test_a_multi_gpu_vllm_engine_gets_a_placement_group_of_its_tp_x_pp_bundles(
    demo_dataset, tmp_path, monkeypatch
):
    """As ``ray.data.llm`` places vLLM: the ``ray`` executor backend, no GPU on the actor itself,
    and one packed placement group per actor with a GPU bundle per tensor/pipeline-parallel worker."""
    import ray

    from poutine_label.pipeline import ray_executor

    for options, bundles in (
        ({"tensor_parallel_size": "2", "pipeline_parallel_size": "2"}, 4),
        ({"preset": "72b-fp8-2xh100"}, 2),
    ):
        cfg = config(demo_dataset, tmp_path, engine="vllm", engine_options=options)
        actor = engine_resources(cfg)
        assert actor["num_gpus"] == 0 and actor["engine_options"]["distributed_executor_backend"] == "ray"
        made = []
        monkeypatch.setattr(
            ray.util, "placement_group", lambda b, strategy, made=made: made.append((b, strategy)) or "pg"
        )
        monkeypatch.setattr(
            "ray.util.scheduling_strategies.PlacementGroupSchedulingStrategy",
            lambda pg, placement_group_capture_child_tasks: (pg, placement_group_capture_child_tasks),
        )
        assert actor["ray_remote_args_fn"]() == {"scheduling_strategy": ("pg", True)}
        assert made == [([{"GPU": 1, "CPU": 1}] * bundles, "PACK")]
    assert ray_executor.placement_group_strategy is actor["ray_remote_args_fn"].func
    one = engine_resources(config(demo_dataset, tmp_path, engine="vllm"))
    assert one["ray_remote_args_fn"] is None and "distributed_executor_backend" not in one["engine_options"]


def test_ray_run_stores_the_local_runs_caption_ids_and_answers_with_the_tiny_model(
    ray_cluster, runner, demo_dataset, tiny_model_dir, tmp_path
):
    def cli(store, *extra):
        args = [
            "run", "--dataset", "frames-jsonl", "--root", str(demo_dataset.root), "--store", str(store),
            "--model", str(tiny_model_dir), "--engine-opt", "device=cpu", "--format", "json", *extra,
        ]  # fmt: skip
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        return json.loads(result.stdout[result.stdout.index("{") :])

    local = cli(tmp_path / "local", "--workers", "0")
    remote = cli(tmp_path / "ray", "--executor", "ray", "--ray-partitions", "2", "--ray-batch-size", "3")
    counted = ("frames_seen", "skipped", "submitted", "captions", "failures", "bad_input", "already_done")
    assert {k: remote[k] for k in counted} == {k: local[k] for k in counted}
    assert local["captions"] + local["failures"] == 6
    for sql in (
        "SELECT frame_key, caption_id, answer_json FROM captions ORDER BY 1",
        "SELECT frame_key, caption_id, reason, raw_text FROM failures ORDER BY 1",
        "SELECT frame_key, status, reason FROM frames ORDER BY 1",
    ):
        assert stored(tmp_path / "ray", sql) == stored(tmp_path / "local", sql), sql
    record = next(
        r for r in CaptionStore.open(tmp_path / "ray").run_records() if r["run_id"] == remote["run_id"]
    )
    assert record["executor"] == "ray" and record["status"] == "completed"
    assert record["cluster"]["nodes"] and record["cluster"]["resources"]["CPU"] == 4
    assert record["cluster"]["engine_actors"][0]["pid"] != os.getpid()
    again = cli(tmp_path / "ray", "--executor", "ray")
    assert again["already_done"] == local["captions"] + local["failures"] and again["submitted"] == 0


def test_killing_an_engine_actor_mid_run_loses_nothing_and_doubles_nothing(
    ray_cluster, larger_dataset, tmp_path
):
    pid_dir = tmp_path / "pids"
    pid_dir.mkdir()
    store = tmp_path / "store"
    killed: list[int] = []

    def kill_first_blocked_actor() -> None:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            pids = sorted(pid_dir.glob("pid-*"))
            if pids:
                pid = int(pids[0].read_text())
                (pid_dir / "killed").write_text("1")
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_first_blocked_actor, daemon=True)
    killer.start()
    cfg = config(
        larger_dataset,
        store,
        engine="ray-killable",
        engine_options={"pid_dir": str(pid_dir), "block_after": "4"},
        engine_actors=2,
        ray_batch_size=3,
        max_in_flight=3,
    )
    report = run(cfg)
    killer.join(timeout=5)
    assert killed, "no engine actor blocked: the kill did not happen"
    assert report.status == "completed"
    rows = captions(store)
    assert len(rows) == 30 == len({r[0] for r in rows})  # one caption per frame
    raw = stored(
        store,
        "SELECT count(*), count(DISTINCT caption_id) FROM read_parquet('"
        + str(store)
        + "/captions/*/*.parquet')",
    )
    assert raw[0][1] == 30  # the parts may hold a retried caption twice only if flushed before the death
    assert stored(store, "SELECT count(*) FROM frames WHERE status = 'queued'") == [(30,)]
    # A second run (either executor) finds every frame done.
    again = run(config(larger_dataset, store, engine="ray-scripted"))
    assert again.already_done == 30 and again.submitted == 0 and again.captions == 0
    local = run(config(larger_dataset, store, engine="ray-scripted", executor="local"))
    assert local.already_done == 30 and local.submitted == 0
    assert len(captions(store)) == 30


def test_bad_input_is_recorded_as_with_the_local_executor(ray_cluster, demo_dataset, tmp_path):
    root = tmp_path / "data"
    import shutil

    shutil.copytree(demo_dataset.root, root)
    lines = (root / "frames.jsonl").read_text().splitlines()
    lines.insert(2, '{"scenario_id": "demo-00-straight", "frame": "not a frame"')
    (root / "frames.jsonl").write_text("\n".join(lines) + "\n")
    poisoned = type(demo_dataset)(root)

    local = run(config(poisoned, tmp_path / "local", executor="local"))
    remote = run(config(poisoned, tmp_path / "ray"))
    assert remote.bad_input == local.bad_input == 1
    assert remote.issues == local.issues and "frames.jsonl" in remote.issues[0]
    sql = "SELECT frame_key, source, status, reason FROM frames WHERE status = 'bad_input'"
    assert stored(tmp_path / "ray", sql) == stored(tmp_path / "local", sql) != []
    assert captions(tmp_path / "ray") == captions(tmp_path / "local")
    with pytest.raises(DatasetError, match=r"frames\.jsonl"):
        run(config(poisoned, tmp_path / "strict", strict=True))


def test_ctrl_c_on_the_driver_stops_admitting_drains_and_resumes(ray_cluster, larger_dataset, tmp_path):
    store = tmp_path / "store"
    cfg = config(
        larger_dataset,
        store,
        engine_options={"delay_s": "0.1"},
        ray_batch_size=3,
        max_in_flight=3,
        ray_partitions=1,
    )

    def interrupt_after_the_first_part() -> None:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not list(store.glob("captions/*/part-*.parquet")):
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)  # the driver only: the Ray workers are not signalled

    threading.Thread(target=interrupt_after_the_first_part, daemon=True).start()
    with pytest.raises(RunInterrupted) as stopped:
        run(cfg)
    report = stopped.value.report
    assert report.status == "interrupted"
    rows = captions(store)
    assert 0 < len(rows) < 30 and report.captions == len(rows)  # what was answered is stored
    record = next(r for r in CaptionStore.open(store).run_records() if r["run_id"] == report.run_id)
    assert record["status"] == "interrupted" and not list(store.glob("locks/stop-*"))
    again = run(config(larger_dataset, store))
    assert again.already_done == len(rows) and len(captions(store)) == 30


def test_an_engine_error_in_an_actor_fails_the_run_with_its_message(ray_cluster, demo_dataset, tmp_path):
    from poutine_label.errors import EngineError

    with pytest.raises(EngineError, match="scripted engine failure"):
        run(config(demo_dataset, tmp_path / "store", engine_options={"fail_after": "0"}))
    record = CaptionStore.open(tmp_path / "store").run_records()[0]
    assert record["status"] == "failed" and "scripted engine failure" in record["error"]


def test_a_cluster_without_room_for_the_readers_is_refused_with_the_reason(demo_dataset, tmp_path):
    from poutine_label.errors import ConfigError
    from poutine_label.pipeline.ray_executor import reader_slots

    def slots(cluster, **over):
        cfg = config(demo_dataset, tmp_path, **over)
        return reader_slots(cfg, engine_resources(cfg, float(cluster.get("GPU", 0))), cluster)

    assert slots({"CPU": 4}, engine_actors=2) == 2  # the actors' CPUs stay theirs
    assert slots({"CPU": 2}, engine_actors=2, cpus_per_actor=0.5) == 1
    assert slots({"CPU": 2}, engine_actors=1) == 1
    with pytest.raises(ConfigError, match=r"2 x 1 CPU each leave 0 of the Ray cluster's 2 CPUs"):
        slots({"CPU": 2}, engine_actors=2)
    with pytest.raises(ConfigError, match=r"2 x 1 GPU each need 2 GPUs; the Ray cluster has 1"):
        slots({"CPU": 16, "GPU": 1}, engine="vllm", engine_actors=2)
    # vLLM's ray backend: each actor's placement group takes TP x PP bundles of {GPU: 1, CPU: 1}
    tp2 = {"tensor_parallel_size": "2", "distributed_executor_backend": "ray"}
    assert slots({"CPU": 8, "GPU": 4}, engine="vllm", engine_options=tp2, engine_actors=2) == 4
    with pytest.raises(ConfigError, match="need 6 GPUs"):
        slots({"CPU": 8, "GPU": 4}, engine="vllm", engine_options=tp2, engine_actors=3)


# Runs on a Ray cluster of 2 CPUs, in a process of its own (one Ray per process; the module's has 4).
TWO_CPU_SCRIPT = """
import json, os, signal, sys, threading, time
from pathlib import Path
import ray
from poutine_label.cli.main import app
from poutine_label.pipeline import RunConfig, RunInterrupted, run
from poutine_label.store import CaptionStore

root, work = sys.argv[1], Path(sys.argv[2])
ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="warning", log_to_driver=False,
         runtime_env={"env_vars": {"PYTHONPATH": os.environ["PYTHONPATH"]}})
out = {}

def cli(*extra):
    args = ["run", "-d", "frames-jsonl", "--root", root, "-m", "m", "--executor", "ray", "--format", "json",
            "--ray-batch-size", "3", "--max-in-flight", "3", "--engine-actors", "2", *extra]
    t0 = time.monotonic()
    try:
        code = app(args, standalone_mode=False) or 0  # the exit code, as the command line's
    except Exception as exc:
        code = f"{type(exc).__name__}: {exc}"
    return code, time.monotonic() - t0

# 1. two actors of one CPU each: no CPU left for a reader task
out["refused"] = cli("--store", str(work / "refused"), "-e", "ray-scripted")

# 2. two actors of half a CPU, one of them killed while it holds a batch: the run completes
pids = work / "pids"
pids.mkdir()
def kill_the_first_blocked_actor():
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        found = sorted(pids.glob("pid-*"))
        if found:
            (pids / "killed").write_text("1")
            os.kill(int(found[0].read_text()), signal.SIGKILL)
            out["killed"] = True
            return
        time.sleep(0.05)
threading.Thread(target=kill_the_first_blocked_actor, daemon=True).start()
out["tight"] = cli("--store", str(work / "tight"), "-e", "ray-killable", "--cpus-per-actor", "0.5",
                   "--engine-opt", f"pid_dir={pids}", "--engine-opt", "block_after=4")
con = CaptionStore.open(work / "tight").connect()
out["tight_captions"] = con.execute("SELECT count(*), count(DISTINCT frame_key) FROM captions").fetchall()[0]

# 3. SIGTERM twice on the driver while the actor holds a batch with one answer flushed (one request
#    at a time, a part per row; the engine blocks at its 5th request): it leaves at once, and reports
#    the 4 captions stored, not the 3 whose outcomes came back
held = work / "held"
held.mkdir()
store = work / "sigterm"
def terminate_twice():
    deadline = time.monotonic() + 120
    while not list(held.glob("pid-*")) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(1.0)
    os.kill(os.getpid(), signal.SIGTERM)
threading.Thread(target=terminate_twice, daemon=True).start()
cfg = RunConfig(dataset="frames-jsonl", root=Path(root), store=store, engine="ray-killable", model="m",
                executor="ray", engine_options={"pid_dir": str(held), "block_after": "4"},
                ray_batch_size=3, max_in_flight=1, flush_rows=1, ray_partitions=1, grace_s=600)
t0 = time.monotonic()
try:
    run(cfg)
except RunInterrupted as stop:
    report = stop.report
    con = CaptionStore.open(store).connect()
    stored = con.execute("SELECT count(*) FROM captions WHERE run_id = ?", [report.run_id]).fetchall()[0][0]
    record = next(r for r in CaptionStore.open(store).run_records() if r["run_id"] == report.run_id)
    out["sigterm"] = {"status": report.status, "by": report.stopped_by, "captions": report.captions,
                      "stored": stored, "record": record["status"], "s": time.monotonic() - t0}
print("RESULT " + json.dumps(out), flush=True)
os._exit(0)  # the held actor is not waited for: ray goes with this process
"""


def test_two_engine_actors_on_a_two_cpu_cluster_refuse_at_once_or_finish(ray_site, larger_dataset, tmp_path):
    import subprocess
    import sys

    path = os.pathsep.join(p for p in (str(ray_site), str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONPATH": path, "NO_COLOR": "1", "HF_HUB_OFFLINE": "1"}
    env.pop("RAY_ADDRESS", None)
    done = subprocess.run(
        [sys.executable, "-c", TWO_CPU_SCRIPT, str(larger_dataset.root), str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    lines = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
    assert lines, done.stdout[-3000:] + done.stderr[-3000:]
    out = json.loads(lines[-1][len("RESULT ") :])
    code, _ = out["refused"]
    assert code == 1, out  # refused before anything is scheduled (else it waits for a CPU forever)
    assert "leave 0 of the Ray cluster's 2 CPUs to the reader tasks" in done.stderr
    code, _ = out["tight"]
    assert code == 0 and out.get("killed"), (out, done.stderr[-3000:])
    assert out["tight_captions"] == [30, 30]  # after the actor's death: one caption per frame
    sigterm = out["sigterm"]
    assert sigterm["status"] == sigterm["record"] == "interrupted" and sigterm["by"] == "SIGTERM"
    assert sigterm["captions"] == sigterm["stored"] == 4  # what was stored, counted from the store


def test_a_frame_listed_twice_is_answered_once_and_counted_once(ray_cluster, larger_dataset, tmp_path):
    import shutil

    root = tmp_path / "data"
    shutil.copytree(larger_dataset.root, root)
    lines = (root / "frames.jsonl").read_text().splitlines()
    # Three frames listed again, at the end: in batches of 2 over two actors they would otherwise
    # reach another batch (and maybe the other actor) than their first listing.
    (root / "frames.jsonl").write_text("\n".join([*lines, lines[0], lines[7], lines[29]]) + "\n")
    twice = type(larger_dataset)(root)
    counted = ("frames_seen", "submitted", "captions", "failures", "duplicates")
    local = run(config(twice, tmp_path / "local", executor="local"))
    remote = run(config(twice, tmp_path / "ray", engine_actors=2, ray_batch_size=2, max_in_flight=2))
    assert {k: getattr(remote, k) for k in counted} == {k: getattr(local, k) for k in counted}
    assert (remote.frames_seen, remote.submitted, remote.captions, remote.duplicates) == (30, 30, 30, 3)
    raw = f"SELECT count(*), count(DISTINCT caption_id) FROM read_parquet('{tmp_path / 'ray'}/captions/*/*.parquet')"
    assert stored(tmp_path / "ray", raw) == [(30, 30)]  # answered once: no second row in any part
    assert captions(tmp_path / "ray") == captions(tmp_path / "local")


# A cluster of two nodes (ray.cluster_utils.Cluster: two raylets on this machine, the store on the
# disk both see), in a process of its own: the same caption ids as a local run, reader tasks and
# engine actors on both nodes; then a run during which the second node is removed (its actors and
# tasks killed) still stores one caption per frame.
TWO_NODE_SCRIPT = """
import json, os, sys, threading, time
from pathlib import Path
from ray.cluster_utils import Cluster
from poutine_label.pipeline import RunConfig, run
from poutine_label.store import CaptionStore

root, work = Path(sys.argv[1]), Path(sys.argv[2])
cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2, "include_dashboard": False})
second = cluster.add_node(num_cpus=2)
cluster.wait_for_nodes()
import ray
ray.init(address=cluster.address, logging_level="warning", log_to_driver=False,
         runtime_env={"env_vars": {"PYTHONPATH": os.environ["PYTHONPATH"]}})
out = {"nodes": sorted(n["NodeID"] for n in ray.nodes() if n["Alive"])}

def cfg(store, **over):
    base = dict(dataset="frames-jsonl", root=root, store=work / store, engine="ray-scripted", model="m",
                executor="ray", engine_actors=2, ray_partitions=2, ray_batch_size=3, max_in_flight=3)
    return RunConfig(**{**base, **over})

def ids(store):
    con = CaptionStore.open(work / store).connect()
    return con.execute("SELECT frame_key, caption_id FROM captions ORDER BY 1").fetchall()

local = run(cfg("local", executor="local"))
remote = run(cfg("ray"))
record = next(r for r in CaptionStore.open(work / "ray").run_records() if r["run_id"] == remote.run_id)
out["same_ids"] = ids("ray") == ids("local") and len(ids("local")) == 30
out["actor_nodes"] = sorted({a["node"] for a in record["cluster"]["engine_actors"]})
out["reader_nodes"] = record["cluster"]["reader_nodes"]
out["record_nodes"] = len(record["cluster"]["nodes"])

def remove_the_second_node():
    deadline = time.monotonic() + 120
    while not list((work / "removed").glob("captions/*/part-*.parquet")) and time.monotonic() < deadline:
        time.sleep(0.05)
    cluster.remove_node(second, allow_graceful=False)
    out["removed_at_parts"] = len(list((work / "removed").glob("captions/*/part-*.parquet")))

remover = threading.Thread(target=remove_the_second_node, daemon=True)
remover.start()
report = run(cfg("removed", engine_options={"delay_s": "1.0"}, flush_rows=1))
remover.join(timeout=60)
deadline = time.monotonic() + 60  # the cluster's view of the lost node lags its removal
while sum(1 for n in ray.nodes() if n["Alive"]) > 1 and time.monotonic() < deadline:
    time.sleep(0.2)
con = CaptionStore.open(work / "removed").connect()
out["removed"] = {"status": report.status,
                  "captions": con.execute("SELECT count(*), count(DISTINCT frame_key) FROM captions").fetchall()[0],
                  "alive": sum(1 for n in ray.nodes() if n["Alive"])}
record = next(r for r in CaptionStore.open(work / "removed").run_records() if r["run_id"] == report.run_id)
out["removed"]["writers"] = len(record["cluster"]["engine_actors"])
print("RESULT " + json.dumps(out), flush=True)
ray.shutdown()
cluster.shutdown()
"""


def test_two_nodes_store_the_local_ids_and_survive_losing_one(ray_site, larger_dataset, tmp_path):
    import subprocess
    import sys

    path = os.pathsep.join(p for p in (str(ray_site), str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONPATH": path, "NO_COLOR": "1", "HF_HUB_OFFLINE": "1"}
    env.pop("RAY_ADDRESS", None)
    done = subprocess.run(
        [sys.executable, "-c", TWO_NODE_SCRIPT, str(larger_dataset.root), str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=480,
    )
    lines = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
    assert lines, done.stdout[-3000:] + done.stderr[-3000:]
    out = json.loads(lines[-1][len("RESULT ") :])
    assert len(out["nodes"]) == 2 and out["record_nodes"] == 2, out
    assert out["same_ids"], out
    assert out["actor_nodes"] == out["nodes"], out  # one engine actor on each node
    assert out["reader_nodes"] == out["nodes"], out  # and reader tasks on each
    removed = out["removed"]
    assert removed["status"] == "completed" and removed["alive"] == 1, out
    assert 0 < out["removed_at_parts"] < 30, out  # removed mid-run (a part per caption flushed)
    assert removed["captions"] == [30, 30], out  # one caption per frame after the node's loss
