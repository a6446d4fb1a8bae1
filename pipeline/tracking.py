"""The actuator's tip in one camera's frames (SPEC §5 ``tracking.method``).

Two methods, each a tracker with an ``update(image)`` per frame and a function over a whole
sequence that returns a :class:`Track`:

- ``marker`` (:class:`MarkerTracker`, :func:`track_marker`): a coloured dot on the tip, found
  as the best blob of pixels in an HSV range inside a search window around its predicted
  position; its sub-pixel centre is the chroma-weighted centroid of the blob and its rim.
- ``markerless`` (:class:`MarkerlessTracker`, :func:`track_markerless`): from the tip's pixel
  in the first frame, pyramidal Lucas–Kanade against a key frame, checked forward–backward,
  and re-detection by template matching when the check fails.

Frames are BGR ``uint8`` images ``(height, width, 3)``, as OpenCV decodes them. Positions are
OpenCV pixel coordinates ``(u, v)`` = (column, row), with integer values at pixel centres.
A frame where the tip is not found is lost: NaN position, confidence 0, ``lost`` True; no
position is ever invented, and short gaps are filled only by :func:`interpolate_gaps`, which
flags what it fills.

Both trackers work on small crops around the tip once they are locked on (colour conversion,
masks and pyramids of the crop only), so that tracking costs little next to decoding.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sized
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.tolerances import TOL

#: ``progress(done, total)``: frames tracked so far, and all frames (None when unknown)
ProgressCallback = Callable[[int, int | None], None]

#: frames between two progress calls: under a second even for 4K frames at 30 ms each
PROGRESS_EVERY = 16

_HUE_MAX = 179  # OpenCV's 8-bit hue is degrees / 2
_MID_GREY = 128.0


@dataclass(frozen=True, eq=False)
class Track:
    """The tip's pixels in every frame of one camera.

    Parameters
    ----------
    px : (N, 2) float, px
        Tip position (u, v); NaN where lost.
    confidence : (N,) float in [0, 1]
        How sure the tracker is of the frame's position; 0 where lost or interpolated.
    lost : (N,) bool
        The tip was not found (and the position was not interpolated).
    interpolated : (N,) bool
        The position was filled in by :func:`interpolate_gaps`, not measured.
    """

    px: np.ndarray
    confidence: np.ndarray
    lost: np.ndarray
    interpolated: np.ndarray

    def __post_init__(self) -> None:
        px = np.array(self.px, dtype=np.float64)
        if px.size == 0:
            px = px.reshape(0, 2)
        if px.ndim != 2 or px.shape[1] != 2:
            raise ValueError(f"px must have shape (N, 2), got {px.shape}")
        n = len(px)
        confidence = np.array(self.confidence, dtype=np.float64)
        lost = np.array(self.lost, dtype=bool)
        interpolated = np.array(self.interpolated, dtype=bool)
        for name, a in (("confidence", confidence), ("lost", lost), ("interpolated", interpolated)):
            if a.shape != (n,):
                raise ValueError(f"{name} must have shape ({n},) like px, got {a.shape}")
        finite = np.isfinite(px).all(axis=1)
        if np.any(finite == lost) or np.any(np.isfinite(px[lost])):
            raise ValueError("px must be NaN exactly where a frame is lost")
        if np.any(lost & interpolated):
            raise ValueError("an interpolated frame has a position, it cannot be lost")
        if not np.all((confidence >= 0) & (confidence <= 1)):
            raise ValueError("confidence must be in [0, 1]")
        if np.any(confidence[lost | interpolated] != 0):
            raise ValueError("lost and interpolated frames have confidence 0")
        for name, a in (
            ("px", px),
            ("confidence", confidence),
            ("lost", lost),
            ("interpolated", interpolated),
        ):
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return len(self.px)


class MarkerTracker:
    """A coloured marker on the tip, frame after frame.

    Each frame, pixels in the HSV range are looked for inside a search window around the
    predicted position (the last one plus the last frame's motion), or in the whole frame at
    the start and once a window widened by lost frames has outgrown it. Of the blobs (8-connected
    components of at least ``TOL.marker_min_area_px`` pixels) the one whose area is closest
    to the marker's and that lies nearest the prediction wins. Its centre is the centroid of
    the blob widened by ``TOL.marker_rim_px``, each pixel weighed by its chroma less
    ``TOL.marker_chroma_floor``: over a grey background the chroma grows linearly with the
    share of the pixel the marker covers, so the anti-aliased rim counts for what it holds
    (a binary mask of the range, by contrast, takes in more of the rim where the background
    is dark, and was measured to be biased by 0.2 px towards the strip).

    Parameters
    ----------
    hsv_low, hsv_high : (3,) int
        Range of the marker's colour in OpenCV's 8-bit HSV (H in 0–179, S and V in 0–255),
        both ends included. ``hsv_low[0] > hsv_high[0]`` wraps the hue through 0, for red.
    initial_px : (2,) float, px, optional
        Where the marker is in the first frame; the first search is then a window around
        it instead of the whole frame.
    """

    def __init__(self, hsv_low, hsv_high, *, initial_px=None) -> None:
        low = _hsv(hsv_low, "hsv_low")
        high = _hsv(hsv_high, "hsv_high")
        if low[1] > high[1] or low[2] > high[2]:
            raise ValueError(f"hsv_low {low} must not exceed hsv_high {high} in S and V")
        if low[0] <= high[0]:
            self._ranges = [(low, high)]
        else:
            self._ranges = [
                ((low[0], low[1], low[2]), (_HUE_MAX, high[1], high[2])),
                ((0, low[1], low[2]), (high[0], high[1], high[2])),
            ]
        last = None if initial_px is None else _point(initial_px, "initial_px")
        self._last = None if last is None else (float(last[0]), float(last[1]))
        self._velocity = (0.0, 0.0)  # px per frame
        self._since = 1  # frames since the last position: 1 when the last frame was found
        self._area = 0.0  # the marker's area, px, a running mean over found frames; 0: none yet
        self._rim = cv2.getStructuringElement(
            cv2.MORPH_RECT, (2 * TOL.marker_rim_px + 1, 2 * TOL.marker_rim_px + 1)
        )

    def update(self, image: np.ndarray) -> tuple[np.ndarray, float]:
        """Find the marker in the next frame.

        Parameters
        ----------
        image : (height, width, 3) uint8
            BGR frame.

        Returns
        -------
        px : (2,) float, px
            Marker centre, NaN when not found.
        confidence : float in [0, 1]
            Similarity of the blob's area to the marker's, times its proximity to the
            prediction, times its lead over the runner-up blob; 0 when not found.
        """
        height, width = image.shape[:2]
        if self._last is None:
            prediction, half = None, float(max(width, height))
            centre = (width / 2, height / 2)
        else:
            du, dv = self._velocity
            prediction = centre = (
                min(max(self._last[0] + du * self._since, 0.0), width - 1.0),
                min(max(self._last[1] + dv * self._since, 0.0), height - 1.0),
            )
            growth = TOL.window_growth ** (self._since - 1)
            half = (TOL.marker_window_px + math.hypot(du, dv)) * growth
        while True:
            if 2 * half >= max(width, height):
                x0, y0, x1, y1 = 0, 0, width, height
            else:
                x0, y0 = max(int(centre[0] - half), 0), max(int(centre[1] - half), 0)
                x1 = min(int(centre[0] + half) + 1, width)
                y1 = min(int(centre[1] + half) + 1, height)
            hsv = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2HSV)
            found = self._best_blob(hsv, (x0, y0), prediction, half)
            if found is None:
                return self._lose()
            labels, stat, centroid, label, confidence = found
            x, y, w, h = stat[:4].tolist()
            cut = (
                (x == 0 and x0 > 0)
                or (y == 0 and y0 > 0)
                or (x + w == x1 - x0 and x1 < width)
                or (y + h == y1 - y0 and y1 < height)
            )
            if not cut:
                break
            # the blob runs over the window's edge (a jump the prediction missed): look
            # again in a wider window centred on it, so the centroid sees all of it
            centre = (centroid[0] + x0, centroid[1] + y0)
            half *= TOL.window_growth
        u, v = self._centroid(hsv, labels, stat, label, centroid)
        u, v = u + x0, v + y0

        area = float(stat[cv2.CC_STAT_AREA])
        if self._area == 0:
            self._area = area
        else:
            self._area += TOL.marker_area_smoothing * (area - self._area)
        if self._last is not None:
            self._velocity = ((u - self._last[0]) / self._since, (v - self._last[1]) / self._since)
        self._last, self._since = (u, v), 1
        return np.array([u, v]), confidence

    def _best_blob(self, hsv, origin, prediction, half):
        """The blob most like the marker in an HSV window, or None when there is none.

        Returns the labels image, the blob's stats row, centroid (window px), label and the
        confidence of the choice.
        """
        mask = cv2.inRange(hsv, *self._ranges[0])
        if len(self._ranges) > 1:
            mask = cv2.bitwise_or(mask, cv2.inRange(hsv, *self._ranges[1]))
        # 16-bit labels take OpenCV's sequential path, 3× faster on a window than the 32-bit
        # default; a whole frame may hold more blobs than 16 bits count
        ltype = cv2.CV_16U if mask.size < 1 << 16 else cv2.CV_32S
        _, labels, stats, centroids = cv2.connectedComponentsWithStatsWithAlgorithm(
            mask, 8, ltype, cv2.CCL_DEFAULT
        )
        areas = stats[:, cv2.CC_STAT_AREA]
        candidates = np.flatnonzero(areas[1:] >= TOL.marker_min_area_px) + 1
        if candidates.size == 0:
            return None
        # at the start the largest blob is the reference, then the marker's running area
        reference = self._area if self._area > 0 else float(areas[candidates].max())
        best = runner_up = 0.0
        label = 0
        for k in candidates.tolist():
            area = float(areas[k])
            score = min(area, reference) / max(area, reference)
            if prediction is not None:
                du = centroids[k, 0] + origin[0] - prediction[0]
                dv = centroids[k, 1] + origin[1] - prediction[1]
                score *= math.exp(-0.5 * (du * du + dv * dv) / (half * half))
            if score > best:
                best, runner_up, label = score, best, k
            elif score > runner_up:
                runner_up = score
        confidence = min(max(best * (1.0 - runner_up / best), 0.0), 1.0)
        return labels, stats[label], centroids[label], label, confidence

    def _centroid(self, hsv, labels, stat, label: int, binary_centroid) -> tuple[float, float]:
        """Chroma-weighted centroid of blob ``label`` and its rim, in window pixels."""
        rim = TOL.marker_rim_px
        x, y, w, h = stat[:4].tolist()
        xa, ya = max(x - rim, 0), max(y - rim, 0)
        xb, yb = min(x + w + rim, hsv.shape[1]), min(y + h + rim, hsv.shape[0])
        region = cv2.dilate((labels[ya:yb, xa:xb] == label).view(np.uint8), self._rim)
        patch = hsv[ya:yb, xa:xb]
        # chroma = max − min of B, G, R = S · V / 255 exactly up to the rounding of S
        weight = patch[:, :, 1].astype(np.float32)
        weight *= patch[:, :, 2]
        weight -= 255.0 * TOL.marker_chroma_floor
        np.maximum(weight, 0.0, out=weight)
        weight *= region
        moments = cv2.moments(weight)
        mass = moments["m00"]
        if mass <= 0:
            return float(binary_centroid[0]), float(binary_centroid[1])
        return moments["m10"] / mass + xa, moments["m01"] / mass + ya

    def _lose(self) -> tuple[np.ndarray, float]:
        if self._last is not None:
            self._since += 1
        return np.full(2, np.nan), 0.0


class MarkerlessTracker:
    """The tip's own texture, frame after frame, from its pixel in the first frame.

    Each frame the tip is followed by pyramidal Lucas–Kanade from a key frame (the first, at
    first) and checked by tracking back: a step whose forward–backward error is over
    ``TOL.lk_fb_max_px`` is refused. Following the key frame rather than the previous frame
    keeps frame-to-frame errors from adding up into drift. When the key frame's step is
    refused (the tip has turned or changed its look), the step from the previous frame is
    tried, and when it passes the current frame becomes the key. When both are refused, the
    tip is re-detected by template matching (normalised cross-correlation with a patch of the
    last good frame, inside a search window around the prediction that widens with each lost
    frame), refined to sub-pixel by a parabola through the peak and then by Lucas–Kanade; a
    peak under ``TOL.template_min_score`` leaves the frame lost.

    LK works on crops of a fixed size around the prediction, grey only there.

    Parameters
    ----------
    initial_px : (2,) float, px
        The tip in the first frame (``tracking.initial_tip_px`` of the camera).
    """

    def __init__(self, initial_px) -> None:
        u, v = _point(initial_px, "initial_px")
        self._initial = (float(u), float(v))
        levels, window = TOL.lk_levels, TOL.lk_window_px
        # LK's window, at its coarsest level, must stay inside the crop after the margin
        self._half = (window // 2 + 1) * 2**levels + TOL.lk_margin_px
        self._lk = {
            "winSize": (window, window),
            "maxLevel": levels,
            "criteria": (
                cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                TOL.lk_iterations,
                TOL.lk_epsilon_px,
            ),
            "flags": cv2.OPTFLOW_USE_INITIAL_FLOW,
        }
        self._side = 2 * TOL.template_half_px + 1
        self._key: _Crop | None = None  # the frame LK starts from
        self._good: _Crop | None = None  # the last frame where the tip was found
        self._last = self._initial
        self._velocity = (0.0, 0.0)  # px per frame
        self._since = 1  # frames since the last position: 1 when the last frame was found

    def update(self, image: np.ndarray) -> tuple[np.ndarray, float]:
        """Follow the tip into the next frame.

        Parameters
        ----------
        image : (height, width, 3) uint8
            BGR frame.

        Returns
        -------
        px : (2,) float, px
            Tip position, NaN when lost.
        confidence : float in [0, 1]
            ``1 − ½ · fb / TOL.lk_fb_max_px`` for a Lucas–Kanade step with forward–backward
            error ``fb``; the correlation peak for a re-detection; 1 for the first frame
            (the given position); 0 when lost.
        """
        if self._key is None:
            crop = self._crop(image, self._initial)
            crop.tip = self._initial
            self._key = self._good = crop
            return np.array(self._initial), 1.0
        prediction = (
            self._last[0] + self._velocity[0] * self._since,
            self._last[1] + self._velocity[1] * self._since,
        )
        if self._since == 1:
            crop = self._crop(image, prediction)
            found = self._step(self._key, crop, prediction)
            if found is None:
                found = self._step(self._good, crop, prediction)
                if found is not None:
                    self._key = crop
            if found is not None:
                return self._found(crop, *found)
        return self._redetect(image, prediction)

    def _crop(self, image: np.ndarray, centre: tuple[float, float]) -> _Crop:
        """A grey crop around ``centre``, of the one size LK needs, moved inside the frame."""
        height, width = image.shape[:2]
        side_u, side_v = min(2 * self._half + 1, width), min(2 * self._half + 1, height)
        u0 = min(max(round(centre[0]) - self._half, 0), width - side_u)
        v0 = min(max(round(centre[1]) - self._half, 0), height - side_v)
        grey = cv2.cvtColor(image[v0 : v0 + side_v, u0 : u0 + side_u], cv2.COLOR_BGR2GRAY)
        # LK matches grey levels, and a brightness change between the key frame and this one
        # pulls it off the tip (0.4 px RMS at +80 grey levels); crops brought to one mean
        # level hold it off (0.14 px), and are what the key frame and every step compare
        mean = cv2.mean(grey)[0]
        grey = cv2.addWeighted(grey, 1.0, grey, 0.0, _MID_GREY - mean)
        return _Crop(grey, u0, v0)

    def _step(self, source: _Crop, target: _Crop, guess: tuple[float, float]):
        """LK from ``source``'s tip to ``target``, checked back: ``(u, v), confidence`` or None."""
        start = np.array(
            [[[source.tip[0] - source.u0, source.tip[1] - source.v0]]], dtype=np.float32
        )
        ahead = np.array([[[guess[0] - target.u0, guess[1] - target.v0]]], dtype=np.float32)
        ahead, status, _ = cv2.calcOpticalFlowPyrLK(
            source.grey, target.grey, start, ahead, **self._lk
        )
        if not status[0, 0]:
            return None
        back, status, _ = cv2.calcOpticalFlowPyrLK(
            target.grey, source.grey, ahead, start.copy(), **self._lk
        )
        if not status[0, 0]:
            return None
        u, v = ahead[0, 0].tolist()
        back_u, back_v = (back - start)[0, 0].tolist()
        fb = math.hypot(back_u, back_v)
        height, width = target.grey.shape
        if fb > TOL.lk_fb_max_px or not (0 <= u <= width - 1 and 0 <= v <= height - 1):
            return None
        return (u + target.u0, v + target.v0), 1.0 - 0.5 * fb / TOL.lk_fb_max_px

    def _redetect(self, image: np.ndarray, prediction: tuple[float, float]):
        """Template matching around the prediction, refined; the frame is lost without a peak."""
        height, width = image.shape[:2]
        half = TOL.template_window_px * TOL.window_growth ** (self._since - 1)
        half += TOL.template_half_px
        if 2 * half >= max(width, height):
            u0, v0, u1, v1 = 0, 0, width, height
        else:
            u = min(max(prediction[0], 0.0), width - 1.0)
            v = min(max(prediction[1], 0.0), height - 1.0)
            u0, v0 = max(int(u - half), 0), max(int(v - half), 0)
            u1, v1 = min(int(u + half) + 2, width), min(int(v + half) + 2, height)
        if u1 - u0 < self._side or v1 - v0 < self._side:
            return self._lose()
        window = cv2.cvtColor(image[v0:v1, u0:u1], cv2.COLOR_BGR2GRAY)
        scores = cv2.matchTemplate(window, self._good.patch(self._side), cv2.TM_CCOEFF_NORMED)
        _, peak, _, (iu, iv) = cv2.minMaxLoc(scores)
        # written so that a NaN peak (a window without contrast) is refused too
        if not peak >= TOL.template_min_score:
            return self._lose()
        du, dv = _parabolic_peak(scores, iu, iv)
        centre = (
            u0 + iu + du + TOL.template_half_px,
            v0 + iv + dv + TOL.template_half_px,
        )
        crop = self._crop(image, centre)
        refined = self._step(self._good, crop, centre)
        if refined is not None:
            centre = refined[0]
        self._key = crop
        return self._found(crop, centre, peak)

    def _found(self, crop: _Crop, centre: tuple[float, float], confidence: float):
        crop.tip = centre
        self._good = crop
        self._velocity = (
            (centre[0] - self._last[0]) / self._since,
            (centre[1] - self._last[1]) / self._since,
        )
        self._last, self._since = centre, 1
        return np.array(centre), min(max(float(confidence), 0.0), 1.0)

    def _lose(self) -> tuple[np.ndarray, float]:
        self._since += 1
        return np.full(2, np.nan), 0.0


class _Crop:
    """A grey crop of one frame, where it sits in the frame, and the tip once found in it."""

    __slots__ = ("grey", "tip", "u0", "v0")

    def __init__(self, grey: np.ndarray, u0: int, v0: int) -> None:
        self.grey = grey
        self.u0, self.v0 = u0, v0  # the crop's top-left pixel in the frame
        self.tip: tuple[float, float] | None = None  # frame px

    def patch(self, side: int) -> np.ndarray:
        """The ``side`` × ``side`` patch centred on the tip, interpolated to sub-pixel."""
        centre = (self.tip[0] - self.u0, self.tip[1] - self.v0)
        return cv2.getRectSubPix(self.grey, (side, side), centre)


def track_marker(
    frames: Iterable[np.ndarray],
    hsv_low,
    hsv_high,
    *,
    initial_px=None,
    progress: ProgressCallback | None = None,
    total: int | None = None,
) -> Track:
    """Track a coloured marker through a sequence of frames (:class:`MarkerTracker`).

    Parameters
    ----------
    frames : iterable of (height, width, 3) uint8
        BGR frames of one size, consumed one at a time.
    hsv_low, hsv_high : (3,) int
        The marker's HSV range (OpenCV's H 0–179); ``hsv_low[0] > hsv_high[0]`` wraps.
    initial_px : (2,) float, px, optional
        The marker in the first frame, when known.
    progress : callable, optional
        ``progress(done, total)`` every ``PROGRESS_EVERY`` frames, and at the end with
        ``done == total ==`` the frames tracked.
    total : int, optional
        Frames expected, for ``progress``; ``len(frames)`` when it has one.

    Returns
    -------
    track : Track
    """
    tracker = MarkerTracker(hsv_low, hsv_high, initial_px=initial_px)
    return _run(tracker, frames, progress, total)


def track_markerless(
    frames: Iterable[np.ndarray],
    initial_px,
    *,
    progress: ProgressCallback | None = None,
    total: int | None = None,
) -> Track:
    """Track the tip's texture through a sequence of frames (:class:`MarkerlessTracker`).

    Parameters
    ----------
    frames : iterable of (height, width, 3) uint8
        BGR frames of one size, consumed one at a time.
    initial_px : (2,) float, px
        The tip in the first frame.
    progress : callable, optional
        ``progress(done, total)`` every ``PROGRESS_EVERY`` frames, and at the end with
        ``done == total ==`` the frames tracked.
    total : int, optional
        Frames expected, for ``progress``; ``len(frames)`` when it has one.

    Returns
    -------
    track : Track
    """
    return _run(MarkerlessTracker(initial_px), frames, progress, total)


def interpolate_gaps(track: Track, max_gap: int, t_s=None) -> Track:
    """Fill runs of at most ``max_gap`` lost frames between two found ones, linearly.

    Filled frames are flagged ``interpolated`` (and no longer ``lost``), with confidence 0;
    longer runs, and lost frames at either end of the track, stay lost.

    Parameters
    ----------
    track : Track
    max_gap : int
        Longest run of lost frames to fill.
    t_s : (N,) float, s, optional
        Frame times, to interpolate in time where the frame rate varies; frame indices
        when not given.

    Returns
    -------
    track : Track

    >>> nan = float("nan")
    >>> track = Track(
    ...     px=[[0, 0], [nan, nan], [2, 4], [nan, nan], [nan, nan], [5, 1]],
    ...     confidence=[1, 0, 1, 0, 0, 1],
    ...     lost=[False, True, False, True, True, False],
    ...     interpolated=[False] * 6,
    ... )
    >>> filled = interpolate_gaps(track, max_gap=1)
    >>> filled.px[1].tolist(), filled.interpolated.tolist()
    ([1.0, 2.0], [False, True, False, False, False, False])
    >>> interpolate_gaps(track, max_gap=2).px[3:5].tolist()
    [[3.0, 3.0], [4.0, 2.0]]
    """
    if int(max_gap) != max_gap or max_gap < 0:
        raise ValueError(f"max_gap must be a whole number of frames ≥ 0, got {max_gap}")
    n = len(track)
    x = np.arange(n, dtype=np.float64) if t_s is None else np.asarray(t_s, dtype=np.float64)
    if x.shape != (n,):
        raise ValueError(f"t_s must have shape ({n},) like the track, got {x.shape}")
    lost = track.lost
    # runs of lost frames: starts where lost begins, ends (exclusive) where it stops
    edges = np.diff(np.concatenate([[0], lost.view(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    inner = (starts > 0) & (stops < n) & (stops - starts <= max_gap)
    fill = np.zeros(n, dtype=bool)
    for start, stop in zip(starts[inner], stops[inner], strict=True):
        fill[start:stop] = True
    px = track.px.copy()
    found = ~lost
    if fill.any():
        for axis in range(2):
            px[fill, axis] = np.interp(x[fill], x[found], track.px[found, axis])
    return Track(
        px=px,
        confidence=track.confidence,
        lost=lost & ~fill,
        interpolated=track.interpolated | fill,
    )


def _run(tracker, frames: Iterable[np.ndarray], progress, total: int | None) -> Track:
    if total is None and isinstance(frames, Sized):
        total = len(frames)
    px: list[np.ndarray] = []
    confidence: list[float] = []
    shape = None
    for image in frames:
        if shape is None:
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise ValueError(
                    f"frames must be BGR images (height, width, 3) uint8, "
                    f"got {image.shape} {image.dtype}"
                )
            shape = image.shape
        elif image.shape != shape or image.dtype != np.uint8:
            raise ValueError(
                f"frame {len(px)} is {image.shape} {image.dtype}, the first frame {shape} uint8"
            )
        position, certainty = tracker.update(image)
        px.append(position)
        confidence.append(certainty)
        if progress is not None and len(px) % PROGRESS_EVERY == 0:
            progress(len(px), total)
    if progress is not None:
        progress(len(px), len(px))
    positions = np.array(px, dtype=np.float64).reshape(-1, 2)
    lost = np.isnan(positions).any(axis=1)
    return Track(
        px=positions,
        confidence=np.array(confidence, dtype=np.float64),
        lost=lost,
        interpolated=np.zeros(len(positions), dtype=bool),
    )


def _parabolic_peak(scores: np.ndarray, iu: int, iv: int) -> tuple[float, float]:
    """Sub-pixel offset of a correlation peak from a parabola through it and its neighbours."""
    offsets = []
    for line, i in ((scores[iv, :], iu), (scores[:, iu], iv)):
        if 0 < i < len(line) - 1:
            left, centre, right = float(line[i - 1]), float(line[i]), float(line[i + 1])
            curvature = left - 2.0 * centre + right
            offsets.append(0.5 * (left - right) / curvature if curvature < 0 else 0.0)
        else:
            offsets.append(0.0)
    return offsets[0], offsets[1]


def _hsv(value, name: str) -> tuple[int, int, int]:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        a = np.empty(0)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
        raise ValueError(f"{name} must be 3 whole numbers (H, S, V), got {value!r}")
    h, s, v = (int(x) for x in a)
    if not (0 <= h <= _HUE_MAX and 0 <= s <= 255 and 0 <= v <= 255):
        raise ValueError(f"{name} must have H in 0–179 and S, V in 0–255, got {value!r}")
    return h, s, v


def _point(value, name: str) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        p = np.empty(0)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be 2 finite numbers (u, v) px, got {value!r}")
    return p
