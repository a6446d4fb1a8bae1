"""Tip tracking on real encoded clips whose tip path is known to sub-pixel precision.

The clips are made here, not by the synthetic renderer: a light, mildly textured background, a
dark strip curving from a clamp to the tip, and at the tip either a red dot (marker) or a
textured disc that turns as it goes (markerless), moving along a smooth path at sub-pixel
positions; and, for markerless tracking, the plain end of a dark strip that rests, then moves
and turns, its tip the middle of its end edge. Dot, disc and strip end are anti-aliased by
supersampling their coverage of each pixel, so the truth is exact; they are then written
through OpenCV's MPEG-4 encoder and decoded again.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.tolerances import TOL
from pipeline.tracking import (
    PROGRESS_EVERY,
    MarkerTracker,
    Track,
    interpolate_gaps,
    track_marker,
    track_markerless,
)
from services.media.video import read_frames, write_video

WIDTH, HEIGHT, FPS, FRAMES = 640, 480, 30.0, 90
# red wraps through hue 0: this range takes in hue 170–179 as well as 0–10
RED_LOW, RED_HIGH = (170, 120, 80), (10, 255, 255)
RED_BGR = (40.0, 40.0, 210.0)
HIDDEN = range(40, 50)
SUPERSAMPLING = 8


def tip_path(frames: int = FRAMES, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """(frames, 2) px: a smooth Lissajous path, up to 6 px per frame at 640×480."""
    t = np.arange(frames) / FPS
    u = width * (0.62 + 0.14 * np.sin(2 * np.pi * t / 3.0))
    v = height * (0.5 + 0.14 * np.sin(2 * np.pi * t / 2.2 + 0.4))
    return np.stack([u, v], axis=1)


def background(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    texture = cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), 3)
    texture *= 6 / texture.std()
    return np.repeat((200 + texture)[:, :, None], 3, axis=2)


def draw_strip(image: np.ndarray, tip: np.ndarray) -> None:
    height, width = image.shape[:2]
    clamp = np.array([0.25 * width, 0.5 * height])
    bend = (clamp + tip) / 2 + (0.0, -40.0)
    s = np.linspace(0, 1, 40)[:, None]
    points = (1 - s) ** 2 * clamp + 2 * s * (1 - s) * bend + s**2 * tip
    fixed = np.round(points * 16).astype(np.int32)  # 4 fractional bits
    cv2.polylines(image, [fixed], False, (40, 40, 40), 6, cv2.LINE_AA, 4)


def supersampled(function, tip: np.ndarray, half: int):
    """Mean of ``function(du, dv)`` (offsets from ``tip``, px) over each pixel near the tip.

    Returns the pixel block's top-left corner and the ``(2·half, 2·half)`` means of each
    array ``function`` returns.
    """
    u0, v0 = int(tip[0]) - half, int(tip[1]) - half
    side = 2 * half
    offsets = (np.arange(side * SUPERSAMPLING) + 0.5) / SUPERSAMPLING - 0.5
    du = (u0 + offsets)[None, :] - tip[0]
    dv = (v0 + offsets)[:, None] - tip[1]
    du, dv = np.broadcast_arrays(du, dv)
    blocks = [
        a.reshape(side, SUPERSAMPLING, side, SUPERSAMPLING).mean(axis=(1, 3))
        for a in function(du, dv)
    ]
    return u0, v0, blocks


def finish(image: np.ndarray, index: int, frames: int, drift: float, sigma: float, rng):
    image += drift * index / max(frames - 1, 1)
    if sigma:
        image += rng.normal(0, sigma, image.shape).astype(np.float32)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def resting_path(rest: int, frames: int = FRAMES) -> np.ndarray:
    """:func:`tip_path` after ``rest`` frames still at its start."""
    path = tip_path(frames)
    return np.concatenate([np.repeat(path[:1], rest, axis=0), path[: frames - rest]])


def marker_frames(
    frames=FRAMES, width=WIDTH, height=HEIGHT, *, radius=3.5, colour=RED_BGR, sigma=0.0,
    drift=0.0, hidden=(), seed=0, lead=False, decoy=None, rest=0,
):  # fmt: skip
    """BGR frames of a red dot of ``radius`` px following :func:`tip_path`, or, with
    ``rest``, :func:`resting_path`.

    ``lead``: a still red electrode lead, 6 px thick, lies on the background across the
    dot's path; ``decoy`` (u, v): a still red dot of twice the radius lies there.
    """
    rng = np.random.default_rng(seed)
    still = background(width, height, rng)
    if lead:
        points = np.array([[150, 120], [330, 260], [470, 250], [620, 400]]) * 16
        cv2.polylines(still, [points.astype(np.int32)], False, (30.0, 30.0, 190.0), 6,
                      cv2.LINE_AA, 4)  # fmt: skip
    if decoy is not None:
        cv2.circle(still, (round(decoy[0]), round(decoy[1])), round(2 * radius), RED_BGR, -1,
                   cv2.LINE_AA)  # fmt: skip
    path = resting_path(rest, frames) if rest else tip_path(frames, width, height)
    for i, tip in enumerate(path):
        image = still.copy()
        draw_strip(image, tip)
        if i not in hidden:
            u0, v0, (cover,) = supersampled(
                lambda du, dv: [(du**2 + dv**2 <= radius**2).astype(np.float32)], tip, 8
            )
            block = image[v0 : v0 + 16, u0 : u0 + 16]
            block[:] = (1 - cover[:, :, None]) * block + cover[:, :, None] * np.array(colour)
        yield finish(image, i, frames, drift, sigma, rng)


SPOTS = [(-3.0, -2.0, 1.6, 130), (2.5, -3.5, 1.3, 110), (3.0, 2.0, 1.8, 140),
         (-2.0, 3.5, 1.2, 100), (0.5, 0.0, 1.0, 90), (-5.0, 0.5, 1.1, 120)]  # fmt: skip


def markerless_frames(
    frames=FRAMES, width=WIDTH, height=HEIGHT, *, sigma=0.0, drift=0.0, turn_deg=20.0,
    hidden=(), seed=0,
):  # fmt: skip
    """BGR frames of a dark disc of radius 8 px with bright spots, turning as it moves."""
    rng = np.random.default_rng(seed)
    still = background(width, height, rng)
    for i, tip in enumerate(tip_path(frames, width, height)):
        image = still.copy()
        draw_strip(image, tip)
        angle = math.radians(turn_deg) * i / max(frames - 1, 1)

        def disc(du, dv, angle=angle):
            x = math.cos(angle) * du + math.sin(angle) * dv
            y = -math.sin(angle) * du + math.cos(angle) * dv
            grey = np.full_like(x, 45.0)
            for sx, sy, s, a in SPOTS:
                grey += a * np.exp(-((x - sx) ** 2 + (y - sy) ** 2) / (2 * s * s))
            cover = (x**2 + y**2 <= 64.0).astype(np.float64)
            return [cover, grey * cover]

        if i not in hidden:
            u0, v0, (cover, grey) = supersampled(disc, tip, 12)
            block = image[v0 : v0 + 24, u0 : u0 + 24]
            block[:] = (1 - cover[:, :, None]) * block + grey[:, :, None]
        yield finish(image, i, frames, drift, sigma, rng)


STRIP_WIDTH, STRIP_LENGTH, STRIP_GREY = 26.0, 70.0, 50.0


def strip_end_path(frames: int = FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """(frames, 2) px and (frames,) rad: the strip end's tip and the direction it points in.

    Still for half a second, then an eased move of about 100 px that turns it by 50°.
    """
    t = np.arange(frames) / FPS
    s = np.clip((t - 0.5) / 2.5, 0.0, 1.0)
    ease = s * s * (3 - 2 * s)
    u = WIDTH * (0.55 + 0.12 * ease + 0.02 * np.sin(2 * np.pi * ease))
    v = HEIGHT * (0.45 + 0.15 * ease)
    return np.stack([u, v], axis=1), np.radians(-10.0 + 50.0 * ease)


def strip_end_frames(frames=FRAMES, *, sigma=0.0, seed=0, bench=False):
    """BGR frames of a dark strip's end (:func:`strip_end_path`) over a textured background;
    ``bench``: a green cutting mat with its grid and a blue cable, the tip's grey level."""
    rng = np.random.default_rng(seed)
    still = background(WIDTH, HEIGHT, rng)
    if bench:
        still[:] = (60.0, 120.0, 55.0)
        for k in range(0, WIDTH + HEIGHT, 24):
            cv2.line(still, (k, 0), (k - HEIGHT, HEIGHT), (150.0, 200.0, 150.0), 2, cv2.LINE_AA)
        cable = np.array([[330, 0], [350, 200], [420, 480]], np.int32)
        cv2.polylines(still, [cable], False, (110.0, 40.0, 15.0), 14, cv2.LINE_AA)
    tips, angles = strip_end_path(frames)
    half = int(STRIP_LENGTH) + 2
    for i, (tip, angle) in enumerate(zip(tips, angles, strict=True)):
        image = still.copy()

        def strip(du, dv, angle=angle):
            along = math.cos(angle) * du + math.sin(angle) * dv
            across = -math.sin(angle) * du + math.cos(angle) * dv
            inside = (along <= 0) & (along >= -STRIP_LENGTH) & (np.abs(across) <= STRIP_WIDTH / 2)
            return [inside.astype(np.float32)]

        u0, v0, (cover,) = supersampled(strip, tip, half)
        block = image[v0 : v0 + 2 * half, u0 : u0 + 2 * half]
        block[:] = (1 - cover[:, :, None]) * block + cover[:, :, None] * STRIP_GREY
        yield finish(image, i, frames, 0.0, sigma, rng)


