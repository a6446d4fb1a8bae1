"""Where the actuator stands in the cameras' views (docs/rig-and-metadata.md, placing the rig).

The actuator's geometry says where its tip rests in the base frame; through the cameras it
says where the tip should appear in each view before the voltage step. Tracking starts its
search there, and the track's first frames are checked against it, so a rig placed wrongly
(cameras in another world frame, a base frame off by centimetres) is caught before it
reaches the science.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from pipeline.actuator import Actuator
from pipeline.camera import Camera
from pipeline.kinematics import Helix, backbone


def rest_helix(actuator: Actuator) -> Helix:
    """The actuator's backbone at rest: flat (v = 0), unrotated, as cut."""
    return Helix(
        inner_radius_mm=actuator.inner_radius_mm,
        outer_radius_mm=actuator.outer_radius_mm,
        coils=actuator.coils,
        q=actuator.q,
    )


def rest_tip_mm(actuator: Actuator) -> np.ndarray:
    """The tip (backbone end, s = 1) at rest in the base frame, (3,) mm.

    >>> rest_tip_mm(Actuator(outer_diameter_mm=17.0, width_mm=1.0)).round(9).tolist()
    [8.0, 0.0, 0.0]
    """
    return backbone(rest_helix(actuator), np.array([1.0]))[0, 0]


def rest_tip_px(actuator: Actuator, cameras: Mapping[str, Camera]) -> dict[str, np.ndarray]:
    """Where each camera sees the tip at rest, ``{name: (2,) px}`` (NaN when behind it)."""
    tip = rest_tip_mm(actuator)[None, :]
    return {name: camera.project(tip)[0] for name, camera in cameras.items()}
