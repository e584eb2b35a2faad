"""The console's alert line and greyed status (console/app.py): what a person reads when things go wrong."""

from __future__ import annotations

from console.app import alert_text, grey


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