def encoded(tmp_path_factory, name: str, frames) -> list[np.ndarray]:
    """The frames written to an MP4 and decoded again."""
    path = tmp_path_factory.mktemp("clips") / f"{name}.mp4"
    write_video(path, frames, FPS)
    return [frame.image for frame in read_frames(path)]


def rms_px(track: Track, truth: np.ndarray, frames=slice(None)) -> float:
    error = track.px[frames] - truth[frames]
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


TRUTH = tip_path()
SEEN = np.ones(FRAMES, dtype=bool)
SEEN[list(HIDDEN)] = False


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """The encoded test clips, made once."""
    return {
        "marker": encoded(tmp_path_factory, "marker", marker_frames()),
        "marker_noisy": encoded(tmp_path_factory, "marker_noisy", marker_frames(sigma=3.0)),
        "marker_hidden": encoded(
            tmp_path_factory, "marker_hidden", marker_frames(sigma=3.0, hidden=HIDDEN)
        ),
        "markerless": encoded(tmp_path_factory, "markerless", markerless_frames(sigma=3.0)),
    }


# -- marker ----------------------------------------------------------------------------------


def test_marker_is_found_to_0_3_px_rms_without_noise(clips):
    track = track_marker(clips["marker"], RED_LOW, RED_HIGH)
    assert not track.lost.any()
    assert rms_px(track, TRUTH) <= 0.3
    assert track.confidence.min() > 0.5


