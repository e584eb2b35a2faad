"""Rolling force graph: tip, shaft and hand force (N) over the last 5 s, from min/max buckets."""

from __future__ import annotations

import collections
import threading

import numpy as np
import viser
import viser.uplot as uplot

from backend.api.schemas import FrameMsg

WINDOW_S = 5.0
SERIES = (("tip_force_n", "tip", "#1f77b4"), ("shaft_force_n", "shaft", "#ff7f0e"),
          ("hand_force_n", "hand", "#2ca02c"))


def peak_preserving(mins: list[float], maxs: list[float]) -> list[float]:
    """One value per bucket: whichever extreme is larger in magnitude, so spikes survive."""
    return [hi if abs(hi) >= abs(lo) else lo for lo, hi in zip(mins, maxs)]


class ForceGraph:
    def __init__(self, server: viser.ViserServer, max_points: int = 2000) -> None:
        self._lock = threading.Lock()
        self._t = collections.deque(maxlen=max_points)
        self._y = {name: collections.deque(maxlen=max_points) for name, _, _ in SERIES}
        self.plot = server.gui.add_uplot(
            data=(np.zeros(2), *(np.zeros(2) for _ in SERIES)),
            series=(uplot.Series(label="t [s]"),
                    *(uplot.Series(label=f"{label} [N]", stroke=color, width=1.5) for _, label, color in SERIES)),
            title="Force [N] vs time [s] (last 5 s)",
            scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
            aspect=1.6,
        )

    def add(self, frame: FrameMsg) -> None:
        with self._lock:
            self._t.extend(frame.bucket_t_s)
            for name, _, _ in SERIES:
                ch = frame.channels[name]
                self._y[name].extend(peak_preserving(ch.min, ch.max))

    def render(self) -> None:
        with self._lock:
            if len(self._t) < 2:
                return
            t = np.fromiter(self._t, float)
            keep = t >= t[-1] - WINDOW_S
            data = (t[keep], *(np.fromiter(self._y[name], float)[keep] for name, _, _ in SERIES))
        self.plot.data = data
