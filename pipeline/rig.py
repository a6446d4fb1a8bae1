"""Where the actuator stands in the cameras' views (docs/rig-and-metadata.md, placing the rig).

The actuator's geometry says where its tip rests in the base frame; through the cameras it
says where the tip should appear in each view before the voltage step. Tracking starts its
search there, and the track's first frames are checked against it, so a rig placed wrongly
(cameras in another world frame, a base frame off by centimetres) is caught before it
reaches the science.

Cameras from anipose, a checkerboard or a lab's own calibration live in *their* world. A
:class:`BaseFrame` says where the actuator's base frame (docs/rig-and-metadata.md) stands in it,
given as it
is (``base_frame``) or found by :func:`base_frame_from_points` from the clamp centre and the
rest tip clicked in both views (``base_points_px``); :meth:`BaseFrame.place` moves the
cameras into the base frame, where every stage works.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from pipeline.actuator import Actuator
from pipeline.calibration import rebase_cameras
from pipeline.camera import CalibrationError, Camera
from pipeline.checks import as_array
from pipeline.kinematics import backbone
from pipeline.model import rest_helix
from pipeline.tolerances import TOL
from pipeline.triangulate import Gate, triangulate

VIEWS = ("side", "iso")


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


#: where markerless tracking reads the strip's colour: backbone points this many strip widths
#: behind the tip, on the strip's end whatever the actuator's size
BODY_WIDTHS = (0.3, 0.6, 0.9, 1.2)


def rest_body_px(actuator: Actuator, cameras: Mapping[str, Camera]) -> dict[str, np.ndarray]:
    """Where each camera sees the strip's body just behind the tip at rest: the backbone
    ``BODY_WIDTHS`` strip widths back along it, ``{name: (N, 2) px}`` (NaN when behind it).

    >>> from pipeline.camera import look_at
    >>> top = look_at([0, 0, 150], [0, 0, 0], [0, 1, 0], focal_px=900, image_size=(640, 480))
    >>> px = rest_body_px(Actuator(outer_diameter_mm=17.0, width_mm=1.0), {"top": top})["top"]
    >>> px.shape, bool(np.all(np.hypot(*(px - px[0]).T)[1:] > 0))
    ((4, 2), True)
    """
    s = 1.0 - np.asarray(BODY_WIDTHS) * actuator.width_mm / actuator.rest_length_mm
    points = backbone(rest_helix(actuator), s)[0]
    return {name: camera.project(points) for name, camera in cameras.items()}


@dataclass(frozen=True, eq=False)
class BaseFrame:
    """The pose of the base frame (docs/rig-and-metadata.md) in the cameras' world: X_world =
    R·X_base + t_mm.

    Parameters
    ----------
    R : (3, 3) float
        The base frame's axes (columns x, y, z) in the cameras' world; a rotation.
    t_mm : (3,) float, mm
        The base frame's origin, the clamp centre, in the cameras' world.

    Examples
    --------
    >>> from pipeline.camera import look_at
    >>> side = look_at([0, -150, 0], [0, 0, 0], [0, 0, 1], focal_px=900, image_size=(640, 480))
    >>> frame = BaseFrame(R=np.eye(3), t_mm=[0.0, 0.0, 10.0])  # the clamp 10 mm up
    >>> frame.place({"side": side})["side"].project(np.zeros((1, 3))).round(6)
    array([[320., 180.]])
    """

    R: np.ndarray
    t_mm: np.ndarray

    def __post_init__(self) -> None:
        R = np.array(as_array(self.R, (3, 3), "R"))
        t = np.array(as_array(self.t_mm, (3,), "t_mm"))
        if np.abs(R.T @ R - np.eye(3)).max() > TOL.rotation_atol or np.linalg.det(R) < 0:
            raise ValueError("R must be a rotation: orthonormal (RᵀR = I) with det +1")
        for name, value in (("R", R), ("t_mm", t)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def place(self, cameras: Mapping[str, Camera]) -> dict[str, Camera]:
        """The cameras moved from their world into the base frame (the same pixels)."""
        # R is a rotation to TOL.rotation_atol, and so is each camera's; their product could
        # drift past it, so the cameras are turned by the rotation nearest R
        u, _, vt = np.linalg.svd(self.R)
        return rebase_cameras(cameras, u @ vt, self.t_mm)

    def to_dict(self) -> dict[str, Any]:
        """The ``base_frame`` object (docs/rig-and-metadata.md): ``{"R": 3×3, "t_mm": [x, y,
        z]}``."""
        return {"R": self.R.tolist(), "t_mm": self.t_mm.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BaseFrame:
        return cls(R=data["R"], t_mm=data["t_mm"])


def check_common_view(side: Camera, iso: Camera) -> None:
    """Refuse two cameras that see nothing in common, in whatever world they are given.

    Where the actuator stands is not known yet (no base frame), but a stereo pair sees it in
    front of both cameras and inside both images. The side camera's view is sampled (a grid of
    its pixels, each at depths from ``TOL.common_view_depths_mm``); one sample that the iso
    camera sees in front of it and inside its image is enough.

    Raises
    ------
    CalibrationError
        When no sample is seen by the iso camera.

    Examples
    --------
    >>> from pipeline.camera import look_at
    >>> side = look_at([0, -150, 0], [0, 0, 0], [0, 0, 1], focal_px=900, image_size=(640, 480))
    >>> iso = look_at([100, -100, 50], [0, 0, 0], [0, 0, 1], focal_px=900, image_size=(640, 480))
    >>> check_common_view(side, iso)
    >>> away = look_at([0, -150, 0], [0, -300, 0], [0, 0, 1], focal_px=900, image_size=(640, 480))
    >>> check_common_view(side, away)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    pipeline.camera.CalibrationError: cameras.iso: what cameras.side sees is behind it or ...
    """
    w, h = side.image_size
    n = TOL.common_view_grid
    u, v = np.meshgrid(np.linspace(0, w, n), np.linspace(0, h, n))
    xy = side.undistort(np.column_stack([u.ravel(), v.ravel()]))
    rays = np.column_stack([xy, np.ones(len(xy))])
    low, high, count = TOL.common_view_depths_mm
    depths = np.geomspace(low, high, count)
    # camera coordinates at each depth, then the world: X = Rᵀ(x − t)
    seen = (depths[:, None, None] * rays[None]).reshape(-1, 3)
    points = (seen - side.t) @ side.R
    px = iso.project(points)
    iw, ih = iso.image_size
    inside = (px[:, 0] >= 0) & (px[:, 0] <= iw) & (px[:, 1] >= 0) & (px[:, 1] <= ih)
    if not inside.any():
        raise CalibrationError(
            "cameras.iso: what cameras.side sees is behind it or outside its image, from "
            f"{low:g} mm to {high:g} mm away: the two cameras see nothing in common"
        )


def _clicks(
    cameras: Mapping[str, Camera], points: Mapping[str, Mapping[str, Any]], names, where: str
) -> dict[str, np.ndarray]:
    """Each view's clicked pixels ``(len(names), 2)``, each checked to lie in its image."""
    out = {}
    for view in VIEWS:
        w, h = cameras[view].image_size
        rows = []
        for name in names:
            field = f"{where}.{view}.{name}"
            value = points.get(view, {}).get(name)
            if value is None:
                raise ValueError(f"{field} is missing")
            px = np.asarray(value, dtype=np.float64)
            if px.shape != (2,) or not np.all(np.isfinite(px)):
                raise ValueError(f"{field} must be two finite numbers [u, v] px")
            if not (0 <= px[0] <= w and 0 <= px[1] <= h):
                raise ValueError(
                    f"{field}: [{px[0]:g}, {px[1]:g}] px is outside the {view} image ({w} × {h} px)"
                )
            rows.append(px)
        out[view] = np.array(rows)
    return out


