"""The footage conditions against what each claims to do to the image, and to the truth."""

import cv2
import numpy as np
import pytest

from pipeline.footage import (
    BLUR_STEP_PX,
    MAX_SUBFRAMES,
    NAMES,
    Conditions,
    bench_point,
    exposure_offsets,
    lay_bench,
    shadow_on_bench,
)
from pipeline.kinematics import backbone
from pipeline.render import (
    LIGHT,
    MARKER_BGR,
    MARKER_HSV,
    STRIP_SHADE,
    Rig,
    Style,
    ViewRenderer,
    background,
    motion_cameras,
    motion_envelope,
    render_stations,
    tip_path,
)
from pipeline.synthetic import PAPER_ACTUATORS, StepResponse
from tests.pipeline.test_render import marker_centroid

ACTUATOR = PAPER_ACTUATORS[17.0]
RESPONSE = StepResponse(voltage_v=3.0)
SIZE = (320, 240)
FPS = 30.0
#: rest, just after the onset (fastest), and nearly settled
REST, MOVING, LATE = 0.0, 1.0 + 1 / FPS, 8.0


@pytest.fixture(scope="module")
def rig():
    cameras = motion_cameras(ACTUATOR, RESPONSE, Rig(image_size=SIZE))
    s = render_stations(RESPONSE.helix(ACTUATOR, np.linspace(0.0, 11.0, 34)))
    return cameras, s


def bench_for(conditions, cameras, seed=0):
    envelope, path = motion_envelope(ACTUATOR, RESPONSE), tip_path(ACTUATOR, RESPONSE)
    return lay_bench(conditions, ACTUATOR, envelope, path, cameras, seed)


def renderers(rig, conditions, *, marker=True, seed=0):
    cameras, s = rig
    bench = bench_for(conditions, cameras, seed) if conditions.on_bench else None
    style = Style(marker=marker)
    return {
        name: ViewRenderer(
            camera, ACTUATOR, s, style, seed, conditions=conditions, bench=bench, fps=FPS
        )
        for name, camera in cameras.items()
    }


def shot(renderer, t_s):
    """The frame at ``t_s`` (exposed as the renderer's conditions say)."""
    return next(renderer.exposed_frames(RESPONSE, np.array([t_s])))


def marker_mask(image):
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    return cv2.inRange(hsv, np.array(MARKER_HSV["hsv_low"]), np.array(MARKER_HSV["hsv_high"])) > 0


def grey(image):
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float64)


def bare(renderer, t_s):
    """Where a plain render at ``t_s`` shows nothing but the backdrop: no strip, no clamp."""
    backdrop = np.rint(background(renderer.camera, renderer.seed))
    return grey(shot(renderer, t_s)) == backdrop


def tip_px(camera, t_s):
    tip = backbone(RESPONSE.helix(ACTUATOR, np.atleast_1d(t_s)), np.array([1.0]))[:, 0]
    return camera.project(tip)


# -- the red lead ----------------------------------------------------------------------------


def test_the_red_lead_is_marker_coloured_static_and_behind_the_tips_path_in_both_views(rig):
    views = renderers(rig, Conditions(red_lead=True), marker=False)
    plain = renderers(rig, Conditions(), marker=False)
    for name, renderer in views.items():
        rest, late = shot(renderer, REST), shot(renderer, LATE)
        lead_rest, lead_late = marker_mask(rest), marker_mask(late)
        assert lead_rest.sum() > 300, name  # in view, and of the marker's colour
        # it does not move: wherever the strip is in neither frame, it is the same
        free = bare(plain[name], REST) & bare(plain[name], LATE)
        assert np.array_equal(lead_rest[free], lead_late[free]), name
        assert np.sum(lead_rest & free) > 0.8 * lead_rest.sum(), name
        # near the tip's path in the image: a whole-frame search finds it there
        path = tip_px(renderer.camera, RESPONSE.onset_s + np.linspace(0, 6, 40))
        rows, cols = np.nonzero(lead_rest)
        gap = np.min(np.hypot(cols[:, None] - path[:, 0], rows[:, None] - path[:, 1]))
        assert gap < 0.1 * SIZE[0], name
        # and without it there is nothing of the marker's colour but the marker
        assert not marker_mask(shot(renderers(rig, Conditions(), marker=False)[name], REST)).any()