def test_marker_is_found_to_0_6_px_rms_with_noise_of_3_grey_levels(clips):
    track = track_marker(clips["marker_noisy"], RED_LOW, RED_HIGH)
    assert not track.lost.any()
    assert rms_px(track, TRUTH) <= 0.6


def test_hidden_marker_frames_are_lost_exactly_and_the_others_unaffected(clips):
    track = track_marker(clips["marker_hidden"], RED_LOW, RED_HIGH)
    assert np.flatnonzero(track.lost).tolist() == list(HIDDEN)
    assert np.isnan(track.px[track.lost]).all()
    assert (track.confidence[track.lost] == 0).all()
    assert not track.interpolated.any()
    assert rms_px(track, TRUTH, SEEN) <= 0.6
    # re-found at once after the gap, where the window had widened past the frame
    assert np.hypot(*(track.px[HIDDEN.stop] - TRUTH[HIDDEN.stop])) < 0.6


def test_an_initial_position_starts_the_search_there(clips):
    track = track_marker(clips["marker"], RED_LOW, RED_HIGH, initial_px=TRUTH[0] + 3.0)
    assert rms_px(track, TRUTH) <= 0.3


def test_a_still_lead_of_the_marker_colour_is_not_the_marker(tmp_path_factory):
    # long and thin, the lead is refused by its shape; where the dot passes over it, the
    # pixels the first frames saw red say nothing and the dot is the disc that fits the rest
    frames = encoded(tmp_path_factory, "lead", marker_frames(sigma=2.0, lead=True))
    track = track_marker(frames, RED_LOW, RED_HIGH)
    assert track.lost.mean() <= 0.05
    found = ~track.lost
    assert rms_px(track, TRUTH, found) <= 0.6
    # the lead's pixels that are the marker's colour, had they been taken: tens of px off
    assert np.hypot(*(track.px[found] - TRUTH[found]).T).max() < 2.0


