"""Placing the rig: the base frame from clicked points, against the true pose of the cameras."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pipeline.actuator import Actuator
from pipeline.calibration import rebase_cameras
from pipeline.kinematics import backbone
from pipeline.model import rest_helix
from pipeline.render import place_cameras
from pipeline.rig import (
    BaseFrame,
    base_frame_from_points,
    check_common_view,
    rest_tip_mm,
)

ACTUATOR = Actuator(outer_diameter_mm=17.0, width_mm=1.0)
#: the synthetic rig's cameras, in the base frame
BASE = place_cameras(np.array([[-8.5, -8.5, -6.0], [8.5, 8.5, 1.0]]))


def in_world(frame: BaseFrame, cameras=BASE) -> dict:
    """The cameras in a world where the base frame stands at ``frame``: X_world = R·X + t."""
    return rebase_cameras(cameras, frame.R.T, -frame.R.T @ frame.t_mm)


def clicks(actuator: Actuator = ACTUATOR, cameras=BASE, plane: float | None = None) -> dict:
    """Where each base-frame camera sees the clamp centre, the rest tip (and, with ``plane``,
    the rest backbone at that arc fraction)."""
    points = [np.zeros(3), rest_tip_mm(actuator)]
    if plane is not None:
        points.append(backbone(rest_helix(actuator), np.array([plane]))[0, 0])
    names = ("clamp", "tip", "plane")
    return {
        view: {n: p.tolist() for n, p in zip(names, camera.project(np.array(points)), strict=False)}
        for view, camera in cameras.items()
    }


SOMEWHERE = BaseFrame(
    R=Rotation.from_euler("zyx", [35, -20, 110], degrees=True).as_matrix(),
    t_mm=[12.0, -40.0, 230.0],
)


def test_a_base_frame_places_cameras_of_another_world_where_they_were():
    placed = SOMEWHERE.place(in_world(SOMEWHERE))
    for name, camera in BASE.items():
        np.testing.assert_allclose(placed[name].R, camera.R, atol=1e-12)
        np.testing.assert_allclose(placed[name].t, camera.t, atol=1e-9)
    assert BaseFrame.from_dict(SOMEWHERE.to_dict()).to_dict() == SOMEWHERE.to_dict()


@pytest.mark.parametrize("up", ["side", "plane"])
def test_clicked_clamp_and_rest_tip_give_the_true_base_frame(up):
    frame = base_frame_from_points(
        in_world(SOMEWHERE),
        clicks(plane=0.6 if up == "plane" else None),
        rest_tip_mm(ACTUATOR),
        up=up,
    )
    np.testing.assert_allclose(frame.R, SOMEWHERE.R, atol=1e-9)
    np.testing.assert_allclose(frame.t_mm, SOMEWHERE.t_mm, atol=1e-7)


def test_a_spiral_of_a_fractional_turn_count_turns_x_by_its_tip_azimuth():
    actuator = dataclasses.replace(ACTUATOR, coils=2.75)
    assert abs(rest_tip_mm(actuator)[1]) > 1  # the tip rests off +x
    frame = base_frame_from_points(in_world(SOMEWHERE), clicks(actuator), rest_tip_mm(actuator))
    np.testing.assert_allclose(frame.R, SOMEWHERE.R, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.floats(-0.5, 0.5), min_size=8, max_size=8),
    st.lists(st.floats(-180, 180), min_size=3, max_size=3),
)
def test_half_pixel_clicks_place_the_rest_tip_within_half_a_percent_of_the_diameter(noise, angles):
    frame = BaseFrame(
        R=Rotation.from_euler("zyx", angles, degrees=True).as_matrix(), t_mm=[5, 6, 7]
    )
    clicked = clicks()
    shifts = iter(np.reshape(noise, (4, 2)))
    for view in ("side", "iso"):
        for name in ("clamp", "tip"):
            clicked[view][name] = (np.array(clicked[view][name]) + next(shifts)).tolist()
    found = base_frame_from_points(in_world(frame), clicked, rest_tip_mm(ACTUATOR))
    # the true rest tip, in the base frame the clicks gave
    tip_world = frame.R @ rest_tip_mm(ACTUATOR) + frame.t_mm
    tip = found.R.T @ (tip_world - found.t_mm)
    assert np.linalg.norm(tip - rest_tip_mm(ACTUATOR)) <= 0.005 * ACTUATOR.outer_diameter_mm
    assert np.linalg.norm(found.t_mm - frame.t_mm) <= 0.005 * ACTUATOR.outer_diameter_mm


def refusal(points: dict, up: str = "side", cameras=None, actuator=ACTUATOR) -> str:
    with pytest.raises(ValueError) as caught:
        base_frame_from_points(cameras or in_world(SOMEWHERE), points, rest_tip_mm(actuator), up)
    return str(caught.value)


def test_a_click_outside_its_image_is_refused_naming_it():
    points = clicks()
    points["iso"]["tip"] = [700.0, 20.0]
    assert refusal(points).startswith(
        "base_points_px.iso.tip: [700, 20] px is outside the iso image (640 × 480 px)"
    )


def test_clicks_of_two_different_points_are_refused_with_their_reprojection_errors():
    points = clicks()
    points["iso"]["tip"] = [points["iso"]["tip"][0], points["iso"]["tip"][1] + 120]
    message = refusal(points)
    assert message.startswith(
        "base_points_px.side.tip and base_points_px.iso.tip are not clicks of one point"
    )
    assert "more than 25 px" in message


def test_rays_that_meet_behind_a_camera_are_refused():
    # the iso camera turned half round about its y axis: it looks away from the actuator
    turn = np.diag([-1.0, 1.0, -1.0])
    away = dataclasses.replace(BASE["iso"], R=turn @ BASE["iso"].R, t=turn @ BASE["iso"].t)
    message = refusal(clicks(), cameras={"side": BASE["side"], "iso": away})
    assert message.startswith("base_points_px.side.clamp and base_points_px.iso.clamp: ")
    assert "meet behind a camera or not at all" in message


def test_clamp_and_tip_at_one_point_are_refused():
    points = clicks()
    for view in points:
        points[view]["tip"] = [points[view]["clamp"][0] + 0.01, points[view]["clamp"][1]]
    assert "triangulate to one point" in refusal(points)


def test_a_tip_further_than_the_actuator_reaches_is_refused_with_both_distances():
    # cameras calibrated in cm: every distance a tenth of what it is
    centimetres = {
        name: dataclasses.replace(camera, t=camera.t / 10) for name, camera in BASE.items()
    }
    message = refusal(clicks(cameras=BASE), cameras=centimetres)
    assert "are 0.8 mm apart, but the actuator's geometry rests its tip 8 mm from" in message
    assert "another unit than mm" in message


def test_a_tip_along_the_side_cameras_image_up_is_refused():
    # a base frame whose x is the side camera's up: the rest tip straight above the clamp
    # a strip stood on its edge: x along the world's z, the side camera's up
    upright = BaseFrame(R=Rotation.from_euler("y", -90, degrees=True).as_matrix(), t_mm=[0, 0, -5])
    message = refusal(clicks(cameras=upright.place(BASE)), cameras=BASE)
    assert "lie along the side camera's image-up" in message and "up = plane" in message


def test_a_plane_point_on_the_clamp_tip_line_is_refused():
    points = clicks(plane=0.0)
    for view in points:
        clamp, tip = np.array(points[view]["clamp"]), np.array(points[view]["tip"])
        points[view]["plane"] = ((clamp + tip) / 2).tolist()
    message = refusal(points, up="plane")
    assert message.startswith("base_points_px.side.plane and base_points_px.iso.plane")
    assert "from the line through the clamp and the tip" in message


def test_a_base_frame_must_be_a_rotation():
    with pytest.raises(ValueError, match="must be a rotation"):
        BaseFrame(R=np.diag([1.0, 1.0, -1.0]), t_mm=[0, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        BaseFrame(R=np.eye(3), t_mm=[0, 0])


def test_two_cameras_see_something_in_common_in_any_world_or_are_refused():
    from pipeline.camera import CalibrationError, look_at

    def camera(eye, target):
        return look_at(eye, target, [0, 0, 1], focal_px=900, image_size=(640, 480))

    # side by side, their lines of sight diverging by 2°: closest behind both, views overlap
    left = camera([-30, -150, 0], [-30 - 150 * np.tan(np.radians(1)), 0, 0])
    right = camera([30, -150, 0], [30 + 150 * np.tan(np.radians(1)), 0, 0])
    check_common_view(left, right)
    check_common_view(camera([0, -150, 0], [0, 0, 0]), camera([0, 150, 0], [0, 0, 0]))
    check_common_view(*(in_world(SOMEWHERE)[name] for name in ("side", "iso")))
    with pytest.raises(CalibrationError, match="see nothing in common"):
        check_common_view(camera([0, -150, 0], [0, 0, 0]), camera([0, -160, 0], [0, -300, 0]))
