"""The viser console in headless Chromium: depth changes live, the button's press reaches the backend."""

from __future__ import annotations

import re
import time

import httpx
import pytest

pytestmark = pytest.mark.browser

DEPTH = re.compile(r"Needle depth:\s*(-?\d+\.\d+)\s*mm")


def _depth(page) -> float | None:
    m = DEPTH.search(page.inner_text("body"))
    return float(m.group(1)) if m else None


def test_console_shows_moving_needle_and_press_is_recorded(running, browser, tmp_path):
    page = browser.new_page()
    page.goto(running.console_url)
    page.wait_for_function("() => /Needle depth:/.test(document.body.innerText)", timeout=30_000)
    first = _depth(page)
    deadline = time.monotonic() + 10.0
    changed = None
    while time.monotonic() < deadline:
        page.wait_for_timeout(250)
        d = _depth(page)
        if d is not None and first is not None and abs(d - first) >= 0.01:
            changed = d
            break
    assert changed is not None, f"depth stayed at {first} mm"
    page.screenshot(path=str(tmp_path / "console.png"))

    before = httpx.get(running.api_url + "/api/events", params={"kind": "press"},
                       headers=running.headers(), timeout=3.0).json()
    button = page.get_by_role("button", name="Membrane detected")
    button.click()
    page.wait_for_function("() => /Press #\\d+ acknowledged/.test(document.body.innerText)", timeout=10_000)
    text = page.inner_text("body")
    m = re.search(r"Press #(\d+) acknowledged at needle depth\s*(-?\d+\.\d+)\s*mm", text)
    assert m, text
    after = httpx.get(running.api_url + "/api/events", params={"kind": "press"},
                      headers=running.headers(), timeout=3.0).json()
    new = [e for e in after if e["seq"] not in {b["seq"] for b in before}]
    assert len(new) == 1, new
    assert int(new[0]["value"]) == int(m.group(1))
    assert new[0]["tip_depth_m"] * 1e3 == pytest.approx(float(m.group(2)), abs=0.006)
    page.close()


def test_status_page_reads_the_stream(running, browser):
    page = browser.new_page()
    page.goto(f"{running.api_url}/?token={running.operator_token}")
    page.wait_for_function("() => document.getElementById('health').textContent.includes('ok')", timeout=15_000)
    page.wait_for_function("() => document.getElementById('depth').textContent.includes('mm')", timeout=15_000)
    page.wait_for_function("() => document.getElementById('steps').textContent.includes('/')", timeout=15_000)
    assert "mm" in page.inner_text("#depth")
    page.close()
