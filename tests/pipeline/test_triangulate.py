"""Sync and triangulation against analytic truth: exact projections, noise budgets, onsets."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.camera import Camera, look_at
from pipeline.fit import OnsetNotFoundError
from pipeline.kinematics import backbone
from pipeline.synthetic import PAPER_ACTUATORS, StepResponse
from pipeline.triangulate import (
    Gate,
    Quality,
    Triangulation,
    align_to_reference,
    assess,
    estimate_offset,
    rms_threshold_px,
    side_only,
    triangulate,
)

FPS = 30.0


def rig(diameter_mm: float = 17.0, iso_k1: float = -0.05) -> tuple[Camera, Camera]:
    """The synthetic renderer's kind of rig: side along +y, iso from azimuth −45°, elevation
    35°, both 2.5 diameters away and focused so the diameter spans 0.6 of the frame's height."""
    distance = 2.5 * diameter_mm
    focal = 0.6 * 480 * distance / diameter_mm
    side = look_at([0, -distance, 0], [0, 0, 0], [0, 0, 1], focal_px=focal, image_size=(640, 480))
    el, az = math.radians(35.0), -math.pi / 4
    eye = distance * np.array(
        [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
    )
    iso = look_at(eye, [0, 0, 0], [0, 0, 1], focal_px=focal, image_size=(640, 480), name="iso")
    side = dataclasses.replace(side, name="side")
    return side, dataclasses.replace(iso, dist=np.array([iso_k1, 0.0, 0.0, 0.0, 0.0]))


def volume(n: int, seed: int = 0, half_mm: float = 10.0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-half_mm, half_mm, (n, 3))


def step_tip(diameter_mm: float, t_s: np.ndarray) -> np.ndarray:
    """The tip of the paper's spiral of that diameter, stepped at 1 s (first-order rise)."""
    helix = StepResponse().helix(PAPER_ACTUATORS[diameter_mm], t_s)
    return backbone(helix, np.array([1.0]))[:, 0]


# -- triangulation --------------------------------------------------------------------------


def test_exact_on_noise_free_projections_through_a_distorted_camera():
    side, iso = rig(17.0, iso_k1=-0.25)
    points = volume(500)
    result = triangulate(side, iso, side.project(points), iso.project(points))
    assert np.abs(result.tip_mm - points).max() < 1e-6
    assert np.nanmax(result.reprojection_error_px) < 1e-6
    assert result.valid.all() and not result.missing.any() and not result.behind_camera.any()
    assert result.reprojection_rms_px < 1e-6


@settings(max_examples=25, deadline=None)
@given(
    point=st.tuples(*[st.floats(-10.0, 10.0)] * 3),
    k1=st.floats(-0.3, 0.1),
    azimuth=st.floats(-1.2, -0.3),
)
def test_exact_for_any_point_and_iso_camera(point, k1, azimuth):
    side, _ = rig()
    iso = look_at(
        60 * np.array([math.cos(azimuth), math.sin(azimuth), 0.6]),
        [0, 0, 0],
        [0, 0, 1],
        focal_px=800,
        image_size=(640, 480),
    )
    iso = dataclasses.replace(iso, dist=np.array([k1, 0.02, 0.001, -0.001, 0.0]))
    p = np.array([point])
    result = triangulate(side, iso, side.project(p), iso.project(p))
    assert np.abs(result.tip_mm - p).max() < 1e-6


def test_distortion_is_not_ignored():
    """Triangulating a distorted camera's pixels as if it had none is off by far more."""
    side, iso = rig(17.0, iso_k1=-0.25)
    points = volume(200, seed=1)
    side_px, iso_px = side.project(points), iso.project(points)
    pinhole = dataclasses.replace(iso, dist=np.zeros(5))
    ignored = triangulate(side, pinhole, side_px, iso_px)
    assert np.abs(ignored.tip_mm - points).max() > 0.1
    assert np.abs(triangulate(side, iso, side_px, iso_px).tip_mm - points).max() < 1e-6


def test_noise_meets_the_maximum_likelihood_budget():
    """With σ px of noise per pixel axis, the error covariance is σ²(JᵀJ)⁻¹ and the
    reprojection RMS σ/√2 (4 measurements, 3 unknowns: one degree of freedom per frame)."""
    side, iso = rig(17.0)
    sigma, n = 0.3, 4000
    points = volume(n, seed=2, half_mm=8.0)
    rng = np.random.default_rng(3)
    side_px = side.project(points) + rng.normal(0, sigma, (n, 2))
    iso_px = iso.project(points) + rng.normal(0, sigma, (n, 2))
    result = triangulate(side, iso, side_px, iso_px)

    jacobians = []
    for camera in (side, iso):
        _, jac = cv2.projectPoints(points, camera.rvec, camera.t, camera.K, camera.dist)
        jacobians.append(jac[:, 3:6].reshape(n, 2, 3) @ camera.R)
    J = np.concatenate(jacobians, axis=1)
    expected = sigma**2 * np.trace(np.linalg.inv(J.transpose(0, 2, 1) @ J), axis1=1, axis2=2)
    squared = np.sum((result.tip_mm - points) ** 2, axis=1)
    assert np.mean(squared) == pytest.approx(np.mean(expected), rel=0.1)
    assert result.reprojection_rms_px == pytest.approx(sigma / math.sqrt(2), rel=0.05)
    # well inside the marker tracker's 3D budget of issue 3, 0.5 % of the diameter
    assert math.sqrt(np.mean(squared)) < 0.5 * 0.005 * 17.0


def test_missing_views_are_nan_and_do_not_touch_the_other_frames():
    side, iso = rig()
    points = volume(10, seed=4)
    side_px, iso_px = side.project(points), iso.project(points)
    side_px[2] = np.nan
    iso_px[5, 1] = np.nan
    result = triangulate(side, iso, side_px, iso_px)
    assert result.missing.tolist() == [i in (2, 5) for i in range(10)]
    assert np.isnan(result.tip_mm[[2, 5]]).all()
    assert np.isnan(result.reprojection_error_px[[2, 5]]).all()
    assert np.isnan(result.combined_error_px[[2, 5]]).all()
    keep = ~result.missing
    assert np.abs(result.tip_mm[keep] - points[keep]).max() < 1e-6
    assert not result.behind_camera.any()


def test_points_behind_the_cameras_are_flagged():
    """Pixels whose rays meet behind both cameras (OpenCV mirrors such points into the image)."""
    left = Camera(np.diag([800.0, 800, 1]), np.zeros(5), np.eye(3), [0, 0, 100], (640, 480))
    right = Camera(np.diag([800.0, 800, 1]), np.zeros(5), np.eye(3), [-40, 0, 100], (640, 480))
    behind = np.array([[5.0, 3.0, -150.0]])
    front = np.array([[5.0, 3.0, 20.0]])
    pixels = []
    for camera in (left, right):
        mirrored = cv2.projectPoints(behind, camera.rvec, camera.t, camera.K, camera.dist)[0]
        pixels.append(np.vstack([mirrored.reshape(1, 2), camera.project(front)]))
    result = triangulate(left, right, *pixels)
    assert result.behind_camera.tolist() == [True, False]
    assert not result.missing.any()
    assert np.isnan(result.tip_mm[0]).all()
    assert np.abs(result.tip_mm[1] - front[0]).max() < 1e-6
    assert result.valid.tolist() == [False, True]


def test_empty_tracks_and_bad_shapes():
    side, iso = rig()
    empty = triangulate(side, iso, np.zeros((0, 2)), np.zeros((0, 2)))
    assert empty.tip_mm.shape == (0, 3) and math.isnan(empty.reprojection_rms_px)
    with pytest.raises(ValueError, match=r"iso_px must have shape \(3, 2\), got \(2, 2\)"):
        triangulate(side, iso, np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"side_px must have shape \(N, 2\)"):
        triangulate(side, iso, np.zeros((3, 3)), np.zeros((3, 2)))


# -- the side-only fallback -----------------------------------------------------------------


@pytest.mark.parametrize("plane_y_mm", [0.0, 2.5, -4.0])
def test_side_only_is_exact_on_the_bending_plane(plane_y_mm):
    side, _ = rig()
    side = dataclasses.replace(side, dist=np.array([-0.2, 0.05, 0.0, 0.0, 0.0]))
    points = volume(300, seed=5)
    points[:, 1] = plane_y_mm
    px = side.project(points)
    px[7] = np.nan
    read = side_only(side, px, plane_y_mm=plane_y_mm)
    assert np.isnan(read[:, 1]).all()
    assert np.isnan(read[7]).all()
    keep = np.arange(300) != 7
    assert np.abs(read[keep][:, [0, 2]] - points[keep][:, [0, 2]]).max() < 1e-9


def test_side_only_off_the_plane_reads_the_parallax():
    """A tip 3 mm nearer the camera than the plane is read where its ray meets the plane."""
    side, _ = rig()
    tip = np.array([[4.0, -3.0, -2.0]])
    read = side_only(side, side.project(tip))[0]
    distance = -side.centre_mm[1]
    np.testing.assert_allclose(read[[0, 2]], tip[0, [0, 2]] * distance / (distance - 3.0))


def test_side_only_refuses_rays_that_miss_the_plane():
    side, _ = rig()
    behind = side_only(side, side.project(np.array([[0.0, 0.0, 0.0]])), plane_y_mm=-100.0)
    assert np.isnan(behind).all()


# -- sync -----------------------------------------------------------------------------------


def test_align_is_linear_interpolation_on_the_side_clock():
    t_iso = np.arange(20) / FPS
    track = np.column_stack([3.0 + 2.0 * t_iso, -1.0 + 5.0 * t_iso])
    t_side = np.arange(-3, 25) / FPS + 0.001
    offset = 0.0123
    aligned = align_to_reference(t_side, t_iso, track, offset)
    inside = (t_side >= offset) & (t_side <= t_iso[-1] + offset)
    tau = t_side[inside] - offset
    np.testing.assert_allclose(aligned[inside], np.column_stack([3 + 2 * tau, -1 + 5 * tau]))
    assert np.isnan(aligned[~inside]).all()


def test_align_leaves_nan_next_to_a_lost_iso_frame():
    t_iso = np.arange(6, dtype=float)
    track = np.column_stack([t_iso, 2 * t_iso])
    track[3] = np.nan
    aligned = align_to_reference([1.5, 2.0, 2.5, 3.5, 4.0, 5.0, 5.5], t_iso, track, 0.0)
    np.testing.assert_array_equal(aligned[:, 0], [1.5, 2.0, np.nan, np.nan, 4.0, 5.0, np.nan])


def test_align_refuses_bad_input():
    with pytest.raises(ValueError, match="t_other_s must be strictly increasing"):
        align_to_reference([0.0], [0.0, 0.0], np.zeros((2, 2)), 0.0)
    with pytest.raises(ValueError, match=r"other_px must have shape \(2, 2\)"):
        align_to_reference([0.0], [0.0, 1.0], np.zeros((3, 2)), 0.0)
    with pytest.raises(ValueError, match="offset_s must be finite"):
        align_to_reference([0.0], [0.0, 1.0], np.zeros((2, 2)), math.nan)


def two_views(diameter_mm: float, offset_s: float, seed: int, noise_px: float = 0.2):
    """Both views of one run: 11 s at 30 fps on the side clock, the iso video starting
    ``offset_s`` later, the tip projected through each camera with Gaussian pixel noise."""
    side, iso = rig(diameter_mm)
    rng = np.random.default_rng(seed)
    t_side = np.arange(round(11 * FPS) + 1) / FPS
    t_iso = np.arange(round((11 - offset_s) * FPS)) / FPS
    side_px = side.project(step_tip(diameter_mm, t_side)) + rng.normal(
        0, noise_px, (len(t_side), 2)
    )
    iso_px = iso.project(step_tip(diameter_mm, t_iso + offset_s))
    iso_px += rng.normal(0, noise_px, iso_px.shape)
    return t_side, side_px, t_iso, iso_px


@pytest.mark.parametrize("diameter_mm", sorted(PAPER_ACTUATORS))
@pytest.mark.parametrize("seed", range(4))
def test_a_left_out_iso_offset_is_estimated_within_one_frame(diameter_mm, seed):
    offset = 0.2 + (0.15 + 0.2 * seed) / FPS  # never on a frame boundary
    t_side, side_px, t_iso, iso_px = two_views(diameter_mm, offset, seed)
    estimate = estimate_offset(t_side, side_px, t_iso, iso_px)
    assert abs(estimate.offset_s - offset) < 1 / FPS
    assert abs(estimate.side_onset_s - 1.0) < 1 / FPS
    assert abs(estimate.iso_onset_s - (1.0 - offset)) < 1 / FPS


def test_offset_survives_lost_frames_and_more_noise():
    offset = 0.2 + 0.4 / FPS
    t_side, side_px, t_iso, iso_px = two_views(17.0, offset, seed=11, noise_px=0.3)
    rng = np.random.default_rng(12)
    side_px[rng.choice(len(side_px), 20, replace=False)] = np.nan
    iso_px[rng.choice(len(iso_px), 20, replace=False)] = np.nan
    estimate = estimate_offset(t_side, side_px, t_iso, iso_px)
    assert abs(estimate.offset_s - offset) < 1 / FPS


def test_offset_then_align_then_triangulate_recovers_the_tip():
    offset = 0.2 + 0.3 / FPS
    t_side, side_px, t_iso, iso_px = two_views(17.0, offset, seed=21, noise_px=0.0)
    estimate = estimate_offset(t_side, side_px, t_iso, iso_px)
    side, iso = rig(17.0)
    aligned = align_to_reference(t_side, t_iso, iso_px, estimate.offset_s)
    result = triangulate(side, iso, side_px, aligned)
    truth = step_tip(17.0, t_side)
    error = np.linalg.norm(result.tip_mm - truth, axis=1)[result.valid]
    outside = (t_side < estimate.offset_s) | (t_side > t_iso[-1] + estimate.offset_s)
    assert result.missing.tolist() == outside.tolist()
    # the onset estimate's fraction of a frame, times the tip's speed, is all that is left
    assert np.sqrt(np.mean(error**2)) < 0.005 * 17.0


def test_no_onset_names_the_view():
    t = np.arange(100) / FPS
    still = np.full((100, 2), 320.0) + np.random.default_rng(0).normal(0, 0.2, (100, 2))
    moving = still + np.where(t > 1.0, 30 * (t - 1.0), 0.0)[:, None]
    with pytest.raises(OnsetNotFoundError, match="no motion onset in the iso view"):
        estimate_offset(t, moving, t, still)


# -- quality gates --------------------------------------------------------------------------


def made(errors_px: list[float]) -> Triangulation:
    e = np.array(errors_px, dtype=float)
    lost = np.isnan(e)
    return Triangulation(
        tip_mm=np.where(lost[:, None], np.nan, 0.0) * np.ones((len(e), 3)),
        reprojection_error_px=np.stack([e, e], axis=1),
        combined_error_px=e,
        missing=lost,
        behind_camera=np.zeros(len(e), dtype=bool),
    )


def test_quality_passes_a_good_track():
    quality = assess(made([0.3, 0.4, 0.5]), lost_fraction=0.02)
    rms = math.sqrt((0.09 + 0.16 + 0.25) / 3)
    assert quality == Quality(
        reprojection_rms_px=pytest.approx(rms),
        lost_fraction=0.02,
        passed=True,
        reasons=[],
        gates=(
            Gate("reprojection_rms_px", pytest.approx(rms), 2.0),
            Gate("lost_fraction", 0.02, 0.05),
        ),
    )


def test_quality_gates_give_their_reasons():
    quality = assess(made([3.1, 3.1, np.nan]), lost_fraction=0.14)
    assert not quality.passed
    assert quality.reasons == [
        "reprojection RMS 3.1 px is over 2 px",
        "14 % of frames lost, more than 5 %",
    ]
    assert quality.to_dict() == {
        "reprojection_rms_px": pytest.approx(3.1),
        "lost_fraction": 0.14,
        "passed": False,
        "reasons": quality.reasons,
        "gates": [
            {
                "name": "reprojection_rms_px",
                "value": pytest.approx(3.1),
                "threshold": 2.0,
                "passed": False,
            },
            {"name": "lost_fraction", "value": 0.14, "threshold": 0.05, "passed": False},
        ],
    }


def test_quality_thresholds_are_parameters_and_strict():
    assert assess(made([2.0]), lost_fraction=0.05).passed
    quality = assess(
        made([1.2]), 0.05, rms_threshold_px=1.0, max_lost_fraction=0.025, rms_basis="fixed"
    )
    assert quality.reasons == [
        "reprojection RMS 1.2 px is over 1 px (fixed)",
        "5 % of frames lost, more than 2.5 %",
    ]
    nothing = assess(made([np.nan, np.nan]), lost_fraction=1.0)
    assert nothing.to_dict()["reprojection_rms_px"] is None
    assert nothing.reasons[0] == "no frame was triangulated"
    with pytest.raises(ValueError, match=r"lost_fraction must be in \[0, 1\]"):
        assess(made([1.0]), lost_fraction=1.5)


def test_more_gates_join_the_verdict():
    sanity = Gate("rest_tip_side_px", 80.0, 40.0, "side: the rig is off")
    quality = assess(made([0.3]), 0.0, more=[sanity])
    assert not quality.passed and quality.reasons == ["side: the rig is off"]
    assert quality.to_dict()["gates"][-1] == {
        "name": "rest_tip_side_px",
        "value": 80.0,
        "threshold": 40.0,
        "passed": False,
    }


@pytest.mark.parametrize(("method", "fraction"), [("marker", 0.08), ("markerless", 0.16)])
def test_the_reprojection_gate_is_a_share_of_the_strip_in_the_image(method, fraction):
    for strip_px in (25.0, 50.0, 100.0):
        assert rms_threshold_px(method, strip_px) == pytest.approx(fraction * strip_px)
    assert rms_threshold_px(method, 3.0) == 1.0  # the floor
    assert rms_threshold_px(method, math.nan) == 2.0  # no scale: the fixed gate
