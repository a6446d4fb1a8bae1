"""The two cameras' calibration (docs/rig-and-metadata.md): explicit, checkerboard or anipose.

Each way in gives ``{"side": Camera, "iso": Camera}`` (the checkerboard's inside a
:class:`StereoCalibration`), or raises :class:`~pipeline.camera.CalibrationError` (a
``ValueError``) naming the field, image or key at fault and the figures that made it fail.

**The checkerboard's frame.** A board of ``(cols, rows)`` inner corners has ``cols + 1`` by
``rows + 1`` squares. Hold it facing you with its rows of ``cols`` inner corners running left
to right, turned so that the corner square at the top left is black. Its frame is:

- origin: the top-left inner corner (the inner corner of that black square);
- x: to the right, along the rows; y: down, along the columns; z = x × y: into the board.

Both counts must differ in parity (9 × 6, not 8 × 6): a board whose counts share a parity looks
the same turned half round, so no image can tell its top-left corner (OpenCV's
``findChessboardCorners`` documents the same ambiguity). Corners are numbered row by row from
the origin, whichever way the detector listed them, so both cameras agree.

**The base frame from the board** (the image pair ``base_pair``, shot with the board at the
clamp): ``board_plane="xz"`` (the default) stands the board upright in the actuator's bending
plane, printed face towards the side camera, so the side camera sees it as described above:
base x = board x, base z = −board y (up), base y = board z (away from the side camera).
``board_plane="xy"`` lays it flat, face up, in the spiral's plane z = 0: base x = board x,
base y = −board y, base z = −board z. That plane is edge-on to a side camera perpendicular to
the bending plane (README), so it only serves rigs whose side camera looks down on it. In
either case the board's origin is at ``board_origin_mm`` of the base frame (default the
clamp's centre, the base origin).
"""

from __future__ import annotations

import math
import operator
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from pipeline.camera import CAMERA_NAMES, CalibrationError, Camera, CameraPair
from pipeline.checks import as_array
from pipeline.lazy import lazy
from pipeline.nesting import check_nesting
from pipeline.tolerances import TOL

cv2 = lazy("cv2")

#: base-frame axes of the board's x, y, z (columns): X_base = BOARD_PLANES[plane] · X_board
BOARD_PLANES = {
    "xz": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    "xy": np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]),
}

#: the fields of one ``[cam_N]`` table of an aniposelib ``calibration.toml``
ANIPOSE_FIELDS = ("size", "matrix", "distortions", "rotation", "translation")


#: the metadata's ``cameras`` object parsed (:meth:`pipeline.camera.CameraPair.from_dict`),
#: by the name the metadata's validation and the tests call it
cameras_from_metadata = CameraPair.from_dict


def rebase_cameras(
    cameras: Mapping[str, Camera], rotation: np.ndarray, translation_mm: np.ndarray
) -> dict[str, Camera]:
    """The same cameras in another world frame.

    Parameters
    ----------
    cameras : mapping of str to Camera
        Cameras whose world frame is the "old" one.
    rotation : (3, 3) float
        Rotation of the new frame's axes in the old frame: X_old = rotation · X_new + t.
    translation_mm : (3,) float, mm
        ``t``, the new frame's origin in the old frame.

    Returns
    -------
    dict
        Each camera with R' = R·rotation and t' = R·t + t_cam, so that it maps new-frame points
        to the pixels the old camera gave the same physical points.
    """
    rotation = as_array(rotation, (3, 3), "rotation")
    translation = as_array(translation_mm, (3,), "translation_mm")
    return {
        name: Camera(
            K=camera.K,
            dist=camera.dist,
            R=camera.R @ rotation,
            t=camera.R @ translation + camera.t,
            image_size=camera.image_size,
            offset_s=camera.offset_s,
            name=camera.name,
        )
        for name, camera in cameras.items()
    }


