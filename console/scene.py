"""3D scene: tissue block and coaxial needle. Scene units are centimetres; the needle runs along +x.

The tissue surface sits at x = 0 and the tip at x = tip depth. Membranes are not drawn:
the operator is blinded to where they are.
"""

from __future__ import annotations

import math

import viser

CM_PER_M = 100.0
NEEDLE_LENGTH_CM = 14.0
_ALONG_X = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # rotate the cylinder's z onto +x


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
        self.set_tip_depth(-2.0 / CM_PER_M)

    def configure(self, tissue_thickness_m: float, tip_to_shaft_m: float) -> None:
        t_cm = tissue_thickness_m * CM_PER_M
        self.tissue.dimensions = (t_cm, 6.0, 6.0)
        self.tissue.position = (t_cm / 2.0, 0.0, 0.0)
        self._tip_to_shaft_cm = tip_to_shaft_m * CM_PER_M
        self.inner.height = self._tip_to_shaft_cm

    def set_tip_depth(self, tip_depth_m: float) -> None:
        x_tip = tip_depth_m * CM_PER_M
        x_shaft_end = x_tip - self._tip_to_shaft_cm
        with self.server.atomic():
            self.tip.position = (x_tip, 0.0, 0.0)
            self.inner.position = (x_tip - self._tip_to_shaft_cm / 2.0, 0.0, 0.0)
            self.needle.position = (x_shaft_end - NEEDLE_LENGTH_CM / 2.0, 0.0, 0.0)