DECOY = (120.0, 400.0)  # far from the dot's path, which stays in u 300–490, v 170–310


def test_the_trackers_look_only_inside_roi_px(tmp_path_factory):
    frames = encoded(tmp_path_factory, "decoy", marker_frames(sigma=2.0, decoy=DECOY))
    # without a region, the larger still decoy is taken for the marker at the start
    assert rms_px(track_marker(frames, RED_LOW, RED_HIGH), TRUTH) > 50
    roi = (250.0, 120.0, 560.0, 360.0)
    track = track_marker(frames, RED_LOW, RED_HIGH, roi_px=roi)
    assert not track.lost.any()
    assert rms_px(track, TRUTH) <= 0.6
    elsewhere = track_marker(frames[:20], RED_LOW, RED_HIGH, roi_px=(0, 0, 60, 60))
    assert elsewhere.lost.all()
    markerless = track_markerless(frames[:20], DECOY, roi_px=roi)
    assert markerless.lost[1:].all()  # its tip is outside the region: never found there
    with pytest.raises(ValueError, match="roi_px"):
        MarkerTracker(RED_LOW, RED_HIGH, roi_px=(10, 10, 5, 20))


def test_the_search_starts_where_the_tip_rests_and_widens_when_nothing_is_there(
    tmp_path_factory,
):
    frames = encoded(tmp_path_factory, "decoy_rest", marker_frames(sigma=2.0, decoy=DECOY))
    track = track_marker(frames, RED_LOW, RED_HIGH, rest_px=TRUTH[0] + (4.0, -3.0))
    assert not track.lost.any()
    assert rms_px(track, TRUTH) <= 0.6
    # a rig placed wrongly: nothing where it says the tip rests; once the first frames have
    # shown the decoy to be still, the whole view is searched and the moving dot found
    plain = encoded(tmp_path_factory, "plain", marker_frames(sigma=2.0))
    wrong = track_marker(plain, RED_LOW, RED_HIGH, rest_px=(60.0, 60.0))
    first = TOL.marker_background_frames
    assert wrong.lost[: first - 1].all() and not wrong.lost[first:].any()
    assert rms_px(wrong, TRUTH, slice(first, None)) <= 0.6
    wrong = track_marker(frames, RED_LOW, RED_HIGH, rest_px=(60.0, 60.0))
    assert not wrong.lost[first:].any()
    assert rms_px(wrong, TRUTH, slice(first, None)) <= 0.6


def test_a_still_tip_the_rig_misplaces_is_the_still_blob_that_moves(tmp_path_factory):
    # the tip rests for 30 frames where the rig does not put it, with a still decoy of its
    # colour in view: both go into the background model; the one that moves off where it
    # stood is the tip, and its still frames are revised to where it was
    rest = 30
    truth = resting_path(rest)
    frames = encoded(tmp_path_factory, "rest", marker_frames(sigma=2.0, decoy=DECOY, rest=rest))
    track = track_marker(frames, RED_LOW, RED_HIGH, rest_px=(60.0, 60.0))
    assert not track.lost.any()
    assert rms_px(track, truth) <= 0.6
    # a tip that never moves is not told from the decoy: nothing is taken for it
    still = track_marker(frames[:rest], RED_LOW, RED_HIGH, rest_px=(60.0, 60.0))
    assert still.lost[TOL.marker_background_frames :].all()


