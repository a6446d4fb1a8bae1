"""Calibration against true cameras: rendered checkerboards, SPEC §5 objects, anipose files."""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.calibration import (
    BOARD_PLANES,
    calibrate_stereo,
    cameras_from_anipose_toml,
    cameras_from_metadata,
    rebase_cameras,
)
from pipeline.camera import CalibrationError, Camera, look_at

COLS, ROWS, SQUARE_MM = 9, 6, 5.0
SIDE = Camera(
    K=[[900.0, 0, 320], [0, 900, 240], [0, 0, 1]],
    dist=np.zeros(5),
    R=[[1, 0, 0], [0, 0, -1], [0, 1, 0]],
    t=[0, 0, 150],
    image_size=(640, 480),
    name="side",
)
ISO = dataclasses.replace(
    look_at([110, -110, 60], [0, 0, 0], [0, 0, 1], focal_px=850, image_size=(640, 480)),
    dist=np.array([-0.1, 0.05, 0.0, 0.0, 0.0]),
    name="iso",
)
#: a grid around the actuator's volume, mm
VOLUME = np.stack(np.meshgrid(*[np.linspace(-10.0, 10.0, 5)] * 3), axis=-1).reshape(-1, 3)


def board_corners(cols: int = COLS, rows: int = ROWS, square_mm: float = SQUARE_MM):
    """The inner corners in the board's frame, row by row from the origin: (rows·cols, 3)."""
    r, c = np.mgrid[0:rows, 0:cols]
    return np.column_stack([c.ravel() * square_mm, r.ravel() * square_mm, np.zeros(r.size)])


