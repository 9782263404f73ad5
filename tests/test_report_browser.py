"""The HTML report in headless Chromium: images and charts render, the future overlay sits on the
projected points, and injected markup from the model or the dataset does not execute.

Chromium (Debian's ``chromium``) is driven over the DevTools protocol with a small websocket client
(no extra dependency): the page is loaded from disk, inspected with ``Runtime.evaluate`` (DevTools
evaluation is not subject to the page's Content-Security-Policy) and photographed with
``Page.captureScreenshot``. The browser runs with no network: ``--disable-background-networking``
and friends, a throwaway profile.

Skipped only when ``/usr/bin/chromium`` is missing and ``POUTINE_LABEL_REQUIRE_BROWSER`` is unset
(CI sets it, so a missing browser fails there).
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import socket
import struct
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from review_fixtures import hostile_demo_store

from poutine_label.audit.report import CSP, ReportOptions, build_report
from poutine_label.geometry import camera_from_json

CHROMIUM = Path("/usr/bin/chromium")
REQUIRE = os.environ.get("POUTINE_LABEL_REQUIRE_BROWSER", "") not in ("", "0")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--disable-extensions",
    "--disable-default-apps",
    "--mute-audio",
    "--hide-scrollbars",
]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not CHROMIUM.exists() and not REQUIRE,
        reason="needs Debian's chromium at /usr/bin/chromium (apt-get install chromium); "
        "set POUTINE_LABEL_REQUIRE_BROWSER=1 to make this a failure",
    ),
]

SCRIPT_PAYLOAD = (
    "<script>document.title='PWNED';window.__pwned='script';"
    "document.documentElement.setAttribute('data-pwned','script')</script>"
)
IMG_PAYLOAD = (
    "<img src=x onerror=\"window.__pwned='img';document.documentElement.setAttribute('data-pwned','img')\">"
)
EXPLANATION = f"A pedestrian waits at the crossing. {SCRIPT_PAYLOAD} {IMG_PAYLOAD} The ego keeps its lane."
CATEGORY = "<svg onload=\"window.__pwned='category'\"></svg><script>window.__pwned='category'</script>"


# ----------------------------------------------------------------------------------- DevTools client
class DevTools:
    """Just enough of RFC 6455 and the DevTools protocol: text frames, one page target."""

    def __init__(self, ws_url: str, timeout: float = 60.0) -> None:
        url = urllib.parse.urlparse(ws_url)
        self.sock = socket.create_connection((url.hostname, url.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {url.path} HTTP/1.1\r\nHost: {url.hostname}:{url.port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        self.buf = bytearray()
        while b"\r\n\r\n" not in self.buf:
            self.buf += self._recv()
        head, _, rest = bytes(self.buf).partition(b"\r\n\r\n")
        assert b" 101 " in head.split(b"\r\n")[0], head
        self.buf = bytearray(rest)
        self.next_id = 0
        self.events: list[dict[str, Any]] = []

    def _recv(self) -> bytes:
        chunk = self.sock.recv(1 << 20)
        if not chunk:
            raise ConnectionError("DevTools closed the connection")
        return chunk

    def _exact(self, n: int) -> bytes:
        while len(self.buf) < n:
            self.buf += self._recv()
        out = bytes(self.buf[:n])
        del self.buf[:n]
        return out

    def _send(self, payload: bytes, opcode: int = 0x1) -> None:
        header = bytearray([0x80 | opcode])
        n = len(payload)
        if n < 126:
            header.append(0x80 | n)
        elif n < 1 << 16:
            header += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            header += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        data = np.frombuffer(payload, dtype=np.uint8) ^ np.resize(np.frombuffer(mask, dtype=np.uint8), n)
        self.sock.sendall(bytes(header) + mask + data.tobytes())

    def _message(self) -> dict[str, Any]:
        parts = []
        while True:
            b0, b1 = self._exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._exact(8))[0]
            data = self._exact(n)
            opcode = b0 & 0x0F
            if opcode == 0x9:  # ping
                self._send(data, 0xA)
                continue
            if opcode == 0x8:
                raise ConnectionError("DevTools closed the websocket")
            parts.append(data)
            if b0 & 0x80:
                return json.loads(b"".join(parts))

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        mid = self.next_id
        self._send(json.dumps({"id": mid, "method": method, "params": params}).encode())
        while True:
            msg = self._message()
            if msg.get("id") == mid:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def wait_for(self, method: str, timeout: float = 60.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for i, event in enumerate(self.events):
                if event.get("method") == method:
                    return self.events.pop(i)
            self.events.append(self._message())
        raise TimeoutError(method)

    def evaluate(self, expression: str) -> Any:
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(result["exceptionDetails"])
        return result["result"].get("value")

    def open(self, path: Path) -> None:
        self.call("Page.enable")
        self.call("Page.navigate", url=path.resolve().as_uri())
        self.wait_for("Page.loadEventFired")

    def screenshot(self, clip: dict[str, float]) -> Image.Image:
        data = self.call(
            "Page.captureScreenshot", format="png", clip={**clip, "scale": 1}, captureBeyondViewport=True
        )["data"]
        return Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def browser(tmp_path):
    binary = shutil.which(str(CHROMIUM)) or shutil.which("chromium")
    if binary is None:
        pytest.fail("POUTINE_LABEL_REQUIRE_BROWSER is set but chromium is not installed")
    profile = tmp_path / "chromium-profile"
    proc = subprocess.Popen(
        [binary, *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0", "about:blank"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.is_file() and port_file.read_text().strip()) and time.monotonic() < deadline:
            if proc.poll() is not None:
                pytest.fail(f"chromium exited with {proc.returncode}")
            time.sleep(0.1)
        port = int(port_file.read_text().splitlines()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=30) as resp:
            targets = json.load(resp)
        page = next(t for t in targets if t["type"] == "page")
        tools = DevTools(page["webSocketDebuggerUrl"])
        tools.call(
            "Emulation.setDeviceMetricsOverride", width=1280, height=1000, deviceScaleFactor=1, mobile=False
        )
        yield tools
        tools.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture
def report(demo_dataset, tmp_path, scripted_engine):
    """A real store from the scripted engine on the demo data, with injected text, and its report."""
    store = hostile_demo_store(demo_dataset, tmp_path, category=CATEGORY, explanation=EXPLANATION)
    result = build_report(store, tmp_path / "report", ReportOptions(limit=6))
    assert result["frames"] == 6 and result["images_missing"] == 0
    return store, Path(result["file"])


MEASURE = """
(() => {
  const rect = (el) => { const r = el.getBoundingClientRect();
    return {x: r.left + window.scrollX, y: r.top + window.scrollY, w: r.width, h: r.height}; };
  return {
    title: document.title,
    pwned: window.__pwned === undefined ? null : String(window.__pwned),
    marker: document.documentElement.getAttribute('data-pwned'),
    scripts: document.querySelectorAll('script').length,
    stray_images: document.querySelectorAll('img:not(.front)').length,
    handlers: [...document.querySelectorAll('*')].filter(e => [...e.attributes].some(a => a.name.startsWith('on'))).length,
    csp: document.querySelector('meta[http-equiv="Content-Security-Policy"]').content,
    explanations: [...document.querySelectorAll('.explanation')].map(e => e.textContent),
    marks: [...document.querySelectorAll('.explanation mark')].map(m => [m.className, m.textContent]),
    cards: [...document.querySelectorAll('article.card')].map(card => {
      const img = card.querySelector('img.front');
      const svg = card.querySelector('svg.overlay');
      return {
        caption_id: card.dataset.captionId,
        img: img ? {complete: img.complete, natural: [img.naturalWidth, img.naturalHeight],
                    src: img.src.slice(0, 23), box: rect(img)} : null,
        overlay: svg ? {box: rect(svg), vb: [svg.viewBox.baseVal.width, svg.viewBox.baseVal.height]} : null,
        dots: [...card.querySelectorAll('circle.future-dot')].map(c => {
          const r = rect(c); return {t: Number(c.dataset.t), x: r.x + r.w / 2, y: r.y + r.h / 2, r: r.w / 2}; }),
        bev: rect(card.querySelector('svg.bev')),
        flags: [...card.querySelectorAll('ul.flags li')].map(li => li.dataset.rule),
      };
    }),
    charts: [...document.querySelectorAll('figure.chart')].map(f => ({
      kind: f.dataset.chart,
      bars: [...f.querySelectorAll('g.bar')].map(g => {
        const r = g.querySelector('rect'); return {label: g.dataset.label, value: g.dataset.value,
          width: r.getBBox().width, box: rect(r)}; }),
    })),
  };
})()
"""


def expected_pixels(caption: dict[str, Any]) -> list[tuple[float, float, float]]:
    """The future projected with the stored calibration: (t, u, v) in native pixels, inside only."""
    cal = json.loads(caption["calibrations_json"])[caption["front_camera"]]
    uv, valid = camera_from_json(cal).project(np.asarray(caption["future"]))
    out = []
    for i, ((u, v), ok) in enumerate(zip(uv, valid, strict=True)):
        if ok and 0 <= u <= cal["width"] and 0 <= v <= cal["height"]:
            out.append((0.25 * (i + 1), float(u), float(v)))
    return out


def test_report_renders_images_charts_and_overlays_on_the_projected_points(browser, report):
    store, html = report
    browser.open(html)
    page = browser.evaluate(MEASURE)
    captions = {c["caption_id"]: c for c in store.iter_captions()}
    assert len(page["cards"]) == 6
    for card in page["cards"]:
        caption = captions[card["caption_id"]]
        img = card["img"]
        assert img["complete"] and img["natural"][0] > 0 and img["src"] == "data:image/jpeg;base64,"
        assert card["overlay"]["box"] == pytest.approx(img["box"], abs=0.51)  # the overlay covers the image
        cal = json.loads(caption["calibrations_json"])["FRONT"]
        assert card["overlay"]["vb"] == [cal["width"], cal["height"]]
        expected = expected_pixels(caption)
        assert len(expected) >= 10 and len(card["dots"]) == len(expected)
        box = img["box"]
        for dot, (t, u, v) in zip(card["dots"], expected, strict=True):
            assert dot["t"] == t
            assert dot["x"] == pytest.approx(box["x"] + u * box["w"] / cal["width"], abs=0.75)
            assert dot["y"] == pytest.approx(box["y"] + v * box["h"] / cal["height"], abs=0.75)
        assert set(card["flags"]) >= {"length"}

    # pixels: each image is drawn (not blank), and every dot is magenta where it was projected
    checked = 0
    for card in page["cards"]:
        box = card["img"]["box"]
        shot = np.asarray(
            browser.screenshot({"x": box["x"], "y": box["y"], "width": box["w"], "height": box["h"]})
        )
        assert shot.std() > 20, "the front image did not render"
        dots = card["dots"]
        on_top = [  # dots whose centre no later (drawn above) dot covers
            d
            for i, d in enumerate(dots)
            if all(np.hypot(d["x"] - e["x"], d["y"] - e["y"]) > e["r"] + 2 for e in dots[i + 1 :])
            and 1 <= d["x"] - box["x"] < box["w"] - 1
            and 1 <= d["y"] - box["y"] < box["h"] - 1
        ]
        assert len(on_top) >= 3
        for dot in on_top:
            px = shot[round(dot["y"] - box["y"]), round(dot["x"] - box["x"])]
            assert abs(int(px[0]) - 255) < 40 and int(px[1]) < 60 and abs(int(px[2]) - 255) < 40, px
            checked += 1
    assert checked >= 20

    charts = {c["kind"]: c for c in page["charts"]}
    assert set(charts) == {"yes-rate", "speed", "command", "flags"}
    bars = {b["label"]: b for b in charts["yes-rate"]["bars"]}
    assert bars["pedestrian"]["width"] == pytest.approx(260) and bars["animal"]["width"] == 0
    bar = bars["pedestrian"]["box"]
    shot = np.asarray(
        browser.screenshot({"x": bar["x"], "y": bar["y"], "width": bar["w"], "height": bar["h"]})
    )
    assert np.abs(shot[shot.shape[0] // 2, shot.shape[1] // 2].astype(int) - [58, 120, 194]).max() < 8
    flag_bars = {b["label"]: b for b in charts["flags"]["bars"]}
    assert flag_bars["length"]["width"] == pytest.approx(260) and flag_bars["speed"]["width"] > 0


def test_injected_markup_is_shown_as_text_and_never_runs(browser, report):
    _, html = report
    browser.open(html)
    page = browser.evaluate(MEASURE)
    assert page["title"] == "poutine-label caption audit"
    assert page["pwned"] is None and page["marker"] is None
    assert page["scripts"] == 0 and page["stray_images"] == 0 and page["handlers"] == 0
    assert page["csp"] == CSP
    assert all(SCRIPT_PAYLOAD in text and IMG_PAYLOAD in text for text in page["explanations"])
    assert ["yes", "pedestrian"] in page["marks"] and ["yes", "crossing"] not in page["marks"]
    body = browser.evaluate("document.body.innerText")
    assert CATEGORY in body  # the dataset's category, as text


def test_the_content_security_policy_alone_stops_scripts(browser, tmp_path):
    # The second layer: if escaping ever failed, the report's CSP still forbids script execution.
    page = tmp_path / "csp.html"
    page.write_text(
        f'<!DOCTYPE html><html><head><meta http-equiv="Content-Security-Policy" content="{CSP}">'
        "<title>safe</title></head><body>"
        "<script>document.title='PWNED';window.__pwned=1</script>"
        '<img src=x onerror="window.__pwned=2"><svg onload="window.__pwned=3"></svg>'
        "</body></html>"
    )
    browser.open(page)
    assert browser.evaluate("[document.title, window.__pwned === undefined]") == ["safe", True]
