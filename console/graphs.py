"""Rolling force graph over the last 5 s, from min/max buckets: measured tip, shaft and hand force, the
friction estimator's tip force and friction beside them (dashed), and a marker at every phase change
and detector event (drawn on the measured tip-force curve at the event's loop time)."""

from __future__ import annotations

import collections
import threading

import numpy as np
import viser
import viser.uplot as uplot

from backend.api.schemas import FrameMsg

WINDOW_S = 5.0
# (channel, label, colour, dash): the estimates share their measured counterpart's colour.
SERIES = (("tip_force_n", "tip", "#1f77b4", None), ("shaft_force_n", "shaft", "#ff7f0e", None),
          ("hand_force_n", "hand", "#2ca02c", None),
          ("est_tip_force_n", "est. tip", "#1f77b4", (6, 4)), ("est_friction_n", "est. friction", "#ff7f0e", (6, 4)))
MARKER_CHANNEL = "tip_force_n"
MAX_MARKERS = 200


def marker_values(t: np.ndarray, y: np.ndarray, event_t: list[float]) -> np.ndarray:
    """A series (len(t),) that is NaN except at the sample nearest each event time, where it is y.

    t (n,) increasing loop times (s), y (n,) the curve the markers sit on; events outside t are dropped.
    """
    out = np.full(t.shape, np.nan)
    if len(t) == 0 or not event_t:
        return out
    et = np.asarray(event_t, dtype=float)
    et = et[(et >= t[0]) & (et <= t[-1])]
    idx = np.clip(np.searchsorted(t, et), 0, len(t) - 1)
    prev = np.clip(idx - 1, 0, len(t) - 1)
    idx = np.where(np.abs(t[prev] - et) < np.abs(t[idx] - et), prev, idx)
    out[idx] = y[idx]
    return out


def peak_preserving(mins: list[float], maxs: list[float]) -> list[float]:
    """One value per bucket: whichever extreme is larger in magnitude, so spikes survive."""
    return [hi if abs(hi) >= abs(lo) else lo for lo, hi in zip(mins, maxs)]


class ForceGraph:
    def __init__(self, server: viser.ViserServer, max_points: int = 2000) -> None:
        self._lock = threading.Lock()
        self._t = collections.deque(maxlen=max_points)
        self._y = {name: collections.deque(maxlen=max_points) for name, _, _, _ in SERIES}
        self._events: collections.deque[float] = collections.deque(maxlen=MAX_MARKERS)
        lines = []
        for _, label, color, dash in SERIES:
            kw = {"dash": list(dash)} if dash else {}
            lines.append(uplot.Series(label=f"{label} [N]", stroke=color, width=1.5, **kw))
        markers = uplot.Series(label="events", stroke="#d62728", width=0,
                               points=uplot.Series_Points(show=True, size=9, fill="#d62728"))
        self.plot = server.gui.add_uplot(
            data=(np.zeros(2), *(np.zeros(2) for _ in SERIES), np.full(2, np.nan)),
            series=(uplot.Series(label="t [s]"), *lines, markers),
            title="Force [N] vs time [s] (last 5 s)",
            scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
            aspect=1.6,
        )

    def add(self, frame: FrameMsg) -> None:
        with self._lock:
            self._t.extend(frame.bucket_t_s)
            n = len(frame.bucket_t_s)
            for name, _, _, _ in SERIES:
                ch = frame.channels.get(name)
                self._y[name].extend(peak_preserving(ch.min, ch.max) if ch is not None else [float("nan")] * n)

    def add_event(self, t_s: float) -> None:
        """Mark a phase change / detector event at loop time t_s (s)."""
        with self._lock:
            self._events.append(t_s)

    def clear_events(self) -> None:
        with self._lock:
            self._events.clear()

    def render(self) -> None:
        with self._lock:
            if len(self._t) < 2:
                return
            t = np.fromiter(self._t, float)
            keep = t >= t[-1] - WINDOW_S
            ys = [np.fromiter(self._y[name], float)[keep] for name, _, _, _ in SERIES]
            tk = t[keep]
            marks = marker_values(tk, ys[[s[0] for s in SERIES].index(MARKER_CHANNEL)], list(self._events))
            data = (tk, *ys, marks)
        self.plot.data = data