def render_board(
    camera: Camera,
    rotation: np.ndarray,
    translation_mm: np.ndarray,
    cols: int = COLS,
    rows: int = ROWS,
    square_mm: float = SQUARE_MM,
    blur_px: float = 1.0,
) -> np.ndarray:
    """A grey image of a checkerboard at X_world = rotation · X_board + translation.

    The board (module docstring of ``pipeline.calibration``) has its black corner square at
    the origin's outer corner and a white border one square wide, on a mid-grey background.
    Every pixel centre is traced back to the board (undistorted to convergence, its ray met
    with the board's plane) and shaded with edges anti-aliased over one pixel, measured in
    the board's local scale, so the corners are sub-pixel exact under any pose and
    distortion; then a Gaussian blur of ``blur_px`` stands in for the optics. (Filling
    projected squares with ``cv2.fillPoly`` rounds their vertices to the pixel grid even
    with ``shift`` bits: corners came out 0.1–0.2 px off.)
    """
    w, h = camera.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    xy = cv2.undistortPoints(
        np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2),
        camera.K,
        camera.dist,
        criteria=criteria,
    ).reshape(-1, 2)
    rays = np.column_stack([xy, np.ones(len(xy))])
    R_cb = camera.R @ rotation
    t_cb = camera.R @ translation_mm + camera.t
    normal = R_cb[:, 2]
    depth = (normal @ t_cb) / (rays @ normal)
    board = (rays * depth[:, None] - t_cb) @ R_cb
    X, Y = board[:, 0].reshape(h, w), board[:, 1].reshape(h, w)

    def scale(a: np.ndarray) -> np.ndarray:
        gy, gx = np.gradient(a)
        return np.hypot(gx, gy)  # mm per pixel across the lines of constant a

    sX, sY = scale(X), scale(Y)

    def wave(a: np.ndarray, s: np.ndarray) -> np.ndarray:
        k = np.round(a / square_mm)
        return (1 - 2 * (k % 2)) * np.clip(2 * (a - k * square_mm) / s, -1, 1)

    def inside(a: np.ndarray, s: np.ndarray, lo: float, hi: float) -> np.ndarray:
        return np.clip(0.5 + np.minimum(a - lo, hi - a) / s, 0, 1)

    dark = (1 + wave(X, sX) * wave(Y, sY)) / 2
    dark *= inside(X, sX, -square_mm, cols * square_mm) * inside(
        Y, sY, -square_mm, rows * square_mm
    )
    paper = inside(X, sX, -2 * square_mm, (cols + 1) * square_mm)
    paper *= inside(Y, sY, -2 * square_mm, (rows + 1) * square_mm)
    background, white, black = 110.0, 235.0, 20.0
    image = background + (white - background) * paper - (white - black) * dark
    image = np.where(depth.reshape(h, w) > 0, image, background)
    image = cv2.GaussianBlur(image, (0, 0), blur_px)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def base_pose(in_plane_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The board at the clamp as the default convention stands it (xz), optionally turned
    in its plane about its origin."""
    return BOARD_PLANES["xz"] @ Rotation.from_rotvec([0, 0, in_plane_rad]).as_matrix(), np.zeros(3)


def poses(n: int = 8, seed: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
    """The base pose, then boards facing between the two cameras (turned 22° about z towards
    the iso camera and 9° up), tilted up to ±23° more about each axis and moved ±8 mm."""
    rng = np.random.default_rng(seed)
    centre = np.array([COLS - 1, ROWS - 1, 0]) * SQUARE_MM / 2
    out = [base_pose()]
    for _ in range(n - 1):
        turn = np.array([-0.15, 0.0, 0.39]) + rng.uniform(-0.4, 0.4, 3)
        R = Rotation.from_rotvec(turn).as_matrix() @ BOARD_PLANES["xz"]
        out.append((R, rng.uniform(-8, 8, 3) - R @ centre))
    return out


@pytest.fixture(scope="module")
def images() -> tuple[list[np.ndarray], list[np.ndarray]]:
    chosen = poses()
    return [render_board(SIDE, *p) for p in chosen], [render_board(ISO, *p) for p in chosen]


@pytest.fixture(scope="module")
def calibration(images):
    return calibrate_stereo(*images, (COLS, ROWS), SQUARE_MM)


# -- the test renderer itself ---------------------------------------------------------------


@pytest.mark.parametrize("camera", [SIDE, ISO], ids=["side", "iso"])
def test_rendered_corners_are_where_the_camera_projects_them(camera):
    for rotation, translation in poses(3, seed=7):
        image = render_board(camera, rotation, translation)
        found, corners = cv2.findChessboardCorners(image, (COLS, ROWS))
        assert found
        corners = cv2.cornerSubPix(image, corners, (11, 11), (-1, -1), (3, 100, 1e-4))
        truth = camera.project(board_corners() @ rotation.T + translation)
        detected = corners.reshape(-1, 2).astype(np.float64)
        # OpenCV may list them from either end; the calibration renumbers them
        error = min(
            np.sqrt(np.mean(np.sum((d - truth) ** 2, axis=1))) for d in (detected, detected[::-1])
        )
        assert error < 0.1


# -- checkerboard calibration ---------------------------------------------------------------


def test_calibration_reproduces_the_true_cameras(calibration):
    assert max(calibration.rms_px.values()) <= 0.5
    for name, truth in (("side", SIDE), ("iso", ISO)):
        camera = calibration.cameras[name]
        error = np.linalg.norm(camera.project(VOLUME) - truth.project(VOLUME), axis=1)
        assert error.max() <= 0.5, name
        assert np.linalg.norm(camera.centre_mm - truth.centre_mm) < 0.5
    assert calibration.cameras["iso"].offset_s == 0.0
    assert calibration.pairs_used == tuple(range(8))
    assert calibration.not_found == {"side": (), "iso": ()}


@pytest.mark.parametrize("quarter_turns", [1, 2, 3])
def test_the_base_frame_is_the_boards_whichever_way_it_is_turned(images, quarter_turns):
    """The base pair's board turned in its plane: the base frame turns with it."""
    rotation, corner = base_pose(quarter_turns * math.pi / 2)
    # about the board's centre, which stays where the unturned board has it
    centre = np.array([COLS - 1, ROWS - 1, 0]) * SQUARE_MM / 2
    translation = corner + BOARD_PLANES["xz"] @ centre - rotation @ centre
    side_images, iso_images = list(images[0]), list(images[1])
    side_images[0] = render_board(SIDE, rotation, translation)
    iso_images[0] = render_board(ISO, rotation, translation)
    calibration = calibrate_stereo(side_images, iso_images, (COLS, ROWS), SQUARE_MM)
    # the base frame is that board's, placed by the xz convention: X_world = A·X_base + b
    A, b = rotation @ BOARD_PLANES["xz"].T, translation
    expected = rebase_cameras({"side": SIDE, "iso": ISO}, A, b)
    in_base = (VOLUME - b) @ A  # the same physical points around the clamp
    for name, truth in (("side", SIDE), ("iso", ISO)):
        np.testing.assert_allclose(expected[name].project(in_base), truth.project(VOLUME))
        error = calibration.cameras[name].project(in_base) - truth.project(VOLUME)
        assert np.linalg.norm(error, axis=1).max() <= 0.5, name


def test_plane_and_origin_options_move_the_base_frame(images, calibration):
    origin = np.array([-3.0, 1.0, 20.0])
    flat = calibrate_stereo(
        *images, (COLS, ROWS), SQUARE_MM, board_plane="xy", board_origin_mm=origin
    )
    # X_xz = M_xz · X_board = M_xz · M_xyᵀ · (X_xy − origin)
    rotation = BOARD_PLANES["xz"] @ BOARD_PLANES["xy"].T
    expected = rebase_cameras(calibration.cameras, rotation, -rotation @ origin)
    for name in ("side", "iso"):
        np.testing.assert_allclose(flat.cameras[name].R, expected[name].R, atol=1e-9)
        np.testing.assert_allclose(flat.cameras[name].t, expected[name].t, atol=1e-6)
    assert flat.to_dict()["board"] == {
        "inner_corners": [9, 6],
        "square_mm": 5.0,
        "plane": "xy",
        "origin_mm": [-3.0, 1.0, 20.0],
    }


def test_to_dict_is_plain_json_and_feeds_the_metadata_reader(calibration):
    data = json.loads(json.dumps(calibration.to_dict(), allow_nan=False))
    cameras = cameras_from_metadata(data["cameras"])
    for name in ("side", "iso"):
        np.testing.assert_array_equal(cameras[name].K, calibration.cameras[name].K)
        np.testing.assert_array_equal(cameras[name].t, calibration.cameras[name].t)
    assert set(data["rms_px"]) == {"side", "iso", "stereo"}
    assert len(data["per_image_rms_px"]["stereo"]) == 8


def test_a_calibration_over_the_limit_is_refused_with_its_figure(images, calibration):
    limit = calibration.rms_px["side"] / 2
    with pytest.raises(CalibrationError) as error:
        calibrate_stereo(*images, (COLS, ROWS), SQUARE_MM, max_rms_px=limit)
    figure = f"{calibration.rms_px['side']:.3g} px is over {limit:g} px"
    assert str(error.value).startswith(f"the side camera's RMS reprojection error {figure}")
    assert "worst: side_images[" in str(error.value)


def test_mismatched_pairs_are_refused_at_one_pixel(images):
    """Iso images of other board poses: each camera calibrates, the pair cannot."""
    side_images, iso_images = images
    with pytest.raises(CalibrationError, match=r"the stereo calibration's RMS .* is over 1 px"):
        calibrate_stereo(side_images, iso_images[::-1], (COLS, ROWS), SQUARE_MM)


def test_board_poses_all_alike_are_refused(images):
    """Three images of one pose fit to 0.01 px with a focal length 16 % off: refused."""
    side_images, iso_images = [images[0][1]] * 3, [images[1][1]] * 3
    message = r"the side camera's focal length is uncertain to ±\d.* too alike"
    with pytest.raises(CalibrationError, match=message):
        calibrate_stereo(side_images, iso_images, (COLS, ROWS), SQUARE_MM)


def test_too_few_pairs_names_the_images(images):
    side_images, iso_images = list(images[0][:4]), list(images[1][:4])
    blank = np.full_like(side_images[0], 128)
    side_images[1] = blank
    iso_images[2] = blank
    with pytest.raises(CalibrationError) as error:
        calibrate_stereo(side_images, iso_images, (COLS, ROWS), SQUARE_MM)
    message = str(error.value)
    assert "found in both views of 2 image pair(s), at least 3 are needed" in message
    assert message.endswith("not found in side_images[1]; not found in iso_images[2]")


def test_the_base_pair_must_show_the_board(images):
    side_images = list(images[0])
    side_images[2] = np.full_like(side_images[2], 128)
    with pytest.raises(CalibrationError, match="not found in both views of image pair 2"):
        calibrate_stereo(side_images, images[1], (COLS, ROWS), SQUARE_MM, base_pair=2)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"board_inner_corners": (8, 6)}, "looks the same turned half round"),
        ({"board_inner_corners": (1, 6)}, "at least 2 × 2"),
        ({"board_inner_corners": "9x6"}, "two whole numbers"),
        ({"square_mm": -5.0}, "square_mm must be positive"),
        ({"base_pair": 8}, "base_pair 8 is not an image pair"),
        ({"board_plane": "yz"}, "board_plane must be 'xz' or 'xy'"),
        ({"board_origin_mm": [0, 0]}, "board_origin_mm must be three finite numbers"),
    ],
)
def test_malformed_calibration_input_is_refused(images, kwargs, message):
    args = {"board_inner_corners": (COLS, ROWS), "square_mm": SQUARE_MM} | kwargs
    with pytest.raises(CalibrationError, match=message):
        calibrate_stereo(*images, **args)


