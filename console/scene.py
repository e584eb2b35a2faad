"""3D scene: tissue block and coaxial needle. Scene units are centimetres; the needle runs along +x.

The tissue surface sits at x = 0 and the tip at x = tip depth. Membranes are not drawn:
the operator is blinded to where they are. Every phase change and detector event the stream
delivers is marked at the depth where it happened: detections just above the block (labelled),
phase changes just below it; the newest MAX_EVENT_MARKERS are kept.
"""

from __future__ import annotations

import math

import viser

CM_PER_M = 100.0
NEEDLE_LENGTH_CM = 14.0
_ALONG_X = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # rotate the cylinder's z onto +x
MAX_EVENT_MARKERS = 40
BLOCK_HALF_CM = 3.0
EVENT_COLORS = {"contact": (40, 160, 60), "membrane-contact": (245, 165, 0), "puncture": (220, 30, 30),
                "exit": (130, 60, 200)}
PHASE_MARKER_COLOR = (90, 90, 90)


def event_marker_position(tip_depth_m: float, detection: bool) -> tuple[float, float, float]:
    """Scene position (cm) of an event marker: at the event's depth along x, above (detections) or below the block."""
    z = BLOCK_HALF_CM + 0.3 if detection else -(BLOCK_HALF_CM + 0.3)
    return (tip_depth_m * CM_PER_M, 0.0, z)


class NeedleScene:
    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        scene = server.scene
        scene.set_up_direction("+z")
        server.initial_camera.position = (3.0, -22.0, 9.0)
        server.initial_camera.look_at = (2.0, 0.0, 0.0)
        self.tissue = scene.add_box("/tissue", color=(230, 170, 170), dimensions=(8.0, 6.0, 6.0),
                                    position=(4.0, 0.0, 0.0), opacity=0.45)
        self.needle = scene.add_cylinder("/needle/shaft", radius=0.1, height=NEEDLE_LENGTH_CM,
                                         color=(180, 180, 190), wxyz=_ALONG_X)
        self.inner = scene.add_cylinder("/needle/inner", radius=0.085, height=0.5, color=(90, 90, 100),
                                        wxyz=_ALONG_X)
        self.tip = scene.add_icosphere("/needle/tip", radius=0.12, color=(40, 120, 255))
        self._tip_to_shaft_cm = 0.5
        self._markers: list[tuple] = []  # (handles...) per event, oldest first
        self.set_tip_depth(-2.0 / CM_PER_M)

    def add_event_marker(self, seq: int, label: str, tip_depth_m: float, detection: bool) -> None:
        """Mark event `seq` (label: phase or detection name) at `tip_depth_m` (m)."""
        pos = event_marker_position(tip_depth_m, detection)
        scene = self.server.scene
        color = EVENT_COLORS.get(label, PHASE_MARKER_COLOR) if detection else PHASE_MARKER_COLOR
        with self.server.atomic():
            handles = [scene.add_icosphere(f"/events/{seq}/dot", radius=0.09 if detection else 0.06, color=color,
                                           position=pos)]
            text = f"{label} {tip_depth_m * 1e3:.1f} mm" if detection else label
            handles.append(scene.add_label(f"/events/{seq}/label", text,
                                           position=(pos[0], pos[1], pos[2] + (0.35 if detection else -0.35))))
            self._markers.append(tuple(handles))
            while len(self._markers) > MAX_EVENT_MARKERS:
                for h in self._markers.pop(0):
                    h.remove()

    def clear_event_markers(self) -> None:
        """Remove every event marker (a blinded trial starts: their depths would reveal the membrane's)."""
        with self.server.atomic():
            for handles in self._markers:
                for h in handles:
                    h.remove()
            self._markers.clear()

    def configure(self, tissue_thickness_m: float, tip_to_shaft_m: float) -> None:
        t_cm = tissue_thickness_m * CM_PER_M
        self.tissue.dimensions = (t_cm, 6.0, 6.0)
        self.tissue.position = (t_cm / 2.0, 0.0, 0.0)
        self._tip_to_shaft_cm = tip_to_shaft_m * CM_PER_M
        self.inner.height = self._tip_to_shaft_cm

    def set_needle_visible(self, visible: bool) -> None:
        """Hide the needle during blinded trials (its depth would reveal the membrane's)."""
        if self.tip.visible == visible:
            return
        with self.server.atomic():
            for node in (self.needle, self.inner, self.tip):
                node.visible = visible

    def set_tip_depth(self, tip_depth_m: float) -> None:
        x_tip = tip_depth_m * CM_PER_M
        x_shaft_end = x_tip - self._tip_to_shaft_cm
        with self.server.atomic():
            self.tip.position = (x_tip, 0.0, 0.0)
            self.inner.position = (x_tip - self._tip_to_shaft_cm / 2.0, 0.0, 0.0)
            self.needle.position = (x_shaft_end - NEEDLE_LENGTH_CM / 2.0, 0.0, 0.0)
