"""The openai engine against a real OpenAI-compatible server (``transformers serve``) on loopback."""

from __future__ import annotations

import asyncio
import json
import threading

import pytest
from http_fixtures import FaultyProxy, transformers_serve
from PIL import Image

from poutine_label.answers import RetryPolicy, answer_requests
from poutine_label.errors import ConfigError, EngineError
from poutine_label.pipeline import RunConfig, run
from poutine_label.plugins import EngineConfig, GenerationRequest, SamplingParams
from poutine_label.plugins.engines.openai_engine import (
    OpenAIEngine,
    _Endpoint,
    _SlotPool,
    redact,
    to_openai_messages,
)
from poutine_label.schemas import published_schema
from poutine_label.store import CaptionStore

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(tiny_model_dir):
    with transformers_serve(tiny_model_dir) as url:
        yield url


def messages(text=" explain."):
    img = Image.new("RGB", (56, 56), (200, 10, 10))
    return [
        {"role": "system", "content": [{"type": "text", "text": "You are an expert labeller."}]},
        {
            "role": "user",
            "content": [
                {"type": "text", "text": "Image: "},
                {"type": "image", "image": img},
                {"type": "text", "text": text},
            ],
        },
    ]


def requests(n, max_tokens=16, texts=None):
    texts = texts or {}
    return [
        GenerationRequest(
            f"r{i}",
            messages(texts.get(i, " explain.")),
            SamplingParams(max_tokens=max_tokens),
            published_schema(),
        )
        for i in range(n)
    ]


def engine(model, *urls, **opts):
    options = {"endpoints": ",".join(urls), "backoff_s": "0.01", **{k: str(v) for k, v in opts.items()}}
    return OpenAIEngine(EngineConfig(str(model), options))


def test_messages_become_data_uris_and_plain_strings():
    out = to_openai_messages(messages())
    assert out[0] == {"role": "system", "content": "You are an expert labeller."}
    url = out[1]["content"][1]["image_url"]["url"]
    assert url.startswith("data:image/jpeg;base64,")
    assert redact("https://user:secret@host:8000/v1?key=x") == "https://host:8000/v1"


def test_bad_options_are_config_errors():
    with pytest.raises(ConfigError, match="at least one endpoint"):
        OpenAIEngine(EngineConfig("m", {}))
    with pytest.raises(ConfigError, match="not an http"):
        OpenAIEngine(EngineConfig("m", {"endpoints": "ftp://x"}))


def test_default_in_flight_is_twice_the_slots():
    eng = engine("m", "http://a:8000/v1", "http://b:8000/v1", concurrency=3)
    assert eng.default_in_flight() == 2 * 2 * 3


def _pool(n_endpoints, concurrency, backoff_s=0.0):
    endpoints = [_Endpoint(f"http://e{i}/v1", None, i) for i in range(n_endpoints)]
    return endpoints, _SlotPool.over(endpoints, concurrency, backoff_s)


def test_a_request_takes_the_least_loaded_endpoint_and_a_healthy_slot_first():
    async def scenario():
        (a, b), pool = _pool(2, 2)
        taken = [await pool.acquire() for _ in range(4)]
        assert [s.endpoint for s in taken] == [a, b, a, b]
        pool.release(taken[0], False)  # a's slot failed (rested at once: backoff 0)
        pool.release(taken[1], True)
        assert (await pool.acquire()).endpoint is b  # b is as loaded, and its slot did not fail
        assert (await pool.acquire()) is taken[0]  # the failed slot still takes work when it is all there is

    asyncio.run(scenario())


def test_waiting_requests_get_slots_in_order_and_a_resting_slot_wakes_them():
    async def scenario():
        _, pool = _pool(1, 1, backoff_s=0.05)
        slot = await pool.acquire()
        first = asyncio.ensure_future(pool.acquire())
        cancelled = asyncio.ensure_future(pool.acquire())
        last = asyncio.ensure_future(pool.acquire())
        await asyncio.sleep(0)
        cancelled.cancel()
        pool.release(slot, False)  # resting: no waiter gets it until its timer fires
        assert not first.done()
        assert await asyncio.wait_for(first, 10) is slot  # 10 s: a hang guard, not a timing
        pool.release(slot, True)
        assert await asyncio.wait_for(last, 10) is slot and cancelled.cancelled()

    asyncio.run(scenario())


def test_real_server_answers_with_bounded_concurrency(server, tiny_model_dir):
    proxy = FaultyProxy(server)
    eng = engine(tiny_model_dir, proxy.url, concurrency=2)
    try:
        results = eng.generate(requests(4))
    finally:
        eng.close()
        proxy.close()
    assert [r.request_id for r in results] == ["r0", "r1", "r2", "r3"]
    assert all(r.error is None and r.text and r.finish_reason in ("stop", "length") for r in results)
    assert all(r.prompt_tokens and r.completion_tokens for r in results)
    assert proxy.requests == 4 and proxy.max_in_flight == 2