def test_the_marker_is_drawn_over_the_lead(rig):
    views = renderers(rig, Conditions(red_lead=True, clutter=True))
    for renderer in views.values():
        for t in np.linspace(REST, LATE, 12):
            u, v = np.rint(tip_px(renderer.camera, t)[0]).astype(int)
            np.testing.assert_allclose(shot(renderer, t)[v, u], MARKER_BGR, atol=2)


# -- the cluttered bench ---------------------------------------------------------------------


def colour_class(bgr):
    """0 mat green, 1 blue, 2 yellow, 3 dark, 4 light grey (lines, ruler, bare bench)."""
    b, g, r = (bgr[..., k].astype(int) for k in range(3))
    return np.select(
        [(g > r + 30) & (g > b + 20), b > r + 50, (r > b + 80) & (g > b + 80), g < 70],
        [0, 1, 2, 3],
        4,
    )


def test_the_cluttered_bench_is_one_object_seen_by_both_cameras(rig):
    cameras, _ = rig
    views = renderers(rig, Conditions(clutter=True), marker=False)
    bench = views["side"].bench
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-25, 25, (4000, 2)), np.full(4000, bench.z_mm)])
    images = {name: shot(r, REST) for name, r in views.items()}
    clean = {name: grey(shot(r, REST)) for name, r in renderers(rig, Conditions()).items()}
    labels, seen = {}, np.ones(len(points), bool)
    for name, camera in cameras.items():
        px = camera.project(points)
        inside = np.all((px >= 2) & (px < np.array(SIZE) - 3), axis=1)
        u, v = np.rint(np.where(inside[:, None], px, 0)).astype(int).T
        # seen where the strip and clamp do not cover the bench, and away from any edge on
        # the bench: the 3x3 neighbourhood is one class
        patch = np.stack([images[name][v + dv, u + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)])
        classes = colour_class(patch)
        uniform = np.all(classes == classes[4], axis=0)
        seen &= inside & uniform & (clean[name][v, u] > 120)
        labels[name] = classes[4]
    assert seen.sum() > 300
    agree = labels["side"][seen] == labels["iso"][seen]
    assert agree.mean() > 0.97
    # and what they agree on is what lies there: the texel under each point
    texel = np.floor((points[:, :2] - bench.origin_mm) / bench.texel_mm).astype(int)
    alpha = bench.texture[texel[:, 1], texel[:, 0], 3:].astype(float) / 255
    colour = bench.texture[texel[:, 1], texel[:, 0], :3] / np.maximum(alpha, 1e-3)
    under = colour_class(np.where(alpha > 0.5, colour, 210.0))
    assert np.mean(under[seen] == labels["iso"][seen]) > 0.95
    found = set(labels["iso"][seen].tolist())
    assert {0, 4} <= found and len(found) >= 3  # the mat, its lines, and cables


def test_the_cluttered_bench_has_no_marker_colour_and_stays_put(rig):
    views = renderers(rig, Conditions(clutter=True), marker=False)
    plain = renderers(rig, Conditions(), marker=False)
    for name, renderer in views.items():
        rest, late = shot(renderer, REST), shot(renderer, LATE)
        assert not marker_mask(rest).any() and not marker_mask(late).any(), name
        # the bench differs from the plain backdrop over most of the frame
        assert np.mean(np.abs(grey(rest) - grey(shot(plain[name], REST))) > 10) > 0.3
        # where the strip is in neither frame, the two are the same
        free = bare(plain[name], REST) & bare(plain[name], LATE)
        assert np.array_equal(rest[free], late[free]), name


