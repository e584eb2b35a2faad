"""The console's press debounce (console/app.py ConsoleApp._press): a bounce is one press however late
it reaches the console, a press after the debounce counts."""

from __future__ import annotations

import threading
import time

import pytest

from backend.api.schemas import PressAck
from console import app as console_app
from console.app import ConsoleApp
from tests.conftest import free_port


class SlowClient:
    """POST /api/press answered only once `release` is set (a loaded machine, as slow as the test wants)."""

    def __init__(self) -> None:
        self.presses = 0
        self.started = threading.Event()
        self.release = threading.Event()

    def press(self) -> PressAck:
        self.started.set()
        assert self.release.wait(30.0)
        self.presses += 1
        return PressAck(press_id=self.presses, event_seq=self.presses, loop_time_s=1.0, seq=5000,
                        pos_m=0.05, tip_depth_m=0.03)


@pytest.fixture
def app():
    port = free_port()
    a = ConsoleApp(SlowClient(), "127.0.0.1", port)
    yield a
    a.server.stop()


def test_a_bounce_behind_a_slow_answer_is_the_same_press(app):
    first = threading.Thread(target=app._press)
    first.start()
    assert app.client.started.wait(5.0)
    time.sleep(console_app.PRESS_DEBOUNCE_S + 0.05)  # later than the debounce after the key, yet in flight
    app._press()
    app.client.release.set()
    first.join()
    assert app.client.presses == 1 and "Press #1 acknowledged" in app.ack.content
    app._press()  # right after the answer: still the bounce
    assert app.client.presses == 1


def test_a_press_after_the_debounce_counts(app):
    app.client.release.set()
    app._press()
    time.sleep(console_app.PRESS_DEBOUNCE_S + 0.05)
    app._press()
    assert app.client.presses == 2 and "Press #2 acknowledged" in app.ack.content
