"""Where the actuator stands in the cameras' views (SPEC §5, placing the rig).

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
from pipeline.tolerances import TOL
from pipeline.triangulate import Gate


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


def rest_scale_px_per_mm(actuator: Actuator, cameras: Mapping[str, Camera]) -> dict[str, float]:
    """How many pixels a millimetre at the tip's rest spans in each view, ``{name: px/mm}``.

    The focal length over the rest tip's depth: the image scale the quality gates measure
    against, so that they say the same of a run filmed at 640×480 and at 1920×1080. NaN for
    a camera the rest tip is behind.

    >>> from pipeline.camera import look_at
    >>> cam = look_at([8, -40, 0], [8, 0, 0], [0, 0, 1], focal_px=800, image_size=(640, 480))
    >>> scale = rest_scale_px_per_mm(Actuator(outer_diameter_mm=17.0, width_mm=1.0), {"side": cam})
    >>> round(scale["side"], 9)
    20.0
    """
    tip = rest_tip_mm(actuator)[None, :]
    out = {}
    for name, camera in cameras.items():
        depth = float(camera.to_camera(tip)[0, 2])
        focal = float(np.sqrt(camera.K[0, 0] * camera.K[1, 1]))
        out[name] = focal / depth if depth > 0 else float("nan")
    return out


def _px(p: np.ndarray) -> str:
    return f"({p[0]:.0f}, {p[1]:.0f})"


def rest_gates(
    actuator: Actuator,
    cameras: Mapping[str, Camera],
    first_px: Mapping[str, np.ndarray | None],
) -> list[Gate]:
    """The rig's sanity check: is the tip where the rig puts it at rest, in each view?

    Parameters
    ----------
    actuator : Actuator
    cameras : mapping
        ``{name: Camera}`` as given (in the base frame).
    first_px : mapping
        ``{name: (2,) px or None}``: the tip in the first frame of each view's track in
        which it was found (None: never found).

    Returns
    -------
    list of Gate
        One per camera, ``rest_tip_<name>_px``: the distance, px, from where the rig puts the
        tip at rest (:func:`rest_tip_px`) to where it was tracked, against
        ``TOL.quality_rest_max_fraction_of_diameter`` of the outer diameter in that view.
    """
    expected = rest_tip_px(actuator, cameras)
    scale = rest_scale_px_per_mm(actuator, cameras)
    gates = []
    for name in cameras:
        threshold = (
            TOL.quality_rest_max_fraction_of_diameter * actuator.outer_diameter_mm * scale[name]
        )
        where = expected[name]
        found = first_px.get(name)
        if not np.all(np.isfinite(where)):
            value, reason = (
                float("nan"),
                f"{name}: the tip at rest is behind the camera as the rig places it; "
                "is the rig placed right?",
            )
        elif found is None:
            value, reason = float("nan"), ""  # the lost-frames gate speaks for it
        else:
            found = np.asarray(found, dtype=np.float64)
            value = float(np.linalg.norm(found - where))
            reason = (
                f"{name}: the tip at rest is expected at {_px(where)} px from the rig, "
                f"tracked at {_px(found)} px; is the rig placed right?"
                if not value <= threshold
                else ""
            )
        gates.append(Gate(f"rest_tip_{name}_px", value, float(threshold), reason))
    return gates