def test_a_blob_takes_in_the_pixels_just_past_its_hue_range():
    # H.264 turns part of a pure red dot (hue 0) to hue 177–179, out of a 0–10 range: the dot
    # is still found whole, to its true centre; pixels just past the range are no blob alone
    image = background(WIDTH, HEIGHT, np.random.default_rng(2))
    tip = np.array([320.3, 240.6])
    draw_strip(image, tip)
    radius = 6.0
    u0, v0, (left, right) = supersampled(
        lambda du, dv: [
            ((du**2 + dv**2 <= radius**2) & (du < 0)).astype(np.float32),
            ((du**2 + dv**2 <= radius**2) & (du >= 0)).astype(np.float32),
        ],
        tip,
        8,
    )
    shifted = (52.0, 40.0, 210.0)  # hue 178 in OpenCV's units
    assert cv2.cvtColor(np.uint8([[shifted]]), cv2.COLOR_BGR2HSV)[0, 0, 0] == 178
    block = image[v0 : v0 + 16, u0 : u0 + 16]
    paint = left[:, :, None] * np.array(shifted) + right[:, :, None] * np.array(RED_BGR)
    block[:] = (1 - left - right)[:, :, None] * block + paint
    frame = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    px, _ = MarkerTracker((0, 120, 80), (10, 255, 255)).update(frame)
    assert np.hypot(*(px - tip)) < 0.1
    px, _ = MarkerTracker((2, 120, 80), (10, 255, 255)).update(frame)  # 0 and 178 past it
    assert np.isnan(px).all()


def test_hue_range_wraps_through_red():
    # hue 176 (BGR 60, 40, 210) lies in the wrapped range 170–10 and outside 0–10
    frames = list(marker_frames(6, colour=(60.0, 40.0, 210.0)))
    wrapped = track_marker(frames, RED_LOW, RED_HIGH)
    assert not wrapped.lost.any()
    assert rms_px(wrapped, tip_path(6)) < 0.1
    assert track_marker(frames, (0, 120, 80), (10, 255, 255)).lost.all()


def test_a_marker_of_another_colour_is_never_invented(clips):
    green = track_marker(clips["marker"][:20], (50, 120, 80), (70, 255, 255))
    assert green.lost.all() and np.isnan(green.px).all()


@settings(max_examples=25, deadline=None)
@given(
    u=st.floats(100.0, 540.0),
    v=st.floats(100.0, 380.0),
    radius=st.floats(2.5, 4.0),
)
def test_the_centroid_is_sub_pixel_on_unencoded_frames(u, v, radius):
    # without the codec's 4:2:0 chroma, the chroma-weighted centroid is exact to the
    # supersampling; a binary mask of the range is off by 0.2 px towards the dark strip
    image = background(WIDTH, HEIGHT, np.random.default_rng(1))
    tip = np.array([u, v])
    draw_strip(image, tip)
    u0, v0, (cover,) = supersampled(
        lambda du, dv: [(du**2 + dv**2 <= radius**2).astype(np.float32)], tip, 8
    )
    block = image[v0 : v0 + 16, u0 : u0 + 16]
    block[:] = (1 - cover[:, :, None]) * block + cover[:, :, None] * np.array(RED_BGR)
    frame = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    px, confidence = MarkerTracker(RED_LOW, RED_HIGH).update(frame)
    assert np.hypot(*(px - tip)) < 0.05
    assert confidence == 1.0


def test_bad_hsv_ranges_are_refused():
    with pytest.raises(ValueError, match="H in 0–179"):
        MarkerTracker((0, 0, 0), (180, 255, 255))
    with pytest.raises(ValueError, match="whole numbers"):
        MarkerTracker((0, 0.5, 0), (10, 255, 255))
    with pytest.raises(ValueError, match="must not exceed"):
        MarkerTracker((0, 200, 0), (10, 100, 255))


# -- markerless ------------------------------------------------------------------------------


def test_markerless_tip_is_followed_to_1_px_rms(clips):
    track = track_markerless(clips["markerless"], TRUTH[0])
    assert not track.lost.any()
    assert rms_px(track, TRUTH) <= 1.0
    assert track.confidence.min() >= 0.5