def base_frame_from_points(
    cameras: Mapping[str, Camera],
    points: Mapping[str, Mapping[str, Any]],
    rest_tip: Any,
    up: Literal["side", "plane"] = "side",
    where: str = "base_points_px",
) -> BaseFrame:
    """The base frame from the clamp centre and the rest tip clicked in both views.

    The clicked points are triangulated with the cameras in their world
    (:func:`pipeline.triangulate.triangulate`). The origin is the clamp centre C. z is the side
    camera's image-up (−R[1] of the side camera: the direction that moves a point up in its
    image) made orthogonal to the clamp–tip direction, or with ``up="plane"`` the normal of the
    plane through C, the tip T and the clicked plane point P, turned to agree with that
    image-up. x is then where the tip rests in the base frame: towards T when the actuator's
    coils are whole (its tip rests on +x, docs/rig-and-metadata.md), turned about z by the rest
    tip's azimuth
    otherwise. y = z × x.

    Parameters
    ----------
    cameras : mapping of str to Camera
        ``side`` and ``iso`` in their world frame, mm.
    points : mapping
        ``{"side": {"clamp": [u, v], "tip": [u, v], "plane": [u, v]}, "iso": {...}}``, px;
        ``plane`` only with ``up="plane"``.
    rest_tip : (3,) float, mm
        The tip at rest in the base frame (:func:`rest_tip_mm`): its distance from the clamp
        centre checks the clicks, its azimuth turns x.
    up : {"side", "plane"}
    where : str
        The points' name in messages (``base_points_px.iso.tip: …``).

    Returns
    -------
    BaseFrame
        X_world = R·X_base + t_mm.

    Raises
    ------
    ValueError
        Naming the point: a click outside its image; rays that meet behind a camera, not at
        all, or miss each other by more than ``TOL.base_points_max_reprojection_px``; clamp
        and tip at one point; their distance more than ``TOL.base_points_max_radius_error``
        off the actuator's rest (both distances given); a tip direction (or plane) within
        ``TOL.base_points_min_up_angle_rad`` of parallel to (or of containing) the side
        camera's image-up; a plane point on the clamp–tip line.
    """
    if up not in ("side", "plane"):
        raise ValueError(f"{where}.up must be 'side' or 'plane', got {up!r}")
    rest = np.asarray(rest_tip, dtype=np.float64)
    if rest.shape != (3,) or not np.all(np.isfinite(rest)):
        raise ValueError(f"rest_tip must be three finite numbers, mm; got {rest}")
    rest_distance = float(np.hypot(rest[0], rest[1]))
    names = ("clamp", "tip", "plane") if up == "plane" else ("clamp", "tip")
    found = _triangulate_clicks(cameras, _clicks(cameras, points, names, where), names, where)
    clamp, tip = found[0], found[1]
    span = tip - clamp
    distance = _check_span(span, rest_distance, where)
    toward = span / distance
    image_up = -cameras["side"].R[1]
    if up == "side":
        z = _up_from_side(toward, image_up, where)
    else:
        z = _up_from_plane(span, found[2] - clamp, distance, image_up, where)
    z = z / np.linalg.norm(z)
    across = np.cross(z, toward)
    # the tip rests at azimuth φ in the base frame: toward = cos φ·x + sin φ·y
    phi = math.atan2(rest[1], rest[0])
    x = math.cos(phi) * toward - math.sin(phi) * across
    y = np.cross(z, x)
    return BaseFrame(R=np.column_stack([x, y, z]), t_mm=clamp)