def test_images_must_be_8_bit_and_of_one_size(images):
    side_images, iso_images = list(images[0]), list(images[1])
    with pytest.raises(CalibrationError, match="side_images and iso_images must be pairs"):
        calibrate_stereo(side_images, iso_images[:-1], (COLS, ROWS), SQUARE_MM)
    floats = side_images.copy()
    floats[3] = floats[3].astype(np.float32)
    with pytest.raises(CalibrationError, match=r"side_images\[3\] must be an 8-bit image"):
        calibrate_stereo(floats, iso_images, (COLS, ROWS), SQUARE_MM)
    small = iso_images.copy()
    small[4] = small[4][:240, :320]
    with pytest.raises(CalibrationError, match=r"iso_images\[4\] is 320×240 px"):
        calibrate_stereo(side_images, small, (COLS, ROWS), SQUARE_MM)


def test_colour_images_are_accepted(images, calibration):
    bgr = [cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) for image in images[0]]
    result = calibrate_stereo(bgr, images[1], (COLS, ROWS), SQUARE_MM)
    np.testing.assert_allclose(result.cameras["side"].K, calibration.cameras["side"].K)


# -- explicit cameras (SPEC §5) -------------------------------------------------------------


def metadata_cameras() -> dict:
    return {"side": SIDE.to_dict() | {"offset_s": 0.0}, "iso": ISO.to_dict() | {"offset_s": 0.2}}