# -- checkerboard calibration ---------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """A stereo calibration from checkerboard images, in the base frame.

    Attributes
    ----------
    cameras : dict of str to Camera
        ``{"side": Camera, "iso": Camera}``; the iso camera's ``offset_s`` is 0 (a calibration
        says nothing about when the videos started).
    rms_px : dict of str to float, px
        RMS reprojection error of each camera's own calibration (``side``, ``iso``, over every
        image it found the board in) and of the stereo calibration (``stereo``, both views of
        the pairs used).
    per_image_rms_px : dict of str to list of float, px
        Per input image (``side``, ``iso``) and per pair (``stereo``), NaN where the image or
        pair was not used: the first place to look when a calibration is refused.
    pairs_used : tuple of int
        Indices of the image pairs with the board found in both views.
    not_found : dict of str to tuple of int
        Indices of the images, per camera, in which the board was not found.
    base_pair : int
        The pair that defines the base frame.
    inner_corners : (int, int)
        The board's ``(cols, rows)`` inner corners.
    square_mm : float, mm
    board_plane : str
        ``"xz"`` or ``"xy"`` (module docstring).
    board_origin_mm : (3,) float, mm
        The board's origin in the base frame.
    """

    cameras: dict[str, Camera]
    rms_px: dict[str, float]
    per_image_rms_px: dict[str, list[float]]
    pairs_used: tuple[int, ...]
    not_found: dict[str, tuple[int, ...]]
    base_pair: int
    inner_corners: tuple[int, int]
    square_mm: float
    board_plane: str
    board_origin_mm: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form; ``cameras`` is the metadata's, for :func:`cameras_from_metadata`.

        NaN (images not used) is written as ``None``.
        """

        def finite(values: list[float]) -> list[float]:
            return [v if math.isfinite(v) else None for v in values]

        return {
            "cameras": {name: camera.to_dict() for name, camera in self.cameras.items()},
            "rms_px": dict(self.rms_px),
            "per_image_rms_px": {k: finite(v) for k, v in self.per_image_rms_px.items()},
            "pairs_used": list(self.pairs_used),
            "not_found": {k: list(v) for k, v in self.not_found.items()},
            "base_pair": self.base_pair,
            "board": {
                "inner_corners": list(self.inner_corners),
                "square_mm": self.square_mm,
                "plane": self.board_plane,
                "origin_mm": self.board_origin_mm.tolist(),
            },
        }


def _grey(image: Any, where: str) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise CalibrationError(f"{where} must be an 8-bit image (uint8), got {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3 and a.shape[2] == 3:
        return cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    if a.ndim == 3 and a.shape[2] == 4:
        return cv2.cvtColor(a, cv2.COLOR_BGRA2GRAY)
    if a.ndim != 2:
        raise CalibrationError(
            f"{where} must be a grey (H, W) or BGR (H, W, 3) image, got shape {a.shape}"
        )
    return a


def _patch_mean(grey: np.ndarray, centre: np.ndarray, half: float) -> float:
    side = max(1, round(2 * half))
    patch = cv2.getRectSubPix(grey, (side, side), (float(centre[0]), float(centre[1])))
    return float(patch.mean())


def _canonical_corners(grey: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Detected corners ``(rows, cols, 2)`` renumbered from the board's origin (module doc).

    The grid is first made to run like the image's axes (x right, y down: z into the board,
    away from the camera that sees its face), then turned half round if the corner square at
    its origin is light: the four squares around the first corner alternate, and the outer
    one and its diagonal neighbour share the corner square's colour.
    """
    g = corners
    across, down = g[0, -1] - g[0, 0], g[-1, 0] - g[0, 0]
    if across[0] * down[1] - across[1] * down[0] < 0:
        g = g[:, ::-1]
    step_x, step_y = g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
    half = 0.2 * min(np.linalg.norm(step_x), np.linalg.norm(step_y))
    grey32 = grey.astype(np.float32)

    def square(i: float, j: float) -> float:
        return _patch_mean(grey32, g[0, 0] + j * step_x + i * step_y, half)

    same = square(-0.5, -0.5) + square(0.5, 0.5)
    other = square(-0.5, 0.5) + square(0.5, -0.5)
    return g[::-1, ::-1] if same > other else g


def _find_corners(grey: np.ndarray, inner_corners: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners ``(rows · cols, 2)`` px, numbered from the origin, or None."""
    cols, rows = inner_corners
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(grey, (cols, rows), flags=flags)
    if not found:
        return None
    grid = corners.reshape(rows, cols, 2).astype(np.float64)
    spacing = min(
        float(np.linalg.norm(np.diff(grid, axis=0), axis=2).min()),
        float(np.linalg.norm(np.diff(grid, axis=1), axis=2).min()),
    )
    half = int(
        np.clip(
            TOL.corner_window_fraction * spacing, TOL.corner_window_min_px, TOL.corner_window_max_px
        )
    )
    criteria = (
        cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
        TOL.corner_iterations,
        TOL.corner_eps_px,
    )
    refined = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), criteria)
    grid = refined.reshape(rows, cols, 2).astype(np.float64)
    return np.ascontiguousarray(_canonical_corners(grey, grid)).reshape(-1, 2)