def _triangulate_clicks(
    cameras: Mapping[str, Camera], clicks: Mapping[str, np.ndarray], names, where: str
) -> np.ndarray:
    """The clicked points ``(len(names), 3)`` mm in the cameras' world; ValueError naming a
    point whose rays meet behind a camera or miss each other."""
    found = triangulate(cameras["side"], cameras["iso"], clicks["side"], clicks["iso"])
    for i, name in enumerate(names):
        both = f"{where}.side.{name} and {where}.iso.{name}"
        if found.behind_camera[i]:
            raise ValueError(
                f"{both}: the two cameras' rays through them meet behind a camera or not at "
                "all; are they clicks of one point, each in its own view?"
            )
        error = found.reprojection_error_px[i]
        if error.max() > TOL.base_points_max_reprojection_px:
            raise ValueError(
                f"{both} are not clicks of one point: the point nearest both rays is "
                f"{error[0]:.3g} px (side) and {error[1]:.3g} px (iso) from them, more than "
                f"{TOL.base_points_max_reprojection_px:g} px"
            )
    return found.tip_mm


def _check_span(span: np.ndarray, rest_distance: float, where: str) -> float:
    """The clamp–tip distance, mm, when it is the actuator's rest distance, within
    ``TOL.base_points_max_radius_error``, and not zero."""
    distance = float(np.linalg.norm(span))
    pair = f"{where}: the clamp and the tip"
    if distance <= TOL.base_points_min_span * rest_distance:
        raise ValueError(
            f"{pair} triangulate to one point ({distance:.3g} mm apart; the actuator's tip "
            f"rests {rest_distance:.3g} mm from the clamp centre): click each of them"
        )
    if abs(distance - rest_distance) > TOL.base_points_max_radius_error * rest_distance:
        raise ValueError(
            f"{pair} are {distance:.4g} mm apart, but the actuator's geometry rests its tip "
            f"{rest_distance:.4g} mm from the clamp centre (more than "
            f"{100 * TOL.base_points_max_radius_error:g} % off): other points clicked, or "
            "cameras calibrated in another unit than mm?"
        )
    return distance