def test_metadata_cameras_round_trip():
    cameras = cameras_from_metadata(metadata_cameras())
    assert cameras["iso"].offset_s == 0.2 and cameras["side"].name == "side"
    np.testing.assert_array_equal(cameras["iso"].dist, ISO.dist)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c.pop("iso"), "cameras.iso is missing"),
        (lambda c: c.update(top={}), "cameras: unknown camera"),
        (lambda c: c["iso"].pop("K"), r"cameras.iso: missing field\(s\) K"),
        (lambda c: c["side"].update(K=[[0, 0, 320], [0, 900, 240], [0, 0, 1]]), "cameras.side.K"),
        (lambda c: c["iso"].update(R=np.diag([1, 1, -1]).tolist()), "cameras.iso.R"),
        (lambda c: c["iso"].update(t=[0, math.nan, 1]), "cameras.iso.t must be finite"),
        (lambda c: c["side"].update(image_size=[640, 0]), "cameras.side.image_size"),
        (lambda c: c["side"].update(offset_s=0.1), "cameras.side.offset_s must be 0"),
    ],
)
def test_metadata_cameras_name_the_bad_field(edit, message):
    cameras = metadata_cameras()
    edit(cameras)
    with pytest.raises(CalibrationError, match=message):
        cameras_from_metadata(cameras)


def test_metadata_cameras_must_be_an_object():
    with pytest.raises(CalibrationError, match="cameras must be an object"):
        cameras_from_metadata([SIDE.to_dict()])