def test_markerless_loses_a_covered_tip_and_finds_it_again(tmp_path_factory):
    frames = encoded(tmp_path_factory, "covered", markerless_frames(sigma=3.0, hidden=HIDDEN))
    track = track_markerless(frames, TRUTH[0])
    # a covered tip leaves background where LK looked: nothing there is the tip
    assert track.lost[list(HIDDEN)].all()
    assert not track.lost[SEEN].any()
    assert rms_px(track, TRUTH, SEEN) <= 1.0


def test_markerless_follows_a_turning_strip_end_to_1_px_rms(tmp_path_factory):
    # a window on the tip is half still background, half strip without hold along its end
    # edge: Lucas–Kanade alone slid along the end here (5.3 px RMS, 7.7 px at the end)
    frames = encoded(tmp_path_factory, "strip_end", strip_end_frames(sigma=2.0))
    truth, _ = strip_end_path()
    track = track_markerless(frames, truth[0])
    assert not track.lost.any()
    assert rms_px(track, truth) <= 1.0
    assert track.confidence.min() >= 0.5


def test_markerless_follows_a_strip_end_over_a_cluttered_bench_by_its_colour(tmp_path_factory):
    # the strip end crosses a cutting mat's grid and a cable near its grey level; its
    # colour, read on its body behind the tip, makes its silhouette what is aligned
    frames = encoded(tmp_path_factory, "strip_bench", strip_end_frames(sigma=2.0, bench=True))
    truth, angles = strip_end_path()
    behind = np.array([math.cos(angles[0]), math.sin(angles[0])])
    body = truth[0] - np.outer([6.0, 12.0, 18.0], behind)
    track = track_markerless(frames, truth[0], body_px=body)
    assert not track.lost.any()
    assert rms_px(track, truth) <= 1.0


def test_bad_body_points_are_refused():
    with pytest.raises(ValueError, match="body_px"):
        track_markerless([], [1.0, 1.0], body_px=[1.0, 2.0])


def test_a_bad_initial_position_is_refused():
    with pytest.raises(ValueError, match="initial_px"):
        track_markerless([], [np.nan, 1.0])


# -- other recordings ------------------------------------------------------------------------


def test_a_brightness_drift_is_tracked_through(tmp_path_factory):
    marker = encoded(tmp_path_factory, "drift", marker_frames(sigma=3.0, drift=40.0))
    track = track_marker(marker, RED_LOW, RED_HIGH)
    assert not track.lost.any() and rms_px(track, TRUTH) <= 0.6
    texture = encoded(tmp_path_factory, "drift_ml", markerless_frames(sigma=3.0, drift=40.0))
    track = track_markerless(texture, TRUTH[0])
    assert not track.lost.any() and rms_px(track, TRUTH) <= 1.0


def test_a_clip_re_encoded_at_another_size_and_codec_is_tracked(clips, tmp_path):
    # as a lab might have it: MJPEG in AVI, scaled to 480×360
    scale = 0.75
    size = (round(WIDTH * scale), round(HEIGHT * scale))
    for name, initial in (("marker", None), ("markerless", TRUTH[0] * scale)):
        path = tmp_path / f"{name}.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, size)
        assert writer.isOpened()
        for image in clips[name if name == "markerless" else "marker_noisy"]:
            writer.write(cv2.resize(image, size, interpolation=cv2.INTER_AREA))
        writer.release()
        frames = (frame.image for frame in read_frames(path, expected_size=size))
        if initial is None:
            track = track_marker(frames, RED_LOW, RED_HIGH)
            limit = 0.6
        else:
            track = track_markerless(frames, initial)
            limit = 1.0
        # INTER_AREA maps pixel centres as (x + 0.5)·s − 0.5
        truth = (TRUTH + 0.5) * scale - 0.5
        assert len(track) == FRAMES and not track.lost.any()
        assert rms_px(track, truth) <= limit, name


# -- progress, the track and its gaps --------------------------------------------------------