def _up_from_side(toward: np.ndarray, image_up: np.ndarray, where: str) -> np.ndarray:
    """z (not normalised): the side camera's image-up made orthogonal to the clamp–tip
    direction ``toward``."""
    along = float(toward @ image_up)
    if math.sqrt(max(0.0, 1.0 - along**2)) < math.sin(TOL.base_points_min_up_angle_rad):
        angle = math.degrees(math.acos(min(1.0, abs(along))))
        raise ValueError(
            f"{where}: the clamp and the tip lie along the side camera's image-up ({angle:.3g}° "
            f"from it, less than {math.degrees(TOL.base_points_min_up_angle_rad):g}°): the "
            "spiral's plane cannot be told from it; click a plane point and give up = plane"
        )
    return image_up - along * toward


def _up_from_plane(
    span: np.ndarray, to_plane: np.ndarray, distance: float, image_up: np.ndarray, where: str
) -> np.ndarray:
    """z (not normalised): the normal of the plane of the clamp, the tip (``span`` from the
    clamp) and the plane point (``to_plane`` from it), turned to agree with the image-up."""
    normal = np.cross(span, to_plane)
    offset = float(np.linalg.norm(normal)) / distance
    if offset < TOL.base_points_min_plane_offset * distance:
        raise ValueError(
            f"{where}.side.plane and {where}.iso.plane: the plane point is {offset:.3g} mm "
            f"from the line through the clamp and the tip, less than "
            f"{100 * TOL.base_points_min_plane_offset:g} % of their distance: click a "
            "point of the spiral away from that line"
        )
    along = float(normal @ image_up) / float(np.linalg.norm(normal))
    if abs(along) < math.sin(TOL.base_points_min_up_angle_rad):
        raise ValueError(
            f"{where}.side.plane and {where}.iso.plane: the plane of the clamp, the tip "
            f"and the plane point contains the side camera's image-up (its normal is "
            f"within {math.degrees(TOL.base_points_min_up_angle_rad):g}° of perpendicular to "
            "it), so which side is up cannot be told"
        )
    return normal if along > 0 else -normal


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
    max_fraction: float = TOL.quality_rest_max_fraction_of_diameter,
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
    max_fraction : float
        How far the tip may be, as a share of the outer diameter in that view.

    Returns
    -------
    list of Gate
        One per camera, ``rest_tip_<name>_px``: the distance, px, from where the rig puts the
        tip at rest (:func:`rest_tip_px`) to where it was tracked, against
        ``max_fraction`` of the outer diameter in that view.
    """
    expected = rest_tip_px(actuator, cameras)
    scale = rest_scale_px_per_mm(actuator, cameras)
    gates = []
    for name in cameras:
        threshold = max_fraction * actuator.outer_diameter_mm * scale[name]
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