def test_work_spreads_over_endpoints(server, tiny_model_dir):
    a, b = FaultyProxy(server), FaultyProxy(server)
    eng = engine(tiny_model_dir, a.url, b.url, concurrency=1)
    try:
        assert all(r.error is None for r in eng.generate(requests(4)))
    finally:
        eng.close()
        a.close()
        b.close()
    assert a.requests >= 1 and b.requests >= 1 and a.requests + b.requests == 4


def test_dropped_connections_and_5xx_are_retried(server, tiny_model_dir):
    proxy = FaultyProxy(server, faults=["drop", "500", "drop"])
    eng = engine(tiny_model_dir, proxy.url, concurrency=1, max_retries=4)
    try:
        results = eng.generate(requests(2))
    finally:
        eng.close()
        proxy.close()
    assert all(r.error is None and r.text for r in results)
    assert eng.stats["retries"] == 3 and proxy.requests == 5


def test_an_endpoint_that_answers_garbage_gives_a_bad_response_failure_with_its_raw_text(tiny_model_dir):
    # a server that answered is not a dead one: no transport retry, the policy asks again, then a
    # final failure that keeps the body (tests/test_hostile_answers.py has the whole corpus)
    proxy = FaultyProxy(None, always="garbage")
    eng = engine(tiny_model_dir, proxy.url, max_retries=2)
    try:
        answers = answer_requests(eng, requests(1), RetryPolicy(max_attempts=2))
    finally:
        eng.close()
        proxy.close()
    assert answers[0].reason == "bad_response" and "not strict JSON" in answers[0].detail
    assert (
        answers[0].raw_text == "<html>upstream says hi</html>" and answers[0].history == ["bad_response"] * 2
    )
    assert proxy.requests == 2 and eng.stats == {"requests": 2, "retries": 0, "errors": 0, "malformed": 2}


def test_client_errors_are_not_retried(tiny_model_dir):
    proxy = FaultyProxy(None, always="400")
    eng = engine(tiny_model_dir, proxy.url)
    try:
        result = eng.generate(requests(1))[0]
    finally:
        eng.close()
        proxy.close()
    assert "HTTP 400" in result.error and proxy.requests == 1


def _generate_in_thread(eng, reqs, guard_s=10.0):
    """The results of ``eng.generate``, or None when it has not returned within ``guard_s`` (a hang)."""
    out = []
    thread = threading.Thread(target=lambda: out.append(eng.generate(reqs)), daemon=True)
    thread.start()
    thread.join(guard_s)
    return None if thread.is_alive() else out[0]


def test_timeout_s_is_a_deadline_for_the_whole_request(tiny_model_dir):
    # one byte every 0.2 s: httpx's read timeout (0.5 s) never fires, the ~130-byte answer takes ~26 s
    proxy = FaultyProxy(None, always="trickle", trickle_s=0.2)
    eng = engine(tiny_model_dir, proxy.url, timeout_s=0.5, max_retries=0)
    try:
        results = _generate_in_thread(eng, requests(1))
        assert results is not None, "the request outlived its deadline (hang guard)"
        [result] = results
        assert result.text is None and "Timeout" in result.error and "timeout_s=0.5" in result.error
        assert "(after 1 tries)" in result.error
        assert proxy.requests == 1 and proxy.trickled == 0 and eng.stats["errors"] == 1
    finally:
        eng.close()
        proxy.close()


def test_a_request_past_its_deadline_is_retried(tiny_model_dir):
    proxy = FaultyProxy(None, always="trickle", trickle_s=0.2)
    eng = engine(tiny_model_dir, proxy.url, timeout_s=0.3, max_retries=2)
    try:
        results = _generate_in_thread(eng, requests(1))
        assert results is not None, "the retries outlived their deadlines (hang guard)"
        assert "Timeout" in results[0].error and "(after 3 tries)" in results[0].error
        assert proxy.requests == 3 and eng.stats["retries"] == 2
    finally:
        eng.close()
        proxy.close()


def _collect_until(stream, done, want):
    """Collect into ``done`` (by request id) until ``want`` is in it; each wait is a hang guard."""
    while not want <= done.keys():
        batch = stream.collect(60)
        assert batch, f"no result within 60 s; still missing {sorted(want - done.keys())} (hang guard)"
        for result in batch:
            assert result.request_id not in done
            done[result.request_id] = result


