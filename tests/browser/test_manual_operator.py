"""A person drives the simulated needle from the console: the hand-speed slider (manual operator)."""

from __future__ import annotations

import time

import httpx
import pytest

from tests.conftest import start_console, stop_console

pytestmark = pytest.mark.browser


def test_slider_drives_the_needle_and_stop_holds_it(browser, tmp_path):
    rc = start_console(tmp_path, "--operator", "manual")
    page = browser.new_page()
    try:
        page.goto(rc.console_url)
        stop = page.get_by_role("button", name="Stop hand")
        stop.wait_for(timeout=30_000)
        slider = page.get_by_role("slider").first
        p0 = httpx.get(rc.api_url + "/api/state", headers=rc.headers(), timeout=5).json()["pos_m"]
        slider.focus()
        for _ in range(8):  # 8 x 0.5 mm/s = 4 mm/s
            page.keyboard.press("ArrowRight")
        deadline = time.monotonic() + 10.0
        moved = 0.0
        while time.monotonic() < deadline and moved < 0.002:
            time.sleep(0.25)
            moved = httpx.get(rc.api_url + "/api/state", headers=rc.headers(), timeout=5).json()["pos_m"] - p0
        assert moved >= 0.002, f"needle moved only {moved * 1e3:.2f} mm"
        events = httpx.get(rc.api_url + "/api/events", params={"kind": "operator"}, headers=rc.headers(),
                           timeout=5).json()
        assert events and events[-1]["value"] > 0.0
        stop.click()
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            ev = httpx.get(rc.api_url + "/api/events", params={"kind": "operator"}, headers=rc.headers(),
                           timeout=5).json()
            if ev[-1]["value"] == 0.0:
                break
            time.sleep(0.2)
        assert ev[-1]["value"] == 0.0
    finally:
        page.close()
        stop_console(rc)