def _image_size(greys: list[np.ndarray], name: str) -> tuple[int, int]:
    h, w = greys[0].shape
    for i, g in enumerate(greys):
        if g.shape != (h, w):
            raise CalibrationError(
                f"{name}_images[{i}] is {g.shape[1]}×{g.shape[0]} px, {name}_images[0] is "
                f"{w}×{h}: one camera's images must all have its size"
            )
    return w, h


def _indices(indices: Sequence[int]) -> str:
    return ", ".join(str(i) for i in indices)


def _per_image(values: np.ndarray, used: Sequence[int], n: int) -> list[float]:
    out = [math.nan] * n
    for i, v in zip(used, np.asarray(values, dtype=np.float64).ravel(), strict=True):
        out[i] = float(v)
    return out


def calibrate_stereo(
    side_images: Sequence[np.ndarray],
    iso_images: Sequence[np.ndarray],
    board_inner_corners: tuple[int, int],
    square_mm: float,
    base_pair: int = 0,
    *,
    board_plane: Literal["xz", "xy"] = "xz",
    board_origin_mm: Sequence[float] = (0.0, 0.0, 0.0),
    max_rms_px: float = TOL.calibration_max_rms_px,
) -> StereoCalibration:
    """Calibrate the side and iso cameras from checkerboard images taken in pairs.

    Each camera is calibrated on its own (``cv2.calibrateCamera``, k1, k2, p1, p2, k3) from
    every image it found the board in, then the pair's relative pose by
    ``cv2.stereoCalibrate`` with those intrinsics fixed, over the pairs found in both views.
    The board's pose in pair ``base_pair``, as the stereo fit refines it from both views,
    places the base frame (module docstring).

    Parameters
    ----------
    side_images, iso_images : sequence of (H, W) or (H, W, 3) uint8
        Grey or BGR images; ``side_images[i]`` and ``iso_images[i]`` show the same board pose.
    board_inner_corners : (int, int)
        ``(cols, rows)``: inner corners per row and per column, of different parity, each ≥ 2.
    square_mm : float, mm
        Side of a square.
    base_pair : int
        The pair shot with the board at the clamp, which defines the base frame.
    board_plane : {"xz", "xy"}
        How the board stood in that pair (module docstring).
    board_origin_mm : (3,) float, mm
        Where the board's origin was in the base frame.
    max_rms_px : float, px
        The largest RMS reprojection error accepted, per camera and for the stereo fit.

    Returns
    -------
    StereoCalibration

    Raises
    ------
    CalibrationError
        On malformed input (naming the argument or image); when the board was found in both
        views of fewer than ``TOL.calibration_min_pairs`` pairs, or not in both views of
        ``base_pair`` (naming the images it was not found in); when an RMS reprojection error
        is over ``max_rms_px`` (with the figure and the worst image); when a camera's focal
        length is uncertain (one standard deviation) to more than
        ``TOL.calibration_max_focal_uncertainty`` of itself, as it is when the board poses are
        too alike.
    """
    cols, rows = _inner_corners(board_inner_corners)
    square, origin = _board_placement(square_mm, board_plane, board_origin_mm)
    n = len(side_images)
    if len(iso_images) != n:
        raise CalibrationError(
            f"side_images and iso_images must be pairs: {n} side and {len(iso_images)} iso images"
        )
    base_pair = operator.index(base_pair)
    if not 0 <= base_pair < n:
        raise CalibrationError(f"base_pair {base_pair} is not an image pair (0–{n - 1})")

    boards = _find_boards(side_images, iso_images, (cols, rows), base_pair)
    r, c = np.mgrid[0:rows, 0:cols]
    board_points = np.column_stack(
        [c.ravel() * square, r.ravel() * square, np.zeros(rows * cols)]
    ).astype(np.float32)

    intrinsics, rms, per_image = {}, {}, {}
    for name in CAMERA_NAMES:
        intrinsics[name], rms[name], per_image[name] = _calibrate_camera(
            name, board_points, boards, n
        )
    stereo = _calibrate_pose(board_points, boards, intrinsics)
    rms["stereo"] = float(stereo[0])
    R_rel, T_rel, rvecs, tvecs, per_pair = stereo[5], stereo[6], stereo[9], stereo[10], stereo[11]
    # per pair, OpenCV gives the RMS of each view; a pair's figure is the RMS of both
    per_image["stereo"] = _per_image(np.sqrt(np.mean(np.square(per_pair), axis=1)), boards.pairs, n)
    _check_rms(rms, per_image, max_rms_px)

    k = boards.pairs.index(base_pair)
    R_board = cv2.Rodrigues(np.asarray(rvecs[k], dtype=np.float64))[0]
    t_board = np.asarray(tvecs[k], dtype=np.float64).ravel()
    (K1, d1), (K2, d2) = intrinsics["side"], intrinsics["iso"]
    sizes = boards.sizes
    # both cameras with the base pair's board as their world, then moved to the base frame
    in_board = {
        "side": Camera(K=K1, dist=d1, R=R_board, t=t_board, image_size=sizes["side"], name="side"),
        "iso": Camera(
            K=K2,
            dist=d2,
            R=R_rel @ R_board,
            t=R_rel @ t_board + np.asarray(T_rel, dtype=np.float64).ravel(),
            image_size=sizes["iso"],
            name="iso",
        ),
    }
    axes = BOARD_PLANES[board_plane]
    # X_board = axesᵀ (X_base − origin)
    cameras = rebase_cameras(in_board, axes.T, -axes.T @ origin)
    return StereoCalibration(
        cameras=cameras,
        rms_px=rms,
        per_image_rms_px=per_image,
        pairs_used=boards.pairs,
        not_found=boards.not_found,
        base_pair=base_pair,
        inner_corners=(cols, rows),
        square_mm=square,
        board_plane=board_plane,
        board_origin_mm=origin,
    )