def test_the_stream_hands_over_each_result_as_it_finishes(server, tiny_model_dir):
    # r0's answer is held back by the proxy and r3 is refused: the other four still come back
    # through the second slot, each as it finishes, while r0 keeps the first slot
    proxy = FaultyProxy(server, by_marker={"HOLD-ME": "hold", "REFUSE-ME": "400"})
    eng = engine(tiny_model_dir, proxy.url, concurrency=2)
    reqs = requests(6, texts={0: " HOLD-ME", 3: " REFUSE-ME"})
    stream = eng.stream(eng.default_in_flight())
    done = {}
    try:
        for request in reqs:
            stream.submit(request)
        assert stream.in_flight == 6
        _collect_until(stream, done, {"r1", "r2", "r3", "r4", "r5"})
        assert "r0" not in done and stream.in_flight == 1 and proxy.held == 1
        assert stream.collect(0) == []
        proxy.release()
        _collect_until(stream, done, {"r0"})
        assert stream.in_flight == 0
    finally:
        stream.close()
        eng.close()
        proxy.close()
    assert "HTTP 400" in done["r3"].error and done["r3"].text is None
    for rid in ("r0", "r1", "r2", "r4", "r5"):
        assert done[rid].error is None and done[rid].text and done[rid].completion_tokens, rid
    assert proxy.requests == 6 and proxy.max_in_flight == 2 and eng.stats["retries"] == 0


def test_a_closed_stream_gives_its_slots_back(server, tiny_model_dir):
    proxy = FaultyProxy(server, by_marker={"HOLD-ME": "hold"})
    eng = engine(tiny_model_dir, proxy.url, concurrency=1)
    try:
        stream = eng.stream(2)
        stream.submit(requests(1, texts={0: " HOLD-ME"})[0])
        for _ in range(600):  # until the proxy holds it (a hang guard of 60 s, not a timing)
            if proxy.held:
                break
            threading.Event().wait(0.1)
        assert proxy.held == 1
        stream.close()  # cancels the held request: its one slot must come back
        results = _generate_in_thread(eng, requests(1), guard_s=60)
        assert results is not None, "the cancelled request kept the only slot (hang guard)"
        assert results[0].error is None and results[0].text
    finally:
        eng.close()
        proxy.close()


def test_api_key_is_sent_but_never_recorded(server, tiny_model_dir, tmp_path, monkeypatch, demo_dataset):
    monkeypatch.setenv("POUTINE_TEST_KEY", "sk-very-secret")
    proxy = FaultyProxy(server)
    store = tmp_path / "store"
    try:
        report = run(
            RunConfig(
                dataset="frames-jsonl",
                root=demo_dataset.root,
                store=store,
                engine="openai",
                model=str(tiny_model_dir),
                limit=2,
                retry=RetryPolicy(1),
                sampling=SamplingParams(max_tokens=24),
                engine_options={
                    "endpoints": proxy.url,
                    "api_key_env": "POUTINE_TEST_KEY",
                    "concurrency": "2",
                },
            )
        )
    finally:
        proxy.close()
    assert proxy.auth_headers and all(h == "Bearer sk-very-secret" for h in proxy.auth_headers)
    # transformers serve ignores response_format: its free text is kept as failures with raw text
    assert report.captions + report.failures == 2
    con = CaptionStore.open(store).connect()
    for raw, reason in con.execute("SELECT raw_text, reason FROM failures").fetchall():
        assert raw and reason in ("invalid_json", "length", "schema")
    for path in store.rglob("*"):
        if path.is_file():
            assert b"sk-very-secret" not in path.read_bytes(), path


def test_a_dead_endpoint_stops_the_run_and_the_next_run_resumes(
    server, tiny_model_dir, tmp_path, demo_dataset
):
    dead = FaultyProxy(None, always="500")
    store = tmp_path / "store"
    cfg = dict(
        dataset="frames-jsonl",
        root=demo_dataset.root,
        store=store,
        engine="openai",
        model=str(tiny_model_dir),
        limit=2,
        retry=RetryPolicy(1),
        sampling=SamplingParams(max_tokens=24),
    )
    try:
        with pytest.raises(EngineError, match="requests in a row failed in the engine"):
            run(RunConfig(**cfg, engine_options={"endpoints": dead.url, "max_retries": "1"}))
    finally:
        dead.close()
    assert CaptionStore.open(store).done_ids() == set()
    live = FaultyProxy(server)
    try:
        report = run(RunConfig(**cfg, engine_options={"endpoints": live.url}))
    finally:
        live.close()
    assert report.captions + report.failures == 2 and report.already_done == 0
    assert json.loads((store / "runs" / f"{report.run_id}.json").read_text())["status"] == "completed"
