"""The review page's server: what it shows, what it refuses, and that a verdict is stored before it answers."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import httpx
import pytest
from review_fixtures import HOSTILE_CATEGORY, SCRIPT_PAYLOAD, hostile_demo_store
from starlette.testclient import TestClient
from typer.testing import CliRunner

from poutine_label.audit.images import ReportImages
from poutine_label.cli.main import app
from poutine_label.review.draw import draw_captions
from poutine_label.review.records import load_reviews
from poutine_label.review.server import REVIEW_CSP, Session, build_app

BASE = "http://127.0.0.1:8765"
ORIGIN = {"Origin": BASE}


@pytest.fixture
def store(demo_dataset, tmp_path, scripted_engine):
    return hostile_demo_store(demo_dataset, tmp_path)


@pytest.fixture
def client(store):
    session = Session(store, draw_captions(store, 3, seed=1), "alice", "review-test", ReportImages(store))
    with TestClient(build_app(session), base_url=BASE, follow_redirects=False) as c:
        yield c, session


def test_the_page_shows_the_caption_with_every_string_escaped_under_the_csp(client):
    c, session = client
    home = c.get("/")
    assert home.status_code == 303 and home.headers["location"] == "/item/0"
    page = c.get("/item/0")
    assert page.status_code == 200 and page.headers["content-security-policy"] == REVIEW_CSP
    assert "default-src 'none'" in REVIEW_CSP and "script-src 'self'" in REVIEW_CSP
    assert SCRIPT_PAYLOAD not in page.text and HOSTILE_CATEGORY not in page.text
    assert "&lt;script&gt;document.title=" in page.text and "&lt;svg onload=" in page.text
    assert page.text.count("<script") == 1 and '<script src="/static/review.js" defer>' in page.text
    assert session.drawn[0].caption_id in page.text and 'class="front"' in page.text  # the image is embedded
    script = c.get("/static/review.js")
    assert script.status_code == 200 and "innerHTML" not in script.text.replace("no innerHTML", "")


def test_other_hosts_and_origins_are_refused(client, store):
    c, _ = client
    assert c.get("/item/0", headers={"Host": "evil.example:8765"}).status_code == 403
    form = {"v-speed": "right"}
    assert c.post("/item/0", data=form).status_code == 403  # no Origin
    assert c.post("/item/0", data=form, headers={"Origin": "http://evil.example"}).status_code == 403
    assert c.post("/item/0", data=form, headers={"Origin": "http://127.0.0.1:9999"}).status_code == 403
    assert load_reviews(store) == []


def test_a_verdict_is_stored_before_the_page_moves_on(client, store):
    c, session = client
    form = {
        "v-pedestrian": "wrong",
        "v-speed": "right",
        "v-command": "wrong",
        "fix-command": "yield",
        "note": "<b>hm</b>",
    }
    answer = c.post("/item/1", data=form, headers=ORIGIN)
    assert answer.status_code == 303 and answer.headers["location"] == "/item/2"
    (stored,) = load_reviews(store)  # on disk already: nothing else ran in between
    assert stored.caption_id == session.drawn[1].caption_id and stored.reviewer == "alice"
    assert stored.verdicts == {"pedestrian": "wrong", "speed": "right", "command": "wrong"}
    assert stored.corrected is not None and stored.corrected.meta_behaviour.command == "yield"
    assert stored.corrected.critical_objects.pedestrian == "no" and stored.note == "<b>hm</b>"
    assert stored.stratum == session.drawn[1].stratum and stored.caption_run_id is not None
    again = c.get("/item/1")
    assert "your verdict of" in again.text and "&lt;b&gt;hm&lt;/b&gt;" in again.text
    assert c.post("/item/2", data={"v-speed": "right"}, headers=ORIGIN).headers["location"] == "/done"
    assert "2 of 3 captions reviewed" in c.get("/done").text


@pytest.mark.parametrize(
    ("form", "error"),
    [
        ({"v-speed": "maybe"}, "verdicts.speed"),
        ({"v-colour": "wrong"}, "unknown form field"),
        ({}, "at least one part"),
        ({"v-speed": "wrong", "fix-speed": "warp"}, "not a valid answer"),
    ],
)
def test_a_bad_form_is_refused_with_its_reason_and_nothing_is_stored(client, store, form, error):
    c, _ = client
    answer = c.post("/item/0", data=form, headers=ORIGIN)
    assert answer.status_code == 400 and "not saved:" in answer.text and error in answer.text
    assert load_reviews(store) == []


def test_the_draw_is_seeded_and_stratified(store):
    everything = draw_captions(store)
    assert len(everything) == store.count("current_captions")
    assert draw_captions(store, 4, seed=3) == draw_captions(store, 4, seed=3)
    assert [d.caption_id for d in draw_captions(store, seed=3)] != [
        d.caption_id for d in draw_captions(store, seed=4)
    ]
    strata = {d.stratum for d in everything}
    assert all(
        s.startswith(f"demo/{HOSTILE_CATEGORY}/") and s.endswith(("/flagged", "/unflagged")) for s in strata
    )
    # proportional: each stratum gets its share of a draw within one caption
    for n in (2, 3, 5):
        drawn = draw_captions(store, n, seed=7)
        for stratum in strata:
            size = sum(d.stratum == stratum for d in everything)
            got = sum(d.stratum == stratum for d in drawn)
            assert abs(got - n * size / len(everything)) <= 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_killed_server_keeps_every_acknowledged_verdict(store, scripted_site):
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(scripted_site), *sys.path])}
    args = ["review", "--store", str(store.root), "--port", str(port), "--reviewer", "bob", "--sample", "2"]
    proc = subprocess.Popen([sys.executable, "-m", "poutine_label", *args], env=env, stderr=subprocess.PIPE)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                httpx.get(base + "/", timeout=5)
                break
            except httpx.TransportError:
                assert proc.poll() is None and time.monotonic() < deadline, (
                    proc.stderr.read() if proc.stderr else ""
                )
                time.sleep(0.2)
        answer = httpx.post(base + "/item/0", data={"v-speed": "right"}, headers={"Origin": base}, timeout=30)
        assert answer.status_code == 303
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    (stored,) = load_reviews(store)
    assert stored.reviewer == "bob" and stored.verdicts == {"speed": "right"}


def test_the_command_has_help_and_refuses_bad_options_in_one_line(store):
    runner = CliRunner()
    for command in (["review"], ["inspect", "quality"]):
        shown = runner.invoke(app, [*command, "--help"], env={"NO_COLOR": "1", "COLUMNS": "120"})
        assert shown.exit_code == 0 and "Usage" in shown.output
    root = str(store.root)
    bad_rule = runner.invoke(app, ["review", "--store", root, "--flags", "nope", "--reviewer", "alice"])
    assert bad_rule.exit_code != 0 and "unknown rule 'nope'" in bad_rule.output
    wildcard = runner.invoke(app, ["review", "--store", root, "--host", "0.0.0.0", "--reviewer", "alice"])
    assert wildcard.exit_code != 0 and "binds every address" in wildcard.output
    bad_name = runner.invoke(app, ["review", "--store", root, "--reviewer", "a b"])
    assert bad_name.exit_code != 0 and "pass --reviewer NAME" in bad_name.output


def test_the_reviews_views_answer_read_only_sql(client, store):
    c, _ = client
    c.post("/item/0", data={"v-speed": "wrong", "fix-speed": "accelerate"}, headers=ORIGIN)
    out = CliRunner().invoke(
        app,
        [
            "inspect",
            "sql",
            "SELECT reviewer, verdict_speed FROM reviews",
            "--store",
            str(store.root),
            "--format",
            "json",
        ],
    )
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout) == [{"reviewer": "alice", "verdict_speed": "wrong"}]