def _inner_corners(board_inner_corners: tuple[int, int]) -> tuple[int, int]:
    """``(cols, rows)`` of a board the two cameras cannot number from opposite ends."""
    try:
        cols, rows = (operator.index(n) for n in board_inner_corners)
    except (TypeError, ValueError):
        raise CalibrationError(
            f"board_inner_corners must be two whole numbers (cols, rows), got "
            f"{board_inner_corners!r}"
        ) from None
    if cols < 2 or rows < 2:
        raise CalibrationError(f"board_inner_corners must be at least 2 × 2, got {cols} × {rows}")
    if (cols - rows) % 2 == 0:
        raise CalibrationError(
            f"a board of {cols} × {rows} inner corners looks the same turned half round, so the "
            "two cameras could number its corners from opposite ends; use one whose counts "
            f"differ in parity (e.g. {cols} × {rows + 1})"
        )
    return cols, rows


def _board_placement(
    square_mm: float, board_plane: str, board_origin_mm: Sequence[float]
) -> tuple[float, np.ndarray]:
    """The square's side, mm, and the board's origin in the base frame ``(3,)`` mm (read
    only), with the board's plane checked."""
    square = float(square_mm)
    if not (math.isfinite(square) and square > 0):
        raise CalibrationError(f"square_mm must be positive and finite, got {square_mm!r}")
    if board_plane not in BOARD_PLANES:
        raise CalibrationError(f"board_plane must be 'xz' or 'xy', got {board_plane!r}")
    origin = np.array(board_origin_mm, dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise CalibrationError(f"board_origin_mm must be three finite numbers, got {origin}")
    origin.setflags(write=False)
    return square, origin


@dataclass(frozen=True)
class _Boards:
    """Where the board was found: per camera, its image size and each image's corners (None
    where not found), the images it was not found in, and the pairs found in both views."""

    sizes: dict[str, tuple[int, int]]
    found: dict[str, list[np.ndarray | None]]
    not_found: dict[str, tuple[int, ...]]
    pairs: tuple[int, ...]


def _find_boards(
    side_images: Sequence[np.ndarray],
    iso_images: Sequence[np.ndarray],
    inner_corners: tuple[int, int],
    base_pair: int,
) -> _Boards:
    """The board's corners in every image; enough pairs found in both views, the base pair
    among them, or CalibrationError naming the images it was not found in."""
    cols, rows = inner_corners
    n = len(side_images)
    greys = {
        "side": [_grey(image, f"side_images[{i}]") for i, image in enumerate(side_images)],
        "iso": [_grey(image, f"iso_images[{i}]") for i, image in enumerate(iso_images)],
    }
    sizes = {name: _image_size(greys[name], name) for name in CAMERA_NAMES}
    found = {name: [_find_corners(g, (cols, rows)) for g in greys[name]] for name in CAMERA_NAMES}
    not_found = {
        name: tuple(i for i, c in enumerate(found[name]) if c is None) for name in CAMERA_NAMES
    }
    pairs = tuple(
        i for i in range(n) if found["side"][i] is not None and found["iso"][i] is not None
    )
    missing = "; ".join(
        f"not found in {name}_images[{_indices(not_found[name])}]"
        for name in CAMERA_NAMES
        if not_found[name]
    )
    board = f"the board ({cols} × {rows} inner corners)"
    if len(pairs) < TOL.calibration_min_pairs:
        raise CalibrationError(
            f"{board} was found in both views of {len(pairs)} image pair(s), at least "
            f"{TOL.calibration_min_pairs} are needed: {missing or f'{n} pair(s) given'}"
        )
    if base_pair not in pairs:
        raise CalibrationError(
            f"{board} was not found in both views of image pair {base_pair}, which defines the "
            f"base frame: {missing}"
        )
    return _Boards(sizes, found, not_found, pairs)


def _calibrate_camera(
    name: str, board_points: np.ndarray, boards: _Boards, n: int
) -> tuple[tuple[np.ndarray, np.ndarray], float, list[float]]:
    """One camera's intrinsics ``(K, dist (5,))``, RMS px and per-image RMS, from every image
    it found the board in; CalibrationError when its focal length is uncertain."""
    used = [i for i, corners in enumerate(boards.found[name]) if corners is not None]
    image_points = [boards.found[name][i].astype(np.float32) for i in used]
    # OpenCV's default engine sums the views in parallel, in an order that changes the
    # last bits from run to run; the Bouguet engine gives the same bytes every time, which
    # a cached, digested stage needs
    try:
        result = cv2.calibrateCameraExtended(
            [board_points] * len(used),
            image_points,
            boards.sizes[name],
            None,
            None,
            flags=cv2.CALIB_DISABLE_SCHUR_COMPLEMENT,
        )
    except cv2.error as error:
        raise CalibrationError(
            f"the {name} camera cannot be calibrated from {name}_images[{_indices(used)}] "
            f"(board poses too alike?): {error.err}"
        ) from None
    error, K, dist, spread = result[0], result[1], result[2], result[5].ravel()
    # views of the board too alike fit any focal length about as well: a small RMS with
    # an uncertain focal length is no calibration
    uncertainty = max(spread[0] / K[0, 0], spread[1] / K[1, 1])
    if uncertainty > TOL.calibration_max_focal_uncertainty:
        raise CalibrationError(
            f"the {name} camera's focal length is uncertain to ±{100 * uncertainty:.2g} % "
            f"(fx = {K[0, 0]:.0f} ± {spread[0]:.2g} px), more than "
            f"±{100 * TOL.calibration_max_focal_uncertainty:g} %: the board poses in "
            f"{name}_images[{_indices(used)}] are too alike; tilt the board more between "
            "images"
        )
    return (K, dist.ravel()[:5]), float(error), _per_image(result[7], used, n)


def _calibrate_pose(
    board_points: np.ndarray,
    boards: _Boards,
    intrinsics: dict[str, tuple[np.ndarray, np.ndarray]],
) -> tuple:
    """``cv2.stereoCalibrateExtended``'s result: the iso camera's pose relative to the side
    camera's, with the intrinsics fixed, over the pairs found in both views."""
    (K1, d1), (K2, d2) = intrinsics["side"], intrinsics["iso"]
    pairs = boards.pairs
    try:
        return cv2.stereoCalibrateExtended(
            [board_points] * len(pairs),
            [boards.found["side"][i].astype(np.float32) for i in pairs],
            [boards.found["iso"][i].astype(np.float32) for i in pairs],
            K1,
            d1,
            K2,
            d2,
            boards.sizes["side"],
            None,
            None,
            flags=cv2.CALIB_FIX_INTRINSIC,
        )
    except cv2.error as error:
        raise CalibrationError(
            f"the stereo pose cannot be fitted to image pairs {_indices(pairs)}: {error.err}"
        ) from None


def _check_rms(rms: dict[str, float], per_image: dict[str, list[float]], max_rms_px: float) -> None:
    """CalibrationError when a camera's or the stereo fit's RMS is over ``max_rms_px``,
    naming the worst image."""
    for name in (*CAMERA_NAMES, "stereo"):
        if rms[name] > max_rms_px:
            errors = np.array(per_image[name])
            worst = int(np.nanargmax(errors))
            what = "the stereo calibration" if name == "stereo" else f"the {name} camera"
            image = f"pair {worst}" if name == "stereo" else f"{name}_images[{worst}]"
            raise CalibrationError(
                f"{what}'s RMS reprojection error {rms[name]:.3g} px is over {max_rms_px:g} px "
                f"(worst: {image}, {errors[worst]:.3g} px)"
            )


# -- anipose ------------------------------------------------------------------------------


def _anipose_array(table: Mapping[str, Any], key: str, field: str, shape: tuple[int, ...]):
    where = f"calibration.toml [{key}].{field}"
    return as_array(table[field], shape, where, error=CalibrationError)


def _anipose_camera(tables: Mapping[str, Any], key: str, role: str) -> Camera:
    table = tables[key]
    missing = [field for field in ANIPOSE_FIELDS if field not in table]
    if missing:
        raise CalibrationError(f"calibration.toml [{key}] is missing {', '.join(missing)}")
    if table.get("fisheye", False):
        raise CalibrationError(
            f"calibration.toml [{key}] is a fisheye camera; helixlab's cameras use OpenCV's "
            "pinhole model with [k1, k2, p1, p2, k3]"
        )
    dist = np.atleast_1d(np.asarray(table["distortions"], dtype=object))
    if dist.ndim != 1 or len(dist) > 5:
        raise CalibrationError(
            f"calibration.toml [{key}].distortions must be at most 5 values "
            f"[k1, k2, p1, p2, k3], got {len(dist)}"
        )
    distortions = np.zeros(5)
    distortions[: len(dist)] = _anipose_array(table, key, "distortions", (len(dist),))
    rotation = _anipose_array(table, key, "rotation", (3,))
    try:
        return Camera(
            K=_anipose_array(table, key, "matrix", (3, 3)),
            dist=distortions,
            R=cv2.Rodrigues(rotation)[0],
            t=_anipose_array(table, key, "translation", (3,)),
            image_size=tuple(_anipose_array(table, key, "size", (2,))),
            name=role,
        )
    except CalibrationError as error:
        raise CalibrationError(f"calibration.toml [{key}] as the {role} camera: {error}") from None


def cameras_from_anipose_toml(
    text: str, side: str = "cam_0", iso: str = "cam_1"
) -> dict[str, Camera]:
    """The side and iso cameras of an anipose/aniposelib ``calibration.toml``.

    aniposelib's ``CameraGroup.dump`` writes one ``[cam_N]`` table per camera with ``name``,
    ``size`` [w, h] px, ``matrix`` (3 × 3 intrinsics), ``distortions`` (OpenCV's
    [k1, k2, p1, p2, k3]), ``rotation`` (Rodrigues vector, world → camera) and
    ``translation``, in OpenCV's convention x = R·X + t like helixlab's (docs/), and a
    ``[metadata]`` table, ignored here.

    Units and frame: aniposelib's translations are in the unit its board's square size was
    given in. helixlab reads them as mm, so the board size must have been given in mm. The
    cameras stay in the file's world frame (aniposelib puts its first camera at the origin),
    which is the base frame (docs/) only if the file was made so; otherwise move them
    with :func:`rebase_cameras`. The iso camera's ``offset_s`` is 0: the file has no timing.

    Parameters
    ----------
    text : str
        The file's contents.
    side, iso : str
        Which cameras are which: a table key (``"cam_0"``) or a camera's ``name``.

    Returns
    -------
    dict
        ``{"side": Camera, "iso": Camera}``.

    Raises
    ------
    CalibrationError
        Naming the key: text that is not TOML or nests deeper than
        :data:`pipeline.nesting.MAX_NESTING`, no such camera (listing those there are), a
        missing field, values of the wrong shape or not finite, a fisheye camera (a different
        lens model), more than 5 distortion coefficients. Fewer than 5 (aniposelib stores
        what it fitted) are padded with zeros.
    """
    try:
        check_nesting(text, "calibration.toml", syntax="toml")
    except ValueError as error:  # tomllib would recurse as deep as the text nests
        raise CalibrationError(str(error)) from None
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise CalibrationError(f"calibration.toml is not valid TOML: {error}") from None
    tables = {
        key: value
        for key, value in document.items()
        if key.startswith("cam_") and isinstance(value, Mapping)
    }
    if not tables:
        raise CalibrationError("calibration.toml has no [cam_N] tables")
    listing = ", ".join(f"{key} ({table.get('name', '?')!r})" for key, table in tables.items())

    def resolve(selector: str, role: str) -> str:
        if selector in tables:
            return selector
        named = [key for key, table in tables.items() if table.get("name") == selector]
        if len(named) == 1:
            return named[0]
        if named:
            raise CalibrationError(
                f"calibration.toml: the {role} camera {selector!r} names {', '.join(named)}; "
                "choose one by its key"
            )
        raise CalibrationError(
            f"calibration.toml has no camera {selector!r} for the {role} view; it has {listing}"
        )

    keys = {"side": resolve(side, "side"), "iso": resolve(iso, "iso")}
    if keys["side"] == keys["iso"]:
        raise CalibrationError(
            f"calibration.toml: side and iso are both [{keys['side']}]; choose two cameras"
        )
    return {role: _anipose_camera(tables, key, role) for role, key in keys.items()}
