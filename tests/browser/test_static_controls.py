"""Safety actions on the static pages in headless Chromium against a real backend: the E-stop on the
status and supervisor pages, Acknowledge on the supervisor page (refusal reason and success on
screen), buttons that never move while text and events change, a red E-stop in the pixels, and the
link state (backend lost, grey numbers, reconnect by itself)."""

from __future__ import annotations

import io
import json
import re
import time

import httpx
import numpy as np
import pytest
from PIL import Image

from tests.conftest import start_console, stop_console

pytestmark = pytest.mark.browser

LATCHED = re.compile(r"E-stop latched at loop time (\d+\.\d{3}) s")
ACKED = re.compile(r"acknowledged at loop time (\d+\.\d{3}) s")
GREY = "rgb(154, 160, 166)"  # style.css: numbers of a page whose backend is lost


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A backend of our own: these tests latch e-stops, which would disturb other modules' server."""
    rc = start_console(tmp_path_factory.mktemp("static-controls"))
    yield rc
    stop_console(rc)


def _state(rc) -> dict:
    return httpx.get(rc.api_url + "/api/state", headers=rc.headers("supervisor"), timeout=5.0).json()


def _wait_safety(rc, wanted: str, timeout_s: float = 15.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        st = _state(rc)
        if st["safety"]["state"] == wanted:
            return st
        assert time.monotonic() < deadline, f"safety stayed {st['safety']} (wanted {wanted})"
        time.sleep(0.05)


def _clear_alarm(rc, timeout_s: float = 15.0) -> None:
    """Acknowledge whatever is latched (retrying while the controlled stop brakes) until normal."""
    deadline = time.monotonic() + timeout_s
    while _state(rc)["safety"]["state"] != "normal":
        assert time.monotonic() < deadline, "the alarm could not be acknowledged"
        httpx.post(rc.api_url + "/api/reset", headers=rc.headers("supervisor"), timeout=5.0)
        time.sleep(0.05)


def _events(rc, kind: str) -> list[dict]:
    return httpx.get(rc.api_url + "/api/events", params={"kind": kind}, headers=rc.headers("supervisor"),
                     timeout=5.0).json()


def _open(browser, url: str, ready: str = "backend link ok"):
    page = browser.new_page()
    page.goto(url)
    try:
        page.wait_for_function(f"() => document.getElementById('link-banner').textContent === {json.dumps(ready)}",
                               timeout=30_000)
    except Exception:
        raise AssertionError(f"link never ok on {url}: {page.inner_text('#link-banner')!r}") from None
    page.wait_for_function("() => document.getElementById('depth').textContent.includes('mm')", timeout=20_000)
    return page


def _wait_text(page, selector: str, pattern: re.Pattern, timeout_ms: int = 15_000) -> None:
    page.wait_for_function("([sel, pat]) => new RegExp(pat).test(document.querySelector(sel).textContent)",
                           arg=[selector, pattern.pattern], timeout=timeout_ms)


def _status_url(rc, role: str = "operator") -> str:
    return f"{rc.api_url}/?token={rc.operator_token if role == 'operator' else rc.supervisor_token}"


def _supervisor_url(rc) -> str:
    return f"{rc.api_url}/supervisor.html?token={rc.supervisor_token}"


def _fully_shown(page, selector: str) -> bool:
    """The element is inside the viewport and its text is not cut (no ellipsis)."""
    return page.eval_on_selector(selector, """el => {
        const r = el.getBoundingClientRect();
        return r.top >= 0 && r.left >= 0 && r.bottom <= innerHeight && r.right <= innerWidth
            && el.scrollWidth <= el.clientWidth && getComputedStyle(el).visibility === 'visible';
    }""")


def _pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=float).reshape(-1, 3)


def _red_fraction(png: bytes) -> float:
    r, g, b = _pixels(png).T
    return float(np.mean((r >= 120) & (r >= 2.5 * g) & (r >= 2.5 * b)))


def _mean_rgb(png: bytes) -> tuple[float, float, float]:
    return tuple(float(x) for x in _pixels(png).mean(axis=0))


def test_status_page_estop_latches_and_shows_the_loop_time(server, browser):
    _clear_alarm(server)
    page = _open(browser, _status_url(server))
    try:
        n_before = len(_events(server, "estop"))
        page.get_by_role("button", name="E-STOP").click()
        _wait_text(page, "#estop-result", LATCHED)
        shown = LATCHED.search(page.inner_text("#estop-result")).group(1)
        assert _fully_shown(page, "#estop-result")
        assert _state(server)["safety"]["state"] != "normal"
        estops = _events(server, "estop")
        assert len(estops) == n_before + 1
        assert f"{estops[-1]['t_s']:.3f}" == shown  # the loop time the API answered, not the page's clock
        # The page also shows the latch in its Safety row (from the stream and /api/state).
        page.wait_for_function("() => /ESTOP/.test(document.getElementById('safety').textContent)", timeout=10_000)

        # Keyboard: the E-stop is a real button, so Space on it sends another e-stop.
        page.focus("#estop")
        page.keyboard.press("Space")
        deadline = time.monotonic() + 15.0
        while len(_events(server, "estop")) < n_before + 2:
            assert time.monotonic() < deadline, "Space on the focused E-stop sent nothing"
            time.sleep(0.05)
        second = f"{_events(server, 'estop')[-1]['t_s']:.3f}"
        page.wait_for_function(f"() => document.getElementById('estop-result').textContent"
                               f".includes('loop time {second} s')", timeout=15_000)
    finally:
        page.close()
        _clear_alarm(server)


