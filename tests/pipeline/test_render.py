"""The renderer against its own ground truth: where the marker and the strip land, the noise."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.kinematics import Helix, backbone
from pipeline.mesh import strip_faces, strip_vertices
from pipeline.render import (
    MARKER_HSV,
    STRIP_SHADE,
    Rig,
    Style,
    ViewRenderer,
    _fill_faces,
    _strip_quads,
    clamp,
    motion_cameras,
    render_stations,
)
from pipeline.synthetic import PAPER_ACTUATORS, StepResponse

RESPONSE = StepResponse()
PLAIN = Style()
#: rest, and the last frame of the default 11 s run
TIMES = {"rest": 0.0, "final": 11.0}


def marker_centroid(image: np.ndarray) -> np.ndarray | None:
    """The marker's centre (u, v) px: HSV range, then moments of its redness (R − G).

    The HSV mask only finds the blob; its anti-aliased rim, partly outside the range, is
    taken back in by dilating it, and each pixel weighs by how red it is, which over a grey
    background is proportional to the marker's coverage of it.
    """
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, np.array(MARKER_HSV["hsv_low"]), np.array(MARKER_HSV["hsv_high"]))
    if not mask.any():
        return None
    mask = cv2.dilate(mask, np.ones((5, 5), np.uint8))
    redness = image[..., 2].astype(np.float32) - image[..., 1].astype(np.float32)
    m = cv2.moments(np.where(mask > 0, np.maximum(redness, 0), 0).astype(np.float32))
    return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])


def scene(diameter: float, style: Style = PLAIN, seed: int = 0):
    actuator = PAPER_ACTUATORS[diameter]
    cameras = motion_cameras(actuator, RESPONSE)
    helix = RESPONSE.helix(actuator, np.array(list(TIMES.values())))
    s = render_stations(helix)
    renderers = {n: ViewRenderer(c, actuator, s, style, seed=seed) for n, c in cameras.items()}
    return actuator, helix, renderers


@pytest.fixture(scope="module", params=sorted(PAPER_ACTUATORS))
def paper_scene(request):
    return scene(request.param)


@pytest.mark.parametrize("when", TIMES)
def test_marker_centroid_is_the_projected_tip(paper_scene, when):
    _, helix, renderers = paper_scene
    k = list(TIMES).index(when)
    tip = backbone(helix[k], np.array([1.0]))[0]
    for name, renderer in renderers.items():
        found = marker_centroid(renderer.frame(helix[k]))
        truth = renderer.camera.project(tip)[0]
        assert np.linalg.norm(found - truth) < 0.1, name


@settings(max_examples=15, deadline=None)
@given(
    rotation=st.floats(-np.pi, np.pi),
    height=st.floats(-4.0, 0.0),
    size=st.sampled_from([(640, 480), (1280, 720)]),
)
def test_marker_centroid_holds_anywhere_in_the_frame(rotation, height, size):
    actuator = PAPER_ACTUATORS[10.5]
    cameras = motion_cameras(actuator, RESPONSE, Rig(image_size=size))
    helix = Helix(
        actuator.inner_radius_mm, actuator.outer_radius_mm, 3.1, height, rotation, q=actuator.q
    )
    tip = backbone(helix, np.array([1.0]))[0]
    for camera in cameras.values():
        image = ViewRenderer(camera, actuator, render_stations(helix), Style()).frame(helix)
        assert image.shape == (size[1], size[0], 3)
        assert np.linalg.norm(marker_centroid(image) - camera.project(tip)[0]) < 0.1


def test_strip_is_dark_where_it_projects_and_the_background_light(paper_scene):
    _, helix, renderers = paper_scene
    # clear of the marker at s = 1 and of the clamp at s = 0; dense, so that a seam between
    # two faces, where the background would show through, cannot slip between samples
    s = np.linspace(0.05, 0.9, 2000)
    for k in range(helix.frames):
        points = backbone(helix[k], s)[0]
        for name, renderer in renderers.items():
            grey = cv2.cvtColor(renderer.frame(helix[k]), cv2.COLOR_BGR2GRAY)
            u, v = np.rint(renderer.camera.project(points)).astype(int).T
            assert grey[v, u].max() <= STRIP_SHADE[1] + 1, name
            centre = np.rint(renderer.camera.project(np.zeros((1, 3)))[0]).astype(int)
            assert grey[centre[1], centre[0]] < 100, f"{name}: the clamp"
            for corner in (grey[:20, :20], grey[:20, -20:], grey[-20:, :20], grey[-20:, -20:]):
                assert corner.min() > 170, name


def test_the_motion_stays_in_both_views():
    for diameter, actuator in PAPER_ACTUATORS.items():
        cameras = motion_cameras(actuator, StepResponse(voltage_v=3.0))
        helix = StepResponse(voltage_v=3.0).helix(actuator, np.linspace(0, 11, 34))
        points = backbone(helix, np.linspace(0, 1, 60)).reshape(-1, 3)
        for name, camera in cameras.items():
            px = camera.project(points)
            width, height = camera.image_size
            span = np.ptp(px, axis=0) / (width, height)
            assert 0.5 < span.max() < 0.65, (diameter, name)
            assert np.all((px > 20) & (px < (width - 20, height - 20))), (diameter, name)
    side, iso = cameras["side"], cameras["iso"]
    np.testing.assert_allclose(side.R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    assert side.dist.tolist() == [0.0] * 5 and iso.dist[0] == -0.05
    axis = iso.R[2]  # the iso camera looks down at 35°, from +x and -y
    assert np.degrees(np.arcsin(-axis[2])) == pytest.approx(35.0)
    assert axis[0] < 0 and axis[1] > 0


def test_same_seed_same_frames_other_seed_other_noise():
    style = Style(noise_sigma=3.0, blur_sigma_px=0.7)
    _, helix, first = scene(17.0, style, seed=5)
    _, _, again = scene(17.0, style, seed=5)
    _, _, other = scene(17.0, style, seed=6)
    for name in first:
        # frames depend on their number, not on the order they are drawn in
        a = [first[name].frame(helix[k], k) for k in (0, 1)]
        b = [again[name].frame(helix[k], k) for k in (1, 0)][::-1]
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        assert not np.array_equal(a[0], other[name].frame(helix[0], 0))


@pytest.mark.parametrize("sigma", [1.5, 3.0, 6.0])
def test_noise_sigma_is_the_option(sigma):
    _, helix, clean = scene(8.5)
    _, _, noisy = scene(8.5, Style(noise_sigma=sigma))
    renderer = noisy["side"]
    base = clean["side"].frame(helix[0], 0).astype(float)
    diffs = [renderer.frame(helix[0], k).astype(float) - base for k in (0, 1)]
    # a patch of plain background, well below the flat spiral
    patches = [d[380:470, 20:300] for d in diffs]
    for patch in patches:
        assert np.std(patch) == pytest.approx(np.hypot(sigma, 1 / np.sqrt(12)), rel=0.05)
        assert abs(np.mean(patch)) < 0.1
    # fresh noise in each frame
    assert abs(np.corrcoef(patches[0].ravel(), patches[1].ravel())[0, 1]) < 0.02


def test_hidden_frames_have_no_marker():
    _, helix, renderers = scene(10.5)
    frames = list(renderers["iso"].frames(helix, hidden=[1]))
    assert marker_centroid(frames[0]) is not None and marker_centroid(frames[1]) is None


def test_faces_are_filled_with_their_true_area_at_subpixel_positions():
    rng = np.random.default_rng(3)
    bias = []
    for _ in range(60):
        angle, (w, h), centre = rng.uniform(0, np.pi), rng.uniform(2, 12, 2), rng.uniform(15, 25, 2)
        turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
        square = (centre + corners @ turn.T)[None]
        grey = np.full((40, 40), 200.0, np.float32)
        _fill_faces(grey, square, np.array([40.0]), np.ones((1, 4), bool))
        cover = (200.0 - grey) / 160.0
        # how far the filled edge lies outside the true one, on average, px
        bias.append((cover.sum() - w * h) / (2 * (w + h)))
        v, u = np.mgrid[:40, :40]
        centroid = np.array([(cover * u).sum(), (cover * v).sum()]) / cover.sum()
        # each edge is placed to the nearest supersampled pixel, a quarter of a pixel
        np.testing.assert_allclose(centroid, centre, atol=0.125)
    assert abs(np.mean(bias)) < 0.02 and np.max(np.abs(bias)) < 0.125


def test_a_face_thinner_than_a_supersampled_pixel_still_shows():
    grey = np.full((20, 20), 200.0, np.float32)
    sliver = np.array([[[5.0, 10.0], [15.0, 10.0], [15.0, 10.05], [5.0, 10.05]]])
    _fill_faces(grey, sliver, np.array([40.0]), np.ones((1, 4), bool))
    cover = (200.0 - grey) / 160.0
    # drawn as a line one supersampled pixel wide: 10 px long, a quarter of a pixel
    assert cover.sum() == pytest.approx(10 * 0.25, rel=0.15)


def test_faces_wind_outward():
    actuator = PAPER_ACTUATORS[17.0]
    helix = RESPONSE.helix(actuator, np.array([3.0]))
    s = render_stations(helix)
    vertices = strip_vertices(helix, s, actuator.width_mm, actuator.thickness_mm)[0]
    # each quad is two of the mesh's triangles, whose winding is outward
    quads = _strip_quads(len(s))
    a, b, c, d = (vertices[quads[:, k]] for k in range(4))
    quad_normal = np.cross(c - a, d - b)
    tri = vertices[strip_faces(len(s))]
    tri_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).reshape(-1, 2, 3)
    assert np.all(np.einsum("qk,qtk->qt", quad_normal, tri_normal) > 0)
    post, faces = clamp(actuator)
    a, b, c, d = (post[faces[:, k]] for k in range(4))
    centre = post[faces].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", np.cross(c - a, d - b), centre) > 0)
