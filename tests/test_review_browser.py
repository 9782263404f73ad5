"""The review page in a real browser: Playwright driving the system Chromium, on the demo store.

Three captions are reviewed, two with the keyboard and one with the mouse (corrected); the store
then holds three verdicts, ``inspect quality`` reports them with intervals, and ``export sft
--drop-rejected`` leaves out the rejected one. Every caption carries markup in its explanation and
its dataset category: the test checks it is shown as text and that no script of it ran.

Playwright launches Debian's ``chromium`` (``executable_path``; no browser is ever downloaded).
Skipped only when chromium or playwright is missing and ``POUTINE_LABEL_REQUIRE_BROWSER`` is unset
(CI sets it, so a missing browser fails there).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator

import pytest
from review_fixtures import HOSTILE_CATEGORY, SCRIPT_PAYLOAD, hostile_demo_store
from typer.testing import CliRunner

from poutine_label.audit.images import ReportImages
from poutine_label.cli.main import app
from poutine_label.review.draw import draw_captions
from poutine_label.review.records import load_reviews
from poutine_label.store import CaptionStore

REQUIRE = os.environ.get("POUTINE_LABEL_REQUIRE_BROWSER", "") not in ("", "0")
CHROMIUM = shutil.which("chromium")

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        CHROMIUM is None and not REQUIRE,
        reason="needs Debian's chromium (apt-get install chromium); "
        "set POUTINE_LABEL_REQUIRE_BROWSER=1 to make this a failure",
    ),
]

PAGE_STATE = """
() => ({
  pwned: window.__pwned === undefined ? null : String(window.__pwned),
  marker: document.documentElement.getAttribute('data-pwned'),
  title: document.title,
  scripts: document.querySelectorAll('script').length,
  handlers: [...document.querySelectorAll('*')].filter(e => [...e.attributes].some(a => a.name.startsWith('on'))).length,
  explanation: document.getElementById('explanation') ? document.getElementById('explanation').textContent : null,
  dataset: document.getElementById('dataset') ? document.getElementById('dataset').textContent : null,
})
"""


def _sync_playwright():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        if REQUIRE:
            pytest.fail(
                "POUTINE_LABEL_REQUIRE_BROWSER is set but playwright is not installed (the test extra)"
            )
        pytest.skip("needs playwright (pip install -e '.[test]')")
    return sync_playwright


@pytest.fixture
def served(demo_dataset, tmp_path, scripted_engine) -> Iterator[tuple[CaptionStore, str, list]]:
    """The hostile demo store and its review page, served by uvicorn in a thread."""
    import uvicorn

    from poutine_label.review.server import Session, build_app

    store = hostile_demo_store(demo_dataset, tmp_path)
    drawn = draw_captions(store, 3, seed=5)
    session = Session(store, drawn, "alice", "review-browser", ReportImages(store))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(
        uvicorn.Config(build_app(session, port=port), host="127.0.0.1", port=port, log_level="warning")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "the review server did not start"
        time.sleep(0.05)
    try:
        yield store, f"http://127.0.0.1:{port}", drawn
    finally:
        server.should_exit = True
        thread.join(timeout=30)


def _assert_inert(page) -> None:
    state = page.evaluate(PAGE_STATE)
    assert state["pwned"] is None and state["marker"] is None, state
    assert state["title"].startswith("review ") and state["scripts"] == 1 and state["handlers"] == 0, state
    assert SCRIPT_PAYLOAD in state["explanation"]  # the markup is there, as text
    assert HOSTILE_CATEGORY in state["dataset"]


def test_three_reviews_in_the_browser_reach_quality_and_the_export(served, tmp_path):
    store, base, drawn = served
    sync_playwright = _sync_playwright()
    dialogs: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        try:
            page = browser.new_page()
            page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
            page.goto(base + "/")
            page.wait_for_url(base + "/item/0")
            _assert_inert(page)
            assert page.locator("img.front").count() == 1
            # 1: the keyboard alone: every part right, Enter saves and moves on
            page.keyboard.press("a")
            page.keyboard.press("Enter")
            page.wait_for_url(base + "/item/1")
            _assert_inert(page)
            # 2: the mouse: speed wrong with the right label, the rest right; saved by the button
            current = page.locator('tr[data-part="speed"] td.value').inner_text().split()[0]
            fixed = "decelerate" if current != "decelerate" else "accelerate"
            page.click('tr[data-part="speed"] input[value="wrong"]')
            page.select_option('select[name="fix-speed"]', fixed)
            page.click('tr[data-part="command"] input[value="right"]')
            page.click('tr[data-part="explanation"] input[value="right"]')
            page.click("#save")
            page.wait_for_url(base + "/item/2")
            _assert_inert(page)
            # 3: the keyboard: y marks the focused part right and moves on, j/k move, a fills in the rest
            page.keyboard.press("y")
            page.keyboard.press("y")
            page.keyboard.press("j")
            page.keyboard.press("k")
            assert page.locator('tr[data-part="cyclist"].focused').count() == 1
            assert page.locator('tr[data-part="pedestrian"] input[value="right"]').is_checked()
            assert not page.locator('tr[data-part="cyclist"] input[value="right"]').is_checked()
            page.keyboard.press("a")
            page.fill('textarea[name="note"]', "<script>window.__pwned='note'</script> fine")
            page.focus('textarea[name="note"]')
            page.keyboard.press("Control+Enter")
            page.wait_for_url(base + "/done")
            assert "3 of 3 captions reviewed" in page.inner_text("#summary")
            page.goto(base + "/item/2")
            _assert_inert(page)
            assert page.locator('textarea[name="note"]').input_value().startswith("<script>")
        finally:
            browser.close()
    assert not dialogs

    reviews = {r.caption_id: r for r in load_reviews(store)}
    assert set(reviews) == {d.caption_id for d in drawn}
    first, second, third = (reviews[d.caption_id] for d in drawn)
    assert set(first.verdicts.values()) == {"right"} and len(first.verdicts) == 15
    assert second.verdicts == {"speed": "wrong", "command": "right", "explanation": "right"}
    assert second.corrected is not None and second.corrected.meta_behaviour.speed == fixed
    assert set(third.verdicts.values()) == {"right"} and third.note.endswith("fine")

    runner = CliRunner()
    out = runner.invoke(app, ["inspect", "quality", "--store", str(store.root), "--format", "json"])
    assert out.exit_code == 0, out.output
    quality = json.loads(out.stdout)
    speed = quality["groups"]["overall"]["parts"]["speed"]
    assert quality["verdicts"] == 3 and (speed["k"], speed["n"]) == (2, 3)
    assert 0 < speed["low"] < 2 / 3 < speed["high"] <= 1

    def sft(*flags: str) -> tuple[dict, set[str]]:
        out_dir = tmp_path / f"sft{len(flags)}"
        args = ["export", "sft", "--store", str(store.root), "--out", str(out_dir), "--fraction", "1"]
        result = runner.invoke(app, [*args, "--caption-share", "1", *flags])
        assert result.exit_code == 0, result.output
        summary = json.loads(result.stdout)
        lines = (out_dir / summary["files"][0]).read_text(encoding="utf-8").splitlines()
        return summary, {r["frame_key"] for r in map(json.loads, lines) if len(r["messages"]) > 3}

    base_summary, base_cot = sft()
    summary, cot = sft("--drop-rejected")
    assert summary["reviews"]["rejected"] == 1 and summary["reviews"]["rejected_dropped"] == 1
    assert second.frame_key in base_cot and second.frame_key not in cot  # a training frame, now left out
    assert cot == base_cot - {second.frame_key}
    assert summary["frames_captioned"] == base_summary["frames_captioned"] - 1
