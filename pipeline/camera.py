"""Calibrated cameras in OpenCV's conventions (docs/rig-and-metadata.md).

A world point X (base frame, mm) maps to camera coordinates x = R·X + t, then through the
distortion ``dist = [k1, k2, p1, p2, k3]`` and the intrinsics K to pixels: exactly
``cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, dist)``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.checks import as_array
from pipeline.lazy import lazy
from pipeline.tolerances import TOL

cv2 = lazy("cv2")


class CalibrationError(ValueError):
    """A camera that cannot be; the message names the camera and the field."""


#: a frame's width or height: 16 bits, as JPEG and the video containers store them
MAX_IMAGE_SIDE_PX = 65_535


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera.

    Parameters
    ----------
    K : (3, 3) float
        Intrinsics, pixels: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
    dist : (5,) float
        Distortion [k1, k2, p1, p2, k3].
    R : (3, 3) float
        Rotation world → camera, orthonormal with det +1.
    t : (3,) float, mm
        Translation world → camera.
    image_size : (2,) int
        Width and height, pixels.
    offset_s : float
        When this camera's first frame happened on the reference (side) camera's clock.
    name : str
        ``side`` or ``iso``, for messages.
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_size: tuple[int, int]
    offset_s: float = 0.0
    name: str = "camera"

    def __post_init__(self) -> None:
        where = f"cameras.{self.name}"
        K = as_array(self.K, (3, 3), f"{where}.K", error=CalibrationError)
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise CalibrationError(f"{where}.K must have positive focal lengths fx, fy")
        if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise CalibrationError(f"{where}.K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        dist = as_array(self.dist, (5,), f"{where}.dist", error=CalibrationError)
        R = as_array(self.R, (3, 3), f"{where}.R", error=CalibrationError)
        if np.abs(R.T @ R - np.eye(3)).max() > TOL.rotation_atol:
            raise CalibrationError(f"{where}.R must be orthonormal (RᵀR = I)")
        if abs(np.linalg.det(R) - 1) > TOL.rotation_atol:
            raise CalibrationError(f"{where}.R must be a rotation (det +1), not a reflection")
        t = as_array(self.t, (3,), f"{where}.t", error=CalibrationError)
        size = np.asarray(self.image_size)
        if size.shape != (2,) or not np.all(np.isfinite(size.astype(float))):
            raise CalibrationError(f"{where}.image_size must be [width, height]")
        if np.any(size <= 0) or np.any(size != np.round(size)):
            raise CalibrationError(f"{where}.image_size must be two positive whole numbers")
        if np.any(size > MAX_IMAGE_SIDE_PX):
            raise CalibrationError(
                f"{where}.image_size must be at most {MAX_IMAGE_SIDE_PX} px a side (16 bits, as "
                f"JPEG and the video containers store them), got {size.tolist()}"
            )
        if not np.isfinite(self.offset_s):
            raise CalibrationError(f"{where}.offset_s must be finite")
        for name, value in (("K", K), ("dist", dist), ("R", R), ("t", t)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "image_size", (int(size[0]), int(size[1])))
        object.__setattr__(self, "offset_s", float(self.offset_s))

    @property
    def rvec(self) -> np.ndarray:
        """The rotation as a Rodrigues vector (3,)."""
        return cv2.Rodrigues(self.R)[0].ravel()

    @property
    def centre_mm(self) -> np.ndarray:
        """The camera's optical centre in the world, mm: −Rᵀt."""
        return -self.R.T @ self.t

    def to_camera(self, points_mm: np.ndarray) -> np.ndarray:
        """World points (N, 3) to camera coordinates (N, 3), mm."""
        return np.asarray(points_mm, dtype=np.float64) @ self.R.T + self.t

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of world points (N, 3), distortion included.

        Points behind the camera (z ≤ 0 in camera coordinates) come out NaN: they are not
        seen, and OpenCV would mirror them into the image.
        """
        points = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros((0, 2))
        pixels, _ = cv2.projectPoints(points, self.rvec, self.t, self.K, self.dist)
        pixels = pixels.reshape(-1, 2)
        pixels[self.to_camera(points)[:, 2] <= 0] = np.nan
        return pixels

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Normalised image coordinates (N, 2) (x/z, y/z in camera coordinates) of pixels.

        Iterated until the step is below ``TOL.undistort_eps`` (OpenCV's default of 5 fixed
        iterations leaves a visible error towards the corners of a distorted image); NaN
        rows, lost frames, stay NaN.
        """
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        out = np.full(px.shape, np.nan)
        seen = np.all(np.isfinite(px), axis=1)
        if seen.any():
            criteria = (
                cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                TOL.undistort_iterations,
                TOL.undistort_eps,
            )
            out[seen] = cv2.undistortPoints(
                px[seen].reshape(-1, 1, 2), self.K, self.dist, criteria=criteria
            ).reshape(-1, 2)
        return out

    def projection_matrix(self) -> np.ndarray:
        """P = [R | t] (3, 4) for normalised coordinates (K and distortion removed)."""
        return np.hstack([self.R, self.t[:, None]])

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], name: str) -> Camera:
        """From the metadata's camera object; unknown or missing fields are refused by name."""
        if not isinstance(data, Mapping):
            raise CalibrationError(f"cameras.{name} must be an object")
        known = {"K", "dist", "R", "t", "image_size", "offset_s"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise CalibrationError(f"cameras.{name}: unknown field(s) {', '.join(unknown)}")
        missing = sorted({"K", "dist", "R", "t", "image_size"} - set(data))
        if missing:
            raise CalibrationError(f"cameras.{name}: missing field(s) {', '.join(missing)}")
        offset = data.get("offset_s", 0.0)
        if offset is None:
            offset = 0.0
        if isinstance(offset, bool) or not isinstance(offset, int | float):
            raise CalibrationError(f"cameras.{name}.offset_s must be a number")
        return cls(
            K=data["K"],
            dist=data["dist"],
            R=data["R"],
            t=data["t"],
            image_size=data["image_size"],
            offset_s=offset,
            name=name,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "image_size": list(self.image_size),
            "offset_s": self.offset_s,
        }


#: the two cameras of a run, in the order every per-camera result is given
CAMERA_NAMES = ("side", "iso")


@dataclass(frozen=True, eq=False)
class CameraPair(Mapping[str, Camera]):
    """The run's two cameras, side and iso, parsed once from the metadata's ``cameras``.

    A mapping ``{"side": Camera, "iso": Camera}`` (what the functions taking
    ``Mapping[str, Camera]`` read) that also projects and triangulates, as aniposelib's
    ``CameraGroup`` does for its cameras. Not called a rig: ``pipeline.rig`` is where the
    base frame is placed, and ``pipeline.render.Rig`` the synthetic rig's geometry.
    """

    side: Camera
    iso: Camera

    def __getitem__(self, name: str) -> Camera:
        if name not in CAMERA_NAMES:
            raise KeyError(name)
        return getattr(self, name)

    def __iter__(self) -> Iterator[str]:
        return iter(CAMERA_NAMES)

    def __len__(self) -> int:
        return len(CAMERA_NAMES)

    @classmethod
    def of(cls, cameras: Mapping[str, Camera]) -> CameraPair:
        """The pair of a ``{"side": Camera, "iso": Camera}`` mapping (itself if it is one)."""
        if isinstance(cameras, CameraPair):
            return cameras
        return cls(cameras["side"], cameras["iso"])

    @classmethod
    def from_dict(cls, cameras: Mapping[str, Any]) -> CameraPair:
        """The two cameras of the ``cameras`` object (docs/rig-and-metadata.md).

        Parameters
        ----------
        cameras : mapping
            ``{"side": {...}, "iso": {...}}``, each with ``K`` (3, 3), ``dist`` (5,), ``R`` (3, 3),
            ``t`` (3,) mm and ``image_size`` [w, h] px; ``offset_s`` (s) on the iso camera only,
            since the side camera's clock is the reference.

        Returns
        -------
        CameraPair

        Raises
        ------
        CalibrationError
            Naming the field (``cameras.iso.R`` …): missing or unknown cameras or fields, numbers
            that are not finite, focal lengths that are not positive, R not orthonormal with
            det +1, sizes that are not positive whole numbers, a side camera with an offset.

        Examples
        --------
        >>> camera = {"K": [[900, 0, 320], [0, 900, 240], [0, 0, 1]], "dist": [0, 0, 0, 0, 0],
        ...           "R": [[1, 0, 0], [0, 0, -1], [0, 1, 0]], "t": [0, 0, 150],
        ...           "image_size": [640, 480]}
        >>> CameraPair.from_dict({"side": camera, "iso": camera | {"offset_s": 0.2}}).iso.offset_s
        0.2
        >>> CameraPair.from_dict({"side": camera})
        Traceback (most recent call last):
        ...
        pipeline.camera.CalibrationError: cameras.iso is missing
        """
        if not isinstance(cameras, Mapping):
            raise CalibrationError("cameras must be an object with side and iso")
        unknown = sorted(set(cameras) - set(CAMERA_NAMES))
        if unknown:
            raise CalibrationError(
                f"cameras: unknown camera(s) {', '.join(map(str, unknown))}; expected side and iso"
            )
        for name in CAMERA_NAMES:
            if name not in cameras:
                raise CalibrationError(f"cameras.{name} is missing")
        result = {name: Camera.from_dict(cameras[name], name) for name in CAMERA_NAMES}
        if result["side"].offset_s != 0.0:
            raise CalibrationError(
                f"cameras.side.offset_s must be 0, got {result['side'].offset_s:g}: the side "
                "camera's clock is the reference; give the iso camera's offset instead"
            )
        return cls(result["side"], result["iso"])

    def to_dict(self) -> dict[str, Any]:
        """The metadata's ``cameras`` object; :meth:`from_dict` reads it back."""
        return {name: camera.to_dict() for name, camera in self.items()}

    def project(self, points_mm: np.ndarray) -> dict[str, np.ndarray]:
        """``(N, 3)`` mm base-frame points in each view, ``{name: (N, 2) px}``; NaN where a
        point is behind the camera."""
        return {name: camera.project(points_mm) for name, camera in self.items()}

    def triangulate(self, side_px: Any, iso_px: Any) -> Any:
        """:func:`pipeline.triangulate.triangulate` of ``(N, 2)`` px in each view."""
        # triangulate.py imports this module for Camera
        from pipeline.triangulate import triangulate

        return triangulate(self.side, self.iso, side_px, iso_px)


def look_at(
    eye_mm: np.ndarray,
    target_mm: np.ndarray,
    up: np.ndarray,
    *,
    focal_px: float,
    image_size: tuple[int, int],
    name: str = "camera",
    offset_s: float = 0.0,
) -> Camera:
    """A distortion-free camera at ``eye_mm`` looking at ``target_mm``, ``up`` up in the image.

    >>> cam = look_at([0, -150, 0], [0, 0, 0], [0, 0, 1], focal_px=900, image_size=(640, 480))
    >>> cam.project(np.zeros((1, 3))).round(6)
    array([[320., 240.]])
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye_mm, target_mm, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # camera x right, y down, z forward (OpenCV)
    w, h = image_size
    K = np.array([[focal_px, 0, w / 2], [0, focal_px, h / 2], [0, 0, 1]])
    return Camera(
        K=K, dist=np.zeros(5), R=R, t=-R @ eye, image_size=(w, h), name=name, offset_s=offset_s
    )


def check_distances(cameras: Mapping[str, Camera]) -> None:
    """Refuse cameras whose distance from the actuator says their ``t`` is not in millimetres,
    and two cameras in one place (the same camera given twice).

    The actuator is at the base frame's origin; a camera's optical centre is −Rᵀt, so its
    distance is |t|, mm. A bench camera is some centimetres to metres away: nearer than
    ``TOL.camera_min_distance_mm`` or farther than ``TOL.camera_max_distance_mm`` is a
    calibration in other units (anipose writes whatever the board's square size was given in,
    often metres). Call it on cameras in the base frame, after any ``base_frame`` is applied.

    Raises
    ------
    CalibrationError
        Naming the camera, its distance and the units asked for.

    Examples
    --------
    >>> metres = look_at([0, -0.15, 0], [0, 0, 0], [0, 0, 1], focal_px=900, image_size=(640, 480))
    >>> check_distances({"side": metres})  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    pipeline.camera.CalibrationError: cameras.side: 0.15 mm from the actuator ... millimetres ...
    """
    low, high = TOL.camera_min_distance_mm, TOL.camera_max_distance_mm
    for name, camera in cameras.items():
        distance = float(np.linalg.norm(camera.centre_mm))
        if not low <= distance <= high:
            raise CalibrationError(
                f"cameras.{name}: {distance:.3g} mm from the actuator (the base frame's "
                f"origin), outside {low:g} mm – {high / 1000:g} m: give t in millimetres "
                "(a calibration in metres needs t × 1000)"
            )
    centres = [(name, camera.centre_mm) for name, camera in cameras.items()]
    for i, (first, a) in enumerate(centres):
        for second, b in centres[i + 1 :]:
            apart = float(np.linalg.norm(a - b))
            if not apart >= low:
                raise CalibrationError(
                    f"cameras.{first} and cameras.{second} are the same camera: their centres "
                    f"are {apart:.3g} mm apart, two cameras stand at least {low:g} mm apart"
                )
