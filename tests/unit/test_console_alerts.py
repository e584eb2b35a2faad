"""The console's alert line and greyed status (console/app.py): what a person reads when things go wrong."""

from __future__ import annotations

from console.app import alert_text, grey
from tests.conftest import free_port


def test_a_lost_link_comes_first_with_its_reason():
    text = alert_text("lost: control loop process exited (exit code -9)", "ESTOP, high priority: e-stop", None)
    assert text.startswith("**BACKEND LOST** — control loop process exited (exit code -9)")
    assert "reconnecting by itself" in text
    assert text.index("BACKEND LOST") < text.index("ALARM")


def test_alarm_and_warning_are_both_shown_and_quiet_means_connected():
    text = alert_text("connected", "ESTOP, high priority: emergency stop pressed", "behind real time")
    assert "**ALARM** ESTOP" in text and "supervisor page" in text and "Warning: behind real time" in text
    assert alert_text("connected", None, None) == "Backend link: connected · no alarm"
    assert alert_text("connecting", None, None) == "Backend link: connecting"


def test_grey_keeps_every_line_and_drops_heading_marks():
    out = grey(["### Needle depth: 1.00 mm", "**Tip:** 10 mN"])
    assert out.count("<span") == 2 and "Needle depth: 1.00 mm" in out and "###" not in out
    assert "**Tip:** 10 mN" in out


def _alarm(seq: int, label: str, until_cleared: bool, kind: str = "alarm"):
    from backend.api.schemas import EventMsg

    return EventMsg(seq=seq, kind=kind, label=label, t_s=1.0, sample_seq=seq, pos_m=0.05, tip_depth_m=0.03,
                    value=1.0, priority="low", warning=True, until_cleared=until_cleared, message=label.lower())


def test_a_limit_notice_goes_after_a_while_a_raised_warning_only_when_cleared(monkeypatch):
    from console import app as console_app
    from console.app import ConsoleApp

    port = free_port()
    app = ConsoleApp(object(), "127.0.0.1", port)
    now = [100.0]
    monkeypatch.setattr(console_app.time, "monotonic", lambda: now[0])
    try:
        app._on_message(_alarm(1, "VELOCITY_LIMIT", False))
        app._render()
        assert "velocity_limit" in app.alert.content
        now[0] += console_app.LIMIT_NOTICE_S + 0.1
        app._render()
        assert app.alert.content == "Backend link: connecting"  # gone, although nothing cleared it

        app._on_message(_alarm(2, "BEHIND_REAL_TIME", True))
        app._on_message(_alarm(3, "VELOCITY_LIMIT", False))  # does not hide the raised warning
        now[0] += 60.0
        app._render()
        assert "behind_real_time" in app.alert.content
        cleared = _alarm(4, "BEHIND_REAL_TIME", True).model_copy(update={"kind": "alarm_cleared", "warning": False})
        app._on_message(cleared)
        app._render()
        assert "behind_real_time" not in app.alert.content
    finally:
        app.server.stop()
