"""Console graph and scene helpers: estimator series beside the measured ones, event markers at time and depth."""

from __future__ import annotations

import types

import numpy as np
import pytest

from backend.api.stream import build_frame
from backend.types import SAMPLE_DTYPE
from console.graphs import SERIES, ForceGraph, marker_values
from console.scene import BLOCK_HALF_CM, event_marker_position


def test_marker_values_put_each_event_on_the_nearest_sample():
    t = np.arange(10) * 0.1
    y = np.arange(10) * 1.0
    m = marker_values(t, y, [0.21, 0.64, 5.0])  # 5.0 s lies outside the window
    assert np.flatnonzero(~np.isnan(m)).tolist() == [2, 6]
    assert m[2] == 2.0 and m[6] == 6.0
    assert np.isnan(marker_values(t, y, [])).all()


class _Plot:
    data = None
    visible = True


def _graph() -> ForceGraph:
    plot = _Plot()
    server = types.SimpleNamespace(gui=types.SimpleNamespace(add_uplot=lambda **kw: plot))
    return ForceGraph(server)


def test_graph_shows_estimates_beside_measured_and_marks_events():
    rows = np.zeros(2500, SAMPLE_DTYPE)
    rows["seq"] = np.arange(1, 2501)
    rows["t_s"] = rows["seq"] * 2e-4
    rows["tip_force_n"] = 0.3
    rows["est_tip_force_n"] = 0.25
    rows["est_friction_n"] = 0.7
    g = _graph()
    g.add(build_frame(rows, 25, lost=0))
    g.add_event(0.25)  # e.g. a puncture event's loop time
    g.render()
    names = [s[0] for s in SERIES]
    t, *ys, marks = g.plot.data
    assert len(ys) == len(SERIES) and "est_tip_force_n" in names and "est_friction_n" in names
    assert np.all(ys[names.index("est_tip_force_n")] == 0.25) and np.all(ys[names.index("est_friction_n")] == 0.7)
    hit = np.flatnonzero(~np.isnan(marks))
    assert len(hit) == 1 and abs(t[hit[0]] - 0.25) <= 0.005 and marks[hit[0]] == 0.3  # on the tip curve
    g.clear_events()
    g.render()
    assert np.isnan(g.plot.data[-1]).all()


def test_event_markers_sit_at_the_event_depth():
    x, y, z = event_marker_position(0.035, detection=True)
    assert x == pytest.approx(3.5) and y == 0.0 and z > BLOCK_HALF_CM
    assert event_marker_position(0.035, detection=False)[2] < -BLOCK_HALF_CM