def test_supervisor_page_acknowledge_refusal_and_success(server, browser):
    _clear_alarm(server)
    page = _open(browser, _supervisor_url(server))
    try:
        ack = page.get_by_role("button", name="Acknowledge alarm")
        # Nothing latched: disabled, and the alarm line says why.
        page.wait_for_function("() => document.getElementById('ack').disabled", timeout=10_000)
        assert "no alarm latched" in page.inner_text("#alarm-line")

        page.get_by_role("button", name="E-STOP").click()
        _wait_text(page, "#estop-result", LATCHED)
        page.wait_for_function("() => !document.getElementById('ack').disabled", timeout=10_000)
        page.wait_for_function("() => /ESTOP · high priority · emergency stop pressed/"
                               ".test(document.getElementById('alarm-line').textContent)", timeout=10_000)
        assert _fully_shown(page, "#alarm-line")
        _wait_safety(server, "safe")  # the controlled stop is over

        # Another supervisor acknowledges first (a real POST /api/reset), then this page's request goes
        # through unchanged: the API refuses it, and the page shows the API's reason.
        def other_supervisor_first(route):
            r = httpx.post(server.api_url + "/api/reset", headers=server.headers("supervisor"), timeout=5.0)
            assert r.status_code == 200, r.text
            route.continue_()

        page.route("**/api/reset", other_supervisor_first)
        with page.expect_response("**/api/reset") as resp_info:
            ack.click()
        resp = resp_info.value
        assert resp.status == 409
        detail = resp.json()["detail"]
        assert detail.startswith("nothing to acknowledge")
        page.wait_for_function(f"() => document.getElementById('ack-result').textContent"
                               f" === {json.dumps('acknowledge refused (HTTP 409): ' + detail)}", timeout=10_000)
        assert _fully_shown(page, "#ack-result")
        page.unroute("**/api/reset")
        # The alarm is gone (acknowledged elsewhere): the button is disabled again, with the reason.
        page.wait_for_function("() => document.getElementById('ack').disabled", timeout=10_000)
        page.wait_for_function("() => /no alarm latched/.test(document.getElementById('alarm-line').textContent)",
                               timeout=10_000)

        # Success: e-stop again, wait until the stop has completed, acknowledge from the page.
        page.get_by_role("button", name="E-STOP").click()
        page.wait_for_function("() => !document.getElementById('ack').disabled", timeout=15_000)
        _wait_safety(server, "safe")
        ack.click()
        _wait_text(page, "#ack-result", ACKED)
        shown = ACKED.search(page.inner_text("#ack-result")).group(1)
        assert f"{_events(server, 'alarm_ack')[-1]['t_s']:.3f}" == shown
        _wait_safety(server, "normal")
        page.wait_for_function("() => document.getElementById('ack').disabled", timeout=10_000)
    finally:
        page.close()
        _clear_alarm(server)


def test_safety_buttons_do_not_move_while_text_and_events_change(server, browser):
    _clear_alarm(server)
    status = _open(browser, _status_url(server))
    sup = _open(browser, _supervisor_url(server))
    try:
        buttons = [(status, "#estop"), (sup, "#estop"), (sup, "#ack")]
        lines = [(status, "#estop-result"), (status, "#safety"), (sup, "#alarm-line"), (sup, "#ack-result"),
                 (sup, "#estop-result"), (sup, "#error")]
        first = [p.locator(sel).bounding_box() for p, sel in buttons]
        assert all(b and b["width"] > 100 and b["height"] > 60 for b in first), first
        events_before = status.locator("#events li").count()
        seen: set[tuple[str, str]] = set()
        def ack_when_enabled():  # refused while braking, else accepted: either way new text
            sup.wait_for_function("() => !document.getElementById('ack').disabled", timeout=15_000)
            sup.click("#ack")

        actions = [
            lambda: status.click("#estop"),
            ack_when_enabled,
            lambda: sup.click("#estop"),
            lambda: sup.click("#report"),  # "no session yet" in the supervisor's error line
            lambda: _clear_alarm(server),
            lambda: sup.click("#estop"),
            ack_when_enabled,
        ]
        start = time.monotonic()
        step = 0
        while time.monotonic() - start < 6.0 or step < len(actions):
            if step < len(actions) and time.monotonic() - start > 0.7 * step:
                actions[step]()
                step += 1
            for (p, sel), b0 in zip(buttons, first):
                b = p.locator(sel).bounding_box()
                assert b is not None and all(abs(b[k] - b0[k]) <= 0.5 for k in b0), (sel, b0, b)
            for p, sel in lines:
                seen.add((sel, p.locator(sel).text_content()))
            status.wait_for_timeout(100)
        # The content really changed meanwhile: several distinct texts, new events on the list.
        assert len({t for s, t in seen if s.endswith("result")}) >= 4, seen
        assert status.locator("#events li").count() > events_before
    finally:
        status.close()
        sup.close()
        _clear_alarm(server)