# -- anipose --------------------------------------------------------------------------------


def toml_numbers(values) -> str:
    """A list as aniposelib's ``toml.dump`` writes one: ``[ 1.0, 2.0,]``."""
    if isinstance(values, list):
        return "[ " + " ".join(f"{toml_numbers(v)}," for v in values) + "]"
    return repr(values)


def anipose_toml(cameras: dict[str, Camera], distortions: dict[str, list] | None = None) -> str:
    tables = []
    for i, (name, camera) in enumerate(cameras.items()):
        dist = (distortions or {}).get(name, camera.dist.tolist())
        tables.append(
            "\n".join(
                [
                    f"[cam_{i}]",
                    f'name = "{name}"',
                    f"size = {toml_numbers(list(camera.image_size))}",
                    f"matrix = {toml_numbers(camera.K.tolist())}",
                    f"distortions = {toml_numbers(dist)}",
                    f"rotation = {toml_numbers(camera.rvec.tolist())}",
                    f"translation = {toml_numbers(camera.t.tolist())}",
                ]
            )
        )
    return "\n\n".join([*tables, "[metadata]\nadjusted = true\nerror = 0.31\n"])


def test_anipose_round_trip():
    text = anipose_toml({"front": SIDE, "corner": ISO})
    for selection in ({}, {"side": "front", "iso": "corner"}):
        cameras = cameras_from_anipose_toml(text, **selection)
        for role, truth in (("side", SIDE), ("iso", ISO)):
            np.testing.assert_allclose(cameras[role].K, truth.K)
            np.testing.assert_allclose(cameras[role].dist, truth.dist)
            np.testing.assert_allclose(cameras[role].R, truth.R, atol=1e-12)
            np.testing.assert_allclose(cameras[role].t, truth.t)
            assert cameras[role].image_size == (640, 480) and cameras[role].name == role
            assert cameras[role].offset_s == 0.0


def test_anipose_cameras_chosen_by_key_or_name_and_short_distortions_padded():
    text = anipose_toml({"a": ISO, "b": SIDE}, distortions={"a": [-0.1]})
    cameras = cameras_from_anipose_toml(text, side="cam_1", iso="a")
    np.testing.assert_allclose(cameras["side"].R, SIDE.R, atol=1e-12)
    np.testing.assert_array_equal(cameras["iso"].dist, [-0.1, 0, 0, 0, 0])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[cam_0\nname = 1", "not valid TOML"),
        ("[metadata]\nerror = 1.0\n", r"no \[cam_N\] tables"),
        (
            anipose_toml({"a": SIDE, "b": ISO}).replace("translation", "offset"),
            "missing translation",
        ),
        (anipose_toml({"a": SIDE, "b": ISO}).replace("[ 640, 480,]", "[ 640,]"), r"\[cam_0\].size"),
        (
            anipose_toml({"a": SIDE, "b": ISO}).replace('name = "b"', 'name = "b"\nfisheye = true'),
            r"\[cam_1\] is a fisheye camera",
        ),
        (anipose_toml({"a": SIDE, "b": ISO}, {"b": [0.1] * 8}), "at most 5 values"),
        (
            anipose_toml({"a": SIDE, "b": ISO}).replace(
                "[ 900.0, 0.0, 320.0,]", "[ -900.0, 0.0, 320.0,]"
            ),
            r"\[cam_0\] as the side camera: cameras.side.K must have positive focal lengths",
        ),
    ],
)
def test_malformed_anipose_files_name_the_key(text, message):
    with pytest.raises(CalibrationError, match=message):
        cameras_from_anipose_toml(text)


def test_anipose_selection_errors_list_the_cameras():
    text = anipose_toml({"a": SIDE, "b": ISO})
    with pytest.raises(
        CalibrationError, match=r"no camera 'top' for the iso view; it has cam_0 \('a'\)"
    ):
        cameras_from_anipose_toml(text, iso="top")
    with pytest.raises(CalibrationError, match=r"side and iso are both \[cam_1\]"):
        cameras_from_anipose_toml(text, side="b", iso="cam_1")