def test_a_bench_point_is_where_its_pixel_looks(rig):
    cameras, _ = rig
    rng = np.random.default_rng(2)
    points = np.column_stack([rng.uniform(-10, 10, (50, 2)), np.full(50, -6.0)])
    for camera in cameras.values():
        back = bench_point(camera, camera.project(points), -6.0)
        np.testing.assert_allclose(back, points[:, :2], atol=1e-6)
    # a ray that goes up never meets the bench
    side = cameras["side"]
    assert np.all(np.isnan(bench_point(side, np.array([[160.0, 5.0]]), -6.0)))


# -- the drop shadow -------------------------------------------------------------------------


def shadow_of(rig, t_s):
    """How much the shadow darkens each pixel of each view at ``t_s``, grey levels."""
    shaded = renderers(rig, Conditions(shadow=True), marker=False)
    plain = renderers(rig, Conditions(), marker=False)
    return {name: grey(shot(plain[name], t_s)) - grey(shot(r, t_s)) for name, r in shaded.items()}


def test_the_shadow_is_soft_darkens_only_the_bench_and_moves_with_the_strip(rig):
    cameras, _ = rig
    bench = bench_for(Conditions(shadow=True), cameras)
    rest, late = shadow_of(rig, REST), shadow_of(rig, LATE)
    for name, camera in cameras.items():
        for when, dark in ((REST, rest[name]), (LATE, late[name])):
            assert dark.min() >= -1 and dark.max() > 30, name  # it only darkens, visibly
            # soft: a penumbra of partial darkening around the core
            assert np.sum((dark > 3) & (dark < 0.5 * dark.max())) > 0.3 * np.sum(dark > 3)
            # where the strip's backbone is cast along the light onto the bench
            points = backbone(RESPONSE.helix(ACTUATOR, np.array([when])), np.linspace(0, 1, 200))
            cast = camera.project(shadow_on_bench(points[0], bench.z_mm, LIGHT))
            v, u = np.nonzero(dark > 5)
            centroid = np.array([u.mean(), v.mean()])
            assert np.linalg.norm(centroid - np.nanmean(cast, axis=0)) < 0.08 * SIZE[0], name
        # the side camera sees no bench above its horizon, where nothing darkens
        if name == "side":
            assert np.abs(rest[name][: SIZE[1] // 3]).max() <= 1
        moved = np.linalg.norm(
            np.subtract(*[np.argwhere(d > 5).mean(axis=0) for d in (rest[name], late[name])])
        )
        assert moved > 5, name


# -- motion blur -----------------------------------------------------------------------------


def second_moments(image):
    """Centroid (u, v) and covariance (2, 2) of the marker's redness."""
    mask = cv2.dilate(marker_mask(image).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    red = np.where(mask, np.maximum(image[..., 2].astype(float) - image[..., 1], 0), 0)
    v, u = np.mgrid[: red.shape[0], : red.shape[1]]
    w = red / red.sum()
    centre = np.array([(w * u).sum(), (w * v).sum()])
    du, dv = u - centre[0], v - centre[1]
    cov = np.array([[(w * du * du).sum(), (w * du * dv).sum()], [0, (w * dv * dv).sum()]])
    cov[1, 0] = cov[0, 1]
    return centre, cov


def test_motion_blur_smears_the_marker_along_its_motion_and_keeps_its_centre(rig):
    shutter = 1 / 60
    blurred = renderers(rig, Conditions(shutter_s=shutter))
    sharp = renderers(rig, Conditions())
    t = MOVING + 2 / FPS
    for name, renderer in blurred.items():
        ends = tip_px(renderer.camera, [t - shutter / 2, t + shutter / 2])
        travel = ends[1] - ends[0]
        length = float(np.linalg.norm(travel))
        assert length > 1.0, name  # the test needs a marker that moves
        along = travel / length
        across = np.array([-along[1], along[0]])
        centre, cov = second_moments(shot(renderer, t))
        centre0, cov0 = second_moments(shot(sharp[name], t))
        # a disc swept over `length` adds length²/12 to its variance along the motion
        widened = along @ (cov - cov0) @ along
        assert widened == pytest.approx(length**2 / 12, rel=0.3), name
        assert abs(across @ (cov - cov0) @ across) < 0.1 * length**2 / 12 + 0.05, name
        # the centroid is the tip's mean over the exposure, the projected tip to ~0.01 px
        assert np.linalg.norm(centre - tip_px(renderer.camera, t)[0]) < 0.05, name
        assert np.linalg.norm(centre - centre0) < 0.05, name


def test_a_still_frame_has_one_sub_frame_and_looks_as_without_a_shutter(rig):
    offsets = exposure_offsets(1 / 60, np.array([0.0, 0.4, 9.5, 1e6]) * BLUR_STEP_PX)
    assert [len(o) for o in offsets] == [1, 1, 10, MAX_SUBFRAMES]
    np.testing.assert_allclose(offsets[2], (np.arange(10) + 0.5) / 600 - 1 / 120)
    blurred = renderers(rig, Conditions(shutter_s=1 / 60))
    clean = renderers(rig, Conditions())
    for name in blurred:
        # the conditions' colour path rounds once, the plain path twice
        difference = shot(blurred[name], REST).astype(int) - shot(clean[name], REST)
        assert np.abs(difference).max() <= 1, name


# -- mains flicker ---------------------------------------------------------------------------


def test_flicker_bands_vary_across_rows_and_frames_and_average_out(rig):
    flicker = Conditions(flicker_hz=100.0, flicker_depth=0.06)
    lit = renderers(rig, flicker, marker=False)["iso"]
    steady = renderers(rig, Conditions(), marker=False)["iso"]
    base = grey(steady.frame(RESPONSE.helix(ACTUATOR, np.array([REST])), 0))
    helix = RESPONSE.helix(ACTUATOR, np.zeros(30))
    gains = []
    for k in range(30):
        image = grey(lit.frame(helix[k], k))
        # the backdrop's columns left of the actuator, row by row
        gains.append(np.mean(image[:, :40], axis=1) / np.mean(base[:, :40], axis=1))
    gains = np.array(gains)
    # bands across the rows: 100 Hz over a frame read out in 1/30 s is 3.3 periods
    assert 0.05 < np.ptp(gains[0]) / 2 < 0.07
    rows_per_period = SIZE[1] * FPS / 100.0
    spectrum = np.abs(np.fft.rfft(gains[0] - gains[0].mean()))
    assert np.argmax(spectrum) == round(SIZE[1] / rows_per_period)
    # they move from frame to frame (a third of a period each) and average out
    assert np.ptp(gains[:, SIZE[1] // 2]) > 0.08
    np.testing.assert_allclose(gains.mean(axis=0), 1.0, atol=0.01)


@pytest.mark.parametrize(("hz", "kept"), [(100.0, abs(np.sinc(100 / 60))), (120.0, 0.0)])
def test_a_shutter_averages_the_flicker_as_a_camera_does_still_or_moving(rig, hz, kept):
    conditions = Conditions(shutter_s=1 / 60, flicker_hz=hz, flicker_depth=0.3)
    lit = renderers(rig, conditions, marker=False)["iso"]
    steady = renderers(rig, Conditions(shutter_s=1 / 60), marker=False)["iso"]
    for t in (REST, MOVING):  # one sub-frame at rest, several while the strip moves
        ratio = [
            np.mean(grey(shot(lit, t + k / FPS))[:, :40], axis=1)
            / np.mean(grey(shot(steady, t + k / FPS))[:, :40], axis=1)
            for k in range(4)
        ]
        amplitude = max(np.ptp(r) / 2 for r in ratio)
        assert amplitude == pytest.approx(0.3 * kept, abs=0.004), t


# -- the shiny strip -------------------------------------------------------------------------


def test_a_shiny_strip_has_highlights_that_move_as_it_turns(rig):
    shiny = renderers(rig, Conditions(specular=True), marker=False)
    matt = renderers(rig, Conditions(), marker=False)
    for name in shiny:
        brightest = []
        for t in (REST, 1.5, 2.5, LATE):
            image, plain = grey(shot(shiny[name], t)), grey(shot(matt[name], t))
            strip = plain <= STRIP_SHADE[1] + 1
            assert plain[strip].max() <= STRIP_SHADE[1] + 1
            lit = np.where(strip, image, 0)
            brightest.append((lit.max(), np.unravel_index(np.argmax(lit), lit.shape)))
            # the highlights are on the strip: off it (and its anti-aliased rim), nothing
            # changes but the rounding
            covered = (~bare(matt[name], t)).astype(np.uint8)
            off = ~cv2.dilate(covered, np.ones((3, 3), np.uint8)).astype(bool)
            assert off.mean() > 0.5 and np.abs(image - plain)[off].max() <= 1
        peaks = [b for b, _ in brightest]
        assert max(peaks) > STRIP_SHADE[1] + 60, name
        assert np.ptp(peaks) > 20, name  # brighter in some poses than in others
        assert len({where for _, where in brightest}) == len(brightest), name


# -- all of them -----------------------------------------------------------------------------


def test_without_the_lead_the_marker_is_the_only_thing_of_its_colour_and_stays_at_the_truth(rig):
    # the rest do not move the truth: a whole-frame search finds the tip as on clean footage,
    # to what its anti-aliased rim over a coloured bench (not grey) and flicker's gradient
    # across it leave (about 0.1 px)
    conditions = Conditions(clutter=True, shadow=True, flicker_hz=100.0, specular=True)
    times = np.array([REST, MOVING, 1.6, 2.5, LATE])
    for name, renderer in renderers(rig, conditions).items():
        found = np.array([marker_centroid(f) for f in renderer.exposed_frames(RESPONSE, times)])
        error = np.linalg.norm(found - tip_px(renderer.camera, times), axis=1)
        assert error.max() < 0.2, name


def test_all_conditions_together_are_deterministic_for_a_seed(rig):
    everything = Conditions.named(NAMES)
    first = renderers(rig, everything, seed=4)
    again = renderers(rig, everything, seed=4)
    other = renderers(rig, everything, seed=5)
    for name in first:
        a = list(first[name].exposed_frames(RESPONSE, np.array([REST, MOVING])))
        b = list(again[name].exposed_frames(RESPONSE, np.array([REST, MOVING])))
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        assert not np.array_equal(a[0], shot(other[name], REST))
        # the marker stays at the truth at rest, under everything
        u, v = np.rint(tip_px(first[name].camera, REST)[0]).astype(int)
        assert marker_mask(a[0])[v, u]


def test_conditions_are_checked_and_named():
    assert Conditions().names == () and not Conditions().on_bench
    every = Conditions.named(NAMES, shutter_s=0.01, flicker_hz=120.0)
    assert every.names == NAMES and every.shutter_s == 0.01 and every.flicker_hz == 120.0
    assert every.to_dict()["names"] == list(NAMES)
    with pytest.raises(ValueError, match="unknown conditions smoke"):
        Conditions.named(["smoke"])
    with pytest.raises(ValueError, match="shutter_s must be"):
        Conditions(shutter_s=-1.0)
    with pytest.raises(ValueError, match="flicker_depth must be"):
        Conditions(flicker_depth=1.5)


def test_a_bench_condition_needs_a_bench(rig):
    cameras, s = rig
    with pytest.raises(ValueError, match="shadow need a bench"):
        ViewRenderer(cameras["side"], ACTUATOR, s, Style(), conditions=Conditions(shadow=True))