def test_estop_buttons_are_predominantly_red(server, browser):
    for url in (_status_url(server), _supervisor_url(server)):
        page = _open(browser, url)
        try:
            shot = page.locator("#estop").screenshot()
            assert _red_fraction(shot) >= 0.6, url
            if "supervisor" in url:  # Acknowledge must not look like a second e-stop
                assert _red_fraction(page.locator("#ack").screenshot()) < 0.1
        finally:
            page.close()


def test_link_state_lost_grey_and_reconnects_by_itself(server, browser):
    """The stream runs through Playwright's WebSocket route to the real server, so the test can make
    it fall silent, refuse or close it, and hold back the API's own `link` heartbeats."""
    conns = []  # (page side, server side) of every connection that reached the server
    held = {"on": False}

    def on_ws(ws):
        if held["on"]:  # the backend is "down": the page's attempt is closed at once
            ws.close(code=1013, reason="held by the test")
            return
        conns.append((ws, ws.connect_to_server()))

    page = browser.new_page()
    page.route_web_socket(re.compile(r".*/api/stream.*"), on_ws)
    try:
        page.goto(_status_url(server))
        page.wait_for_function("() => document.getElementById('link-banner').textContent === 'backend link ok'",
                               timeout=30_000)
        page.wait_for_function("() => document.getElementById('depth').textContent.includes('mm')", timeout=20_000)
        depth_color = page.eval_on_selector("#depth", "el => getComputedStyle(el).color")
        assert depth_color != GREY
        # Every text the strip shows, in order (a state may last only a fraction of a second).
        page.evaluate("""() => {
            const el = document.getElementById('link-banner');
            window.bannerLog = [el.textContent];
            new MutationObserver(() => window.bannerLog.push(el.textContent))
                .observe(el, {childList: true, characterData: true, subtree: true});
        }""")

        def logged(pattern: str, timeout_ms: int = 20_000) -> None:
            page.wait_for_function("(pat) => window.bannerLog.some((t) => new RegExp(pat).test(t))",
                                   arg=pattern, timeout=timeout_ms)

        # 1. Silence: the server's messages stop reaching the page, and new attempts are refused.
        held["on"] = True
        conns[0][1].on_message(lambda message: None)
        page.wait_for_function(f"""() => {{
            const grey = (id) => getComputedStyle(document.getElementById(id)).color === {json.dumps(GREY)};
            return /^backend lost: no message from the stream for \\d+\\.\\d s/
                .test(document.getElementById('link-banner').textContent) && grey('depth') && grey('loop_time');
        }}""", timeout=10_000)
        r, g, b = _mean_rgb(page.locator("#link-banner").screenshot())
        assert r > 200 and 60 < g < 160 and b < 80, (r, g, b)  # the orange strip a person notices
        assert _fully_shown(page, "#estop")
        # The page drops the silent socket and dials again by itself, backing off: 0.25, 0.5, 1 s ...
        logged(r"^backend lost: stream closed \(code 1013, held by the test\); reconnecting in 1\.00 s")
        assert page.eval_on_selector("#depth", "el => getComputedStyle(el).color") == GREY
        held["on"] = False
        page.wait_for_function("() => document.getElementById('link-banner').textContent === 'backend link ok'",
                               timeout=20_000)
        assert len(conns) == 2
        page.wait_for_function(f"() => getComputedStyle(document.getElementById('depth')).color === "
                               f"{json.dumps(depth_color)}", timeout=5_000)

        # 2. The socket closes: lost at once; the back-off started again after the good connection.
        conns[1][0].close(code=1011, reason="test closes the stream")
        logged(r"^backend lost: stream closed \(code 1011, test closes the stream\); reconnecting in 0\.25 s")
        page.wait_for_function("() => document.getElementById('link-banner').textContent === 'backend link ok'",
                               timeout=20_000)
        assert len(conns) == 3

        # 3. A heartbeat saying the loop is lost while frames still flow: shown with its reason. The
        # server's own heartbeats (saying ok) are held back from here on, everything else goes through.
        page_ws, server_ws = conns[2]
        server_ws.on_message(lambda m: None if '"type":"link"' in str(m) else page_ws.send(m))
        page_ws.send(json.dumps({"type": "link", "loop": "lost", "reason": "loop heartbeat 1.20 s old"}))
        page.wait_for_function(f"""() => document.getElementById('link-banner').textContent
            === 'backend lost: loop heartbeat 1.20 s old'
            && getComputedStyle(document.getElementById('depth')).color === {json.dumps(GREY)}""", timeout=10_000)
        page_ws.send(json.dumps({"type": "link", "loop": "ok", "reason": ""}))
        page.wait_for_function("() => document.getElementById('link-banner').textContent === 'backend link ok'",
                               timeout=10_000)
    finally:
        page.close()