@pytest.mark.parametrize("method", ["marker", "markerless"])
def test_progress_is_reported_every_few_frames_and_at_the_end(clips, method):
    calls = []
    frames = iter(clips[method if method == "markerless" else "marker"][:40])
    if method == "marker":
        track_marker(frames, RED_LOW, RED_HIGH, progress=lambda *a: calls.append(a), total=40)
    else:
        track_markerless(frames, TRUTH[0], progress=lambda *a: calls.append(a), total=40)
    expected = [(k, 40) for k in range(PROGRESS_EVERY, 40, PROGRESS_EVERY)] + [(40, 40)]
    assert calls == expected


def test_progress_total_is_none_when_unknown_and_the_length_of_a_list(clips):
    calls = []
    track_marker(iter(clips["marker"][:20]), RED_LOW, RED_HIGH, progress=lambda *a: calls.append(a))
    assert calls == [(PROGRESS_EVERY, None), (20, 20)]
    calls.clear()
    track_marker(clips["marker"][:20], RED_LOW, RED_HIGH, progress=lambda *a: calls.append(a))
    assert calls[0] == (PROGRESS_EVERY, 20)


def test_frames_must_be_bgr_images_of_one_size():
    with pytest.raises(ValueError, match=r"\(height, width, 3\) uint8"):
        track_marker([np.zeros((10, 10), np.uint8)], RED_LOW, RED_HIGH)
    frames = [np.zeros((10, 10, 3), np.uint8), np.zeros((12, 10, 3), np.uint8)]
    with pytest.raises(ValueError, match="frame 1"):
        track_marker(frames, RED_LOW, RED_HIGH)


def test_short_gaps_are_interpolated_only_when_asked_and_flagged(clips):
    track = track_marker(clips["marker_hidden"], RED_LOW, RED_HIGH)
    assert interpolate_gaps(track, max_gap=9).lost.sum() == len(HIDDEN)
    filled = interpolate_gaps(track, max_gap=10)
    assert not filled.lost.any()
    assert np.flatnonzero(filled.interpolated).tolist() == list(HIDDEN)
    assert (filled.confidence[list(HIDDEN)] == 0).all()
    # measured frames are untouched, filled ones lie on the chord of the gap
    np.testing.assert_array_equal(filled.px[SEEN], track.px[SEEN])
    before, after = track.px[HIDDEN.start - 1], track.px[HIDDEN.stop]
    np.testing.assert_allclose(filled.px[45], before + (after - before) * 6 / 11)


def test_gaps_are_interpolated_in_time_when_times_are_given():
    nan = math.nan
    track = Track(
        px=[[0.0, 0.0], [nan, nan], [3.0, 6.0]],
        confidence=[1.0, 0.0, 1.0],
        lost=[False, True, False],
        interpolated=[False] * 3,
    )
    filled = interpolate_gaps(track, max_gap=1, t_s=[0.0, 0.1, 0.3])
    np.testing.assert_allclose(filled.px[1], [1.0, 2.0])


def test_gaps_at_the_ends_stay_lost():
    nan = math.nan
    track = Track(
        px=[[nan, nan], [1.0, 1.0], [nan, nan]],
        confidence=[0.0, 1.0, 0.0],
        lost=[True, False, True],
        interpolated=[False] * 3,
    )
    assert interpolate_gaps(track, max_gap=5).lost.tolist() == [True, False, True]


def test_a_track_is_consistent_and_read_only():
    with pytest.raises(ValueError, match="NaN exactly where"):
        Track(px=[[1.0, 2.0]], confidence=[0.0], lost=[True], interpolated=[False])
    with pytest.raises(ValueError, match=r"shape \(1,\)"):
        Track(px=[[1.0, 2.0]], confidence=[0.5, 0.5], lost=[False], interpolated=[False])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        Track(px=[[1.0, 2.0]], confidence=[1.5], lost=[False], interpolated=[False])
    track = Track(px=[[1.0, 2.0]], confidence=[0.5], lost=[False], interpolated=[False])
    with pytest.raises(ValueError, match="read-only"):
        track.px[0, 0] = 3.0
    assert len(Track(px=[], confidence=[], lost=[], interpolated=[])) == 0
