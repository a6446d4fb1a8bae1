"""The actuator's tip in one camera's frames (docs/rig-and-metadata.md ``tracking.method``).

Two methods, each a tracker with an ``update(image)`` per frame and a function over a whole
sequence that returns a :class:`Track`:

- ``marker`` (:class:`MarkerTracker`, :func:`track_marker`): a coloured dot on the tip, found
  as the best blob of pixels in an HSV range inside a search window around its predicted
  position; its sub-pixel centre is the chroma-weighted centroid of the blob and its rim.
- ``markerless`` (:class:`MarkerlessTracker`, :func:`track_markerless`): from the tip's pixel
  in the first frame, a guess by pyramidal Lucas–Kanade checked forward–backward, then the
  tip's own surface (the pixels of its level, grey and chroma, about it, not the background;
  or its silhouette by the strip's colour, read just behind the tip) of a key frame aligned
  to the frame over a turn and a shift, and re-detection by matching its surface, then a
  template, when the alignment is not the tip's.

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

import numpy as np

from pipeline.lazy import lazy
from pipeline.tolerances import TOL

cv2 = lazy("cv2")

#: ``progress(done, total)``: frames tracked so far, and all frames (None when unknown)
ProgressCallback = Callable[[int, int | None], None]

#: frames between two progress calls: under a second even for 4K frames at 30 ms each
PROGRESS_EVERY = 16

_HUE_MAX = 179  # OpenCV's 8-bit hue is degrees / 2
_MID_GREY = 128.0
#: the frame size, width and height, px, that the markerless surface's sizes in TOL are for
_SURFACE_FRAME = (640, 480)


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

    Each frame, pixels in the HSV range (and beside them, pixels whose hue is at most
    ``TOL.marker_hue_slack`` past it: the codec's chroma turns some of a pure red's hues past
    0) are looked for inside a search window around the predicted position (the last one
    plus the last frame's motion), or, at the start, around where the tip rests
    (``rest_px``, from the rig) and then in the whole view, as also once a window widened by
    lost frames has outgrown it. The view is the region of interest
    ``roi_px`` when one is given: nothing outside it is ever looked at.

    Of the blobs (8-connected components of at least ``TOL.marker_min_area_px`` pixels), only
    round ones can be the marker: a blob that fills less than ``TOL.marker_min_roundness`` of
    the circle about its bounding box (a dot ≈ 1, a dot smeared by a moving shutter ≈ 0.6, an
    electrode lead or a cable ≪ 0.3) is left out. Nor can a static blob of the marker's
    colour: the first ``TOL.marker_background_frames`` frames (the run's rest, before the
    voltage step) give a background model, the pixels of the marker's colour in most of them
    away from where the tip was, and those pixels never count towards a blob afterwards. Of
    the blobs left, the one whose area is closest to the marker's and that lies nearest the
    prediction wins.

    Its centre is the centroid of the blob widened by ``TOL.marker_rim_px``, each pixel weighed
    by its chroma less ``TOL.marker_chroma_floor``: over a grey background the chroma grows
    linearly with the share of the pixel the marker covers, so the anti-aliased rim counts for
    what it holds (a binary mask of the range, by contrast, takes in more of the rim where the
    background is dark, and was measured to be biased by 0.2 px towards the strip).

    Parameters
    ----------
    hsv_low, hsv_high : (3,) int
        Range of the marker's colour in OpenCV's 8-bit HSV (H in 0–179, S and V in 0–255),
        both ends included. ``hsv_low[0] > hsv_high[0]`` wraps the hue through 0, for red.
    initial_px : (2,) float, px, optional
        Where the marker is in the first frame; the first search is then a window around
        it instead of the whole frame.
    rest_px : (2,) float, px, optional
        Where the rig puts the tip at rest in this view: the first search is a window of
        half-size ``TOL.marker_rest_window_px`` (at 640×480, scaled with the frame) around it,
        then the whole view when nothing is found there (a rig placed wrongly still tracks;
        the quality gates tell). When the first frames find nothing there, the still tip
        is in the background model with any still blob of its colour: of the round ones,
        the one that moves off where it stood is the tip, and its frames since the first
        are revised to where it was in each (one that never moves is never taken).
    roi_px : (4,) float, px, optional
        ``[u0, v0, u1, v1]``: the region the marker is looked for in, both ends of each
        range included up to the pixel; the whole frame when not given.
    """

    def __init__(self, hsv_low, hsv_high, *, initial_px=None, rest_px=None, roi_px=None) -> None:
        low = _hsv(hsv_low, "hsv_low")
        high = _hsv(hsv_high, "hsv_high")
        if low[1] > high[1] or low[2] > high[2]:
            raise ValueError(f"hsv_low {low} must not exceed hsv_high {high} in S and V")
        self._ranges = _hue_ranges(low, high, 0)
        # a blob holds pixels in the range, and those beside them whose hue is a little past
        # it (the codec's half-resolution chroma turns some of a pure red's hues past 0)
        self._wide = _hue_ranges(low, high, TOL.marker_hue_slack)
        last = None if initial_px is None else _point(initial_px, "initial_px")
        self._last = None if last is None else (float(last[0]), float(last[1]))
        rest = None if rest_px is None else _point(rest_px, "rest_px")
        self._rest = None if rest is None else (float(rest[0]), float(rest[1]))
        self._roi = None if roi_px is None else _box(roi_px, "roi_px")
        self._velocity = (0.0, 0.0)  # px per frame
        self._since = 1  # frames since the last position: 1 when the last frame was found
        self._area = 0.0  # the marker's area, px, a running mean over found frames; 0: none yet
        # the area its chroma covers, px (a running mean, measured once there is a static
        # background); 0: none yet
        self._covered = 0.0
        self._full = 0.0  # the chroma weight of a pixel it covers whole, the last measured
        self._close = np.ones((3, 3), np.uint8)
        self._rim = cv2.getStructuringElement(
            cv2.MORPH_RECT, (2 * TOL.marker_rim_px + 1, 2 * TOL.marker_rim_px + 1)
        )
        self._frames = 0  # frames seen
        # the background model: per pixel of the view, in how many of the first frames it
        # had the marker's colour; then (once built) the static pixels of that colour
        self._counts: np.ndarray | None = None
        self._static: np.ndarray | None = None
        self._tips: list[tuple[float, float]] = []  # the tip in the first frames
        # until the marker is first seen whole clear of static pixels of its colour (a lead
        # it rests on), the frames' crops about where it rests, [frame, BGR crop, to revise]
        self._history: list[list] | None = None if self._rest is None else []
        self._box = (0, 0, 0, 0)  # the crops' pixels, (x0, y0, x1, y1)
        # while the first frames find no tip where the rig puts it at rest: each frame's
        # crops of its round blobs of the marker's colour, [(frame, x0, y0, BGR crop)]
        self._seen: list[list[tuple[int, int, int, np.ndarray]]] | None = (
            None if self._rest is None else []
        )
        # then the round static blobs, one of which may be the still tip (the rig placed
        # wrongly): a :class:`_Suspect` each, until one moves or the tip is found elsewhere
        self._suspects: list[_Suspect] | None = None
        # a learning frame's mask of the marker's colour (view px), and at the last of them,
        # while nothing has been found, the static pixels before the tip is taken out
        self._learning: tuple[np.ndarray, np.ndarray | None] | None = None
        #: frames whose position was revised once the marker was seen whole: {frame: (px,
        #: confidence)}; ``track_marker`` applies them
        self.revised: dict[int, tuple[np.ndarray, float]] = {}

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
        if self._frames == 0:
            self._view = _view(self._roi, width, height)
        self._frames += 1
        learning = self._frames <= TOL.marker_background_frames
        if learning:
            self._learn_background(image)
        if self._history is not None:
            self._remember(image)
        x0, y0, x1, y1 = self._view
        whole = float(max(x1 - x0, y1 - y0))
        if self._last is None:
            found = None
            if self._rest is not None:
                scale = min(width / _SURFACE_FRAME[0], height / _SURFACE_FRAME[1])
                found = self._search(
                    image,
                    self._rest,
                    scale * TOL.marker_rest_window_px,
                    self._rest,
                    within=scale * TOL.marker_rest_reach_px,
                )
            if found is None and self._suspects and not learning:
                found = self._follow_suspects(image)
            # the whole view only once the background is known: before, a round piece of a
            # lead of the marker's colour could be taken for it
            if found is None and not (learning and self._rest is not None):
                found = self._search(image, ((x0 + x1) / 2, (y0 + y1) / 2), whole, None, clear=True)
            if found is not None:
                self._seen = self._suspects = self._learning = None
            elif self._seen is not None and self._learning is not None:
                mask, static = self._learning
                self._seen.append(self._round_crops(image, mask))
                if static is not None:
                    self._suspects = self._find_suspects(static)
                    self._seen = self._learning = None
        else:
            du, dv = self._velocity
            prediction = (
                min(max(self._last[0] + du * self._since, x0), x1 - 1.0),
                min(max(self._last[1] + dv * self._since, y0), y1 - 1.0),
            )
            growth = TOL.window_growth ** (self._since - 1)
            # the window holds the marker whatever its size in px (at 1080p, 4 times 480p's)
            radius = math.sqrt(self._area / math.pi)
            half = (TOL.marker_window_px + radius + math.hypot(du, dv)) * growth
            found = self._search(image, prediction, half, prediction)
        if found is None:
            if self._history is not None:
                self._history[-1][2] = True
            return self._lose()
        u, v, area, confidence = found
        if self._history is not None:
            if area is None:
                self._history[-1][2] = True
            elif self._static is not None:
                # seen whole, clear of the static pixels: the frames before can be revised
                self._revise(image, area)
        if area is None:
            pass  # the marker is partly hidden: its area is not all in view
        elif self._area == 0:
            self._area = area
        else:
            self._area += TOL.marker_area_smoothing * (area - self._area)
        if self._last is not None:
            self._velocity = ((u - self._last[0]) / self._since, (v - self._last[1]) / self._since)
        self._last, self._since = (u, v), 1
        if self._frames <= TOL.marker_background_frames:
            self._tips.append((u, v))
        return np.array([u, v]), confidence

    def _remember(self, image: np.ndarray) -> None:
        """Keep this frame's crop about the rest tip, for :meth:`_revise`."""
        if self._frames == 1:
            height, width = image.shape[:2]
            scale = min(width / _SURFACE_FRAME[0], height / _SURFACE_FRAME[1])
            half = scale * (TOL.marker_rest_window_px + TOL.marker_window_px)
            vx0, vy0, vx1, vy1 = self._view
            u, v = self._rest
            self._box = (
                min(max(int(u - half), vx0), vx1),
                min(max(int(v - half), vy0), vy1),
                max(min(int(u + half) + 1, vx1), vx0),
                max(min(int(v + half) + 1, vy1), vy0),
            )
        x0, y0, x1, y1 = self._box
        if len(self._history) >= TOL.marker_history_frames or x1 <= x0 or y1 <= y0:
            self._history = None
            return
        self._history.append([self._frames - 1, image[y0:y1, x0:x1].copy(), False])

    def _revise(self, image: np.ndarray, area: float) -> None:
        """The frames kept by :meth:`_remember` where the marker was not found whole: its
        centre as the disc of its now known size that best covers it, the pixels of its
        colour that are static (in it in the first frames and still now it has moved away:
        the lead it rested on) saying nothing; lost where no disc covers it."""
        history, self._history = self._history, None
        if self._covered <= 0 or self._full <= 0:
            return
        x0, y0, x1, y1 = self._box
        vx0, vy0 = self._view[:2]
        static = self._static[y0 - vy0 : y1 - vy0, x0 - vx0 : x1 - vx0] > 0
        static &= self._mask(cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2HSV)) > 0
        for index, crop, pending in history:
            if not pending:
                continue
            weight = _chroma(cv2.cvtColor(crop, cv2.COLOR_BGR2HSV))
            found = _disc_fit(weight, static, self._full, math.sqrt(self._covered / math.pi))
            if found is not None:
                u, v, cover = found
                self.revised[index] = (np.array([u + x0, v + y0]), cover)

    def _search(self, image, centre, half, prediction, within=math.inf, clear=False):
        """The marker in a window of half-size ``half`` about ``centre``, at most ``within``
        px from the prediction: (u, v, area or None when part of it is hidden, confidence),
        or None when no blob there is the marker. ``clear``: nor is a blob touching static
        pixels of its colour (the speckle at a lead's edge, when nothing says where the
        marker is)."""
        vx0, vy0, vx1, vy1 = self._view
        while True:
            if 2 * half >= max(vx1 - vx0, vy1 - vy0):
                x0, y0, x1, y1 = vx0, vy0, vx1, vy1
            else:
                x0, y0 = max(int(centre[0] - half), vx0), max(int(centre[1] - half), vy0)
                x1 = min(int(centre[0] + half) + 1, vx1)
                y1 = min(int(centre[1] + half) + 1, vy1)
            if x1 <= x0 or y1 <= y0:
                return None
            hsv = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2HSV)
            found = self._best_blob(hsv, (x0, y0), prediction, half, within)
            if found is None:
                return None
            labels, stat, centroid, label, confidence = found
            x, y, w, h = stat[:4].tolist()
            cut = (
                (x == 0 and x0 > vx0)
                or (y == 0 and y0 > vy0)
                or (x + w == x1 - x0 and x1 < vx1)
                or (y + h == y1 - y0 and y1 < vy1)
            )
            if not cut:
                break
            # the blob runs over the window's edge (a jump the prediction missed): look
            # again in a wider window centred on it, so the centroid sees all of it
            centre = (centroid[0] + x0, centroid[1] + y0)
            half *= TOL.window_growth
        area = float(stat[cv2.CC_STAT_AREA])
        if self._touches_static(labels, stat, label, (x0, y0)):
            if clear:
                return None
            # the marker passes over static pixels of its colour, which took some of its own:
            # neither its area nor (without its size) its centroid is all its own
            x, y, w, h = stat[:4].tolist()
            centre = self._disc_centre(image, (x + x0, y + y0, w, h))
            if centre is None:
                centre = self._free_circle(labels, stat, label, (x0, y0))
            if centre is not None:
                return centre[0], centre[1], None, confidence
            u, v = self._centroid(hsv, labels, stat, label, centroid)
            return u + x0, v + y0, None, confidence
        u, v = self._centroid(hsv, labels, stat, label, centroid)
        return u + x0, v + y0, area, confidence

    def _mask(self, hsv: np.ndarray, ranges=None) -> np.ndarray:
        """The pixels of the marker's colour: in the range widened by the hue's slack, or in
        ``ranges``."""
        ranges = self._wide if ranges is None else ranges
        mask = cv2.inRange(hsv, *ranges[0])
        if len(ranges) > 1:
            mask = cv2.bitwise_or(mask, cv2.inRange(hsv, *ranges[1]))
        return mask

    def _learn_background(self, image: np.ndarray) -> None:
        """Count the view's pixels of the marker's colour; after the first frames, keep the
        ones that stayed that colour, away from the tip, as the static background."""
        x0, y0, x1, y1 = self._view
        mask = self._mask(cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2HSV))
        if self._counts is None:
            self._counts = np.zeros(mask.shape, np.uint8)
        self._counts += mask > 0
        self._learning = None if self._seen is None else (mask, None)
        if self._frames < TOL.marker_background_frames:
            return
        static = (self._counts * 2 > self._frames).view(np.uint8) * 255
        self._counts = None
        if self._seen is not None:
            self._learning = (mask, static.copy())  # the still tip's pixels among them
        # the tip was still as well: its pixels, and a margin for its rim and a slight
        # sway, are not the background
        radius = math.sqrt(max(self._area, TOL.marker_min_area_px) / math.pi)
        radius = math.ceil(radius + 2 * TOL.marker_rim_px + 2)
        for u, v in self._tips:
            cv2.circle(static, (round(u) - x0, round(v) - y0), radius, 0, -1)
        # the rim of a static blob may fall in and out of the range from frame to frame
        static = cv2.dilate(static, self._rim)
        self._static = static if static.any() else None
        if self._static is None:
            self._history = None  # nothing static to revise the first frames for

    def _round_crops(self, image, mask) -> list[tuple[int, int, int, np.ndarray]]:
        """This learning frame's crops (with their rims) of the view's round blobs of the
        marker's colour: ``(frame, x0, y0, BGR crop)``, frame px."""
        closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._close)
        _, _, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
        x0, y0, x1, y1 = self._view
        reach = TOL.marker_rim_px + 1
        crops = []
        for x, y, w, h, area in stats[1:].tolist():
            if area < TOL.marker_min_area_px:
                continue
            if area < TOL.marker_min_roundness * 0.25 * math.pi * max(w, h) ** 2:
                continue
            xa, ya = max(x0 + x - reach, x0), max(y0 + y - reach, y0)
            xb, yb = min(x0 + x + w + reach, x1), min(y0 + y + h + reach, y1)
            crops.append((self._frames - 1, xa, ya, image[ya:yb, xa:xb].copy()))
        return crops

    def _find_suspects(self, static: np.ndarray) -> list[_Suspect]:
        """The round blobs of the static background (``static``, view px) that may be the
        tip, still where the rig does not put it: each with its learning frames' crops, the
        nearest ``TOL.marker_max_suspects`` to the rest tip."""
        x0, y0 = self._view[:2]
        count, labels, stats, centroids = cv2.connectedComponentsWithStats(static, connectivity=8)
        suspects = []
        for k in range(1, count):
            x, y, w, h, area = stats[k].tolist()
            if area < TOL.marker_min_area_px:
                continue
            if area < TOL.marker_min_roundness * 0.25 * math.pi * max(w, h) ** 2:
                continue
            centre = (float(centroids[k, 0]) + x0, float(centroids[k, 1]) + y0)
            footprint = (labels[y : y + h, x : x + w] == k).view(np.uint8)
            suspect = _Suspect(centre, (x + x0, y + y0), footprint)
            for crops in self._seen:
                for frame, xa, ya, crop in crops:
                    xb, yb = xa + crop.shape[1], ya + crop.shape[0]
                    if xa <= centre[0] < xb and ya <= centre[1] < yb:
                        suspect.history.append((frame, xa, ya, crop))
                        break
            rest = self._blob_at(suspect.history[-1], centre) if suspect.history else None
            if rest is None:
                continue
            suspect.rest, suspect.last, suspect.area = rest[:2], rest[:2], rest[2]
            suspects.append(suspect)
        suspects.sort(key=lambda s: math.dist(s.rest, self._rest))
        return suspects[: TOL.marker_max_suspects] or None

    def _follow_suspects(self, image: np.ndarray):
        """The tip as the static blob that has started to move, as :meth:`_search` finds
        it, or None while none has: a blob of the suspect's size and shape at least
        ``TOL.marker_suspect_move_px`` (at 640×480) from where it stood all the first frames
        (a blob of the marker's colour that never moves is never the tip; one that a passing
        strip hides in part shrinks, and is not taken either). Its frames since the first
        (the first ``TOL.marker_history_frames`` of them) are revised to where it was in
        each, and its footprint leaves the background."""
        height, width = image.shape[:2]
        scale = min(width / _SURFACE_FRAME[0], height / _SURFACE_FRAME[1])
        margin = math.ceil(scale * TOL.marker_window_px) + TOL.marker_rim_px + 1
        vx0, vy0, vx1, vy1 = self._view
        for suspect in self._suspects:
            h, w = suspect.footprint.shape
            xa, ya = max(suspect.origin[0] - margin, vx0), max(suspect.origin[1] - margin, vy0)
            xb = min(suspect.origin[0] + w + margin, vx1)
            yb = min(suspect.origin[1] + h + margin, vy1)
            kept = (self._frames - 1, xa, ya, image[ya:yb, xa:xb])
            blob = self._blob_at(kept, suspect.last)
            if len(suspect.history) < TOL.marker_history_frames:
                suspect.history.append((*kept[:3], kept[3].copy()))
            if blob is None:
                continue
            u, v, area, _ = blob
            suspect.last = (u, v)
            ratio = area / suspect.area
            if not 1 / TOL.marker_suspect_area_ratio <= ratio <= TOL.marker_suspect_area_ratio:
                continue
            if math.dist((u, v), suspect.rest) < scale * TOL.marker_suspect_move_px:
                continue
            # it moves: the tip, still where it stood in the first frames
            self._history = None  # the crops about the rest tip say nothing of it
            self._suspects = None
            fx, fy = suspect.origin[0] - vx0, suspect.origin[1] - vy0
            footprint = np.zeros_like(self._static)
            footprint[fy : fy + h, fx : fx + w] = suspect.footprint
            # with the rim the background model was widened by
            self._static[cv2.dilate(footprint, self._rim) > 0] = 0
            self._static = self._static if self._static.any() else None
            previous = suspect.rest
            for frame, *crop in suspect.history:
                if frame == kept[0]:
                    break
                found = self._blob_at((frame, *crop), previous)
                if found is not None:
                    previous = found[:2]
                    self.revised[frame] = (np.array(previous), found[3])
            found = self._search(image, (u, v), margin, (u, v))
            last = self.revised.get(kept[0] - 1)
            if found is not None and last is not None:
                self._last, self._since = (float(last[0][0]), float(last[0][1])), 1
            return found
        return None

    def _blob_at(self, kept, near):
        """The round blob of the marker's colour in a kept crop ``(frame, x0, y0, BGR)``
        nearest ``near`` (frame px), the background model left aside: ``(u, v, area,
        confidence)``, frame px, or None."""
        _, xa, ya, crop = kept
        hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
        half = float(max(crop.shape[:2]))
        found = self._best_blob(hsv, (xa, ya), near, half, background=False)
        if found is None:
            return None
        labels, stat, centroid, label, confidence = found
        u, v = self._centroid(hsv, labels, stat, label, centroid, measure=False)
        return u + xa, v + ya, float(stat[cv2.CC_STAT_AREA]), confidence

    def _best_blob(self, hsv, origin, prediction, half, within=math.inf, background=True):
        """The blob most like the marker in an HSV window, or None when there is none;
        ``background``: the static pixels of its colour are not the marker's.

        Returns the labels image, the blob's stats row, centroid (window px), label and the
        confidence of the choice.
        """
        # closed: noise and the codec's half-resolution chroma leave pin-holes in the blob
        # (and noise turns some of a pure red's hues past 0, out of a 0–10 range)
        mask = cv2.morphologyEx(self._mask(hsv), cv2.MORPH_CLOSE, self._close)
        background = background and self._static is not None
        if background:
            # the background's own pixels of the marker's colour are never the marker's
            vx0, vy0 = self._view[:2]
            x0, y0 = origin[0] - vx0, origin[1] - vy0
            static = self._static[y0 : y0 + mask.shape[0], x0 : x0 + mask.shape[1]]
            mask = cv2.bitwise_and(mask, cv2.bitwise_not(static))
        # 16-bit labels take OpenCV's sequential path, 3× faster on a window than the 32-bit
        # default; a whole frame may hold more blobs than 16 bits count
        ltype = cv2.CV_16U if mask.size < 1 << 16 else cv2.CV_32S
        _, labels, stats, centroids = cv2.connectedComponentsWithStatsWithAlgorithm(
            mask, 8, ltype, cv2.CCL_DEFAULT
        )
        areas = stats[:, cv2.CC_STAT_AREA]
        # a blob of pixels only a little past the range is not of the marker's colour
        core = self._mask(hsv, self._ranges)
        cored = np.bincount(labels[core > 0], minlength=len(areas)) > 0
        extent = np.maximum(stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT])
        # the share of the circle about the bounding box the blob fills: a dot's pixels
        # fill about all of it, a lead's or a cable's a sliver
        roundness = areas / (0.25 * math.pi * np.maximum(extent, 1) ** 2)
        round_ = roundness >= TOL.marker_min_roundness
        if background and self._area > 0:
            # a blob beside static pixels of its colour may be the marker partly over them:
            # what is left of it need not look round
            beside = cv2.dilate(static, self._rim)
            round_ |= np.bincount(labels[beside > 0], minlength=len(areas)) > 0
        # nor is a speck a fraction of the marker's size, once that is known
        least = max(TOL.marker_min_area_px, TOL.marker_min_area_share * self._area)
        candidates = np.flatnonzero((areas[1:] >= least) & round_[1:] & cored[1:]) + 1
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
                if du * du + dv * dv > within * within:
                    continue
                score *= math.exp(-0.5 * (du * du + dv * dv) / (half * half))
            if score > best:
                best, runner_up, label = score, best, k
            elif score > runner_up:
                runner_up = score
        if best <= 0:
            return None
        confidence = min(max(best * (1.0 - runner_up / best), 0.0), 1.0)
        return labels, stats[label], centroids[label], label, confidence

    def _centroid(
        self, hsv, labels, stat, label: int, binary_centroid, measure=True
    ) -> tuple[float, float]:
        """Chroma-weighted centroid of blob ``label`` and its rim, in window pixels;
        ``measure``: the area its chroma covers updates the marker's."""
        rim = TOL.marker_rim_px
        x, y, w, h = stat[:4].tolist()
        xa, ya = max(x - rim, 0), max(y - rim, 0)
        xb, yb = min(x + w + rim, hsv.shape[1]), min(y + h + rim, hsv.shape[0])
        region = cv2.dilate((labels[ya:yb, xa:xb] == label).view(np.uint8), self._rim)
        weight = _chroma(hsv[ya:yb, xa:xb])
        weight *= region
        moments = cv2.moments(weight)
        mass = moments["m00"]
        if mass <= 0:
            return float(binary_centroid[0]), float(binary_centroid[1])
        if measure and self._static is not None:
            # the disc of a partly hidden marker (_disc_centre) has the area its chroma
            # covers: the thresholded blob leaves out the outer part of the anti-aliased rim
            full = _full_chroma(weight[labels[ya:yb, xa:xb] == label])
            if full > 0:
                self._full = full
                covered = mass / full
                if self._covered == 0:
                    self._covered = covered
                else:
                    self._covered += TOL.marker_area_smoothing * (covered - self._covered)
        return moments["m10"] / mass + xa, moments["m01"] / mass + ya

    def _touches_static(self, labels, stat, label: int, origin) -> bool:
        """Blob ``label`` (window ``origin``) and its rim reach static pixels of its colour."""
        if self._static is None:
            return False
        rim = TOL.marker_rim_px
        x, y, w, h = stat[:4].tolist()
        xa, ya = max(x - rim, 0), max(y - rim, 0)
        xb, yb = min(x + w + rim, labels.shape[1]), min(y + h + rim, labels.shape[0])
        region = cv2.dilate((labels[ya:yb, xa:xb] == label).view(np.uint8), self._rim)
        sx, sy = origin[0] - self._view[0], origin[1] - self._view[1]
        static = self._static[sy + ya : sy + yb, sx + xa : sx + xb]
        return cv2.countNonZero(cv2.bitwise_and(region, static)) > 0

    def _free_circle(self, labels, stat, label: int, origin) -> tuple[float, float] | None:
        """The centre of the circle through the outline of blob ``label`` where it borders
        no static pixels, frame px: a marker of a size not known yet, partly hidden; None
        when too little of its outline is free."""
        x, y, w, h = stat[:4].tolist()
        blob = (labels[y : y + h, x : x + w] == label).view(np.uint8)
        contours, _ = cv2.findContours(np.pad(blob, 1), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return None
        points = max(contours, key=len)[:, 0, :].astype(np.float64) - 1.0
        sx, sy = origin[0] - self._view[0] + x, origin[1] - self._view[1] + y
        rim = TOL.marker_rim_px + 1
        static = self._static[max(sy - rim, 0) : sy + h + rim, max(sx - rim, 0) : sx + w + rim]
        near = cv2.dilate(static, np.ones((2 * rim + 1, 2 * rim + 1), np.uint8))
        ox, oy = sx - max(sx - rim, 0), sy - max(sy - rim, 0)
        iu = np.clip(points[:, 0].astype(int) + ox, 0, near.shape[1] - 1)
        iv = np.clip(points[:, 1].astype(int) + oy, 0, near.shape[0] - 1)
        free = points[near[iv, iu] == 0]
        if len(free) < TOL.marker_min_free_outline:
            return None
        # Kåsa's fit: u² + v² + a·u + b·v + c = 0 in least squares
        design = np.column_stack([free, np.ones(len(free))])
        (a, b, c), *_ = np.linalg.lstsq(design, -(free**2).sum(axis=1), rcond=None)
        cu, cv = -a / 2, -b / 2
        radius = math.sqrt(max(cu * cu + cv * cv - c, 0.0))
        if not 0 < radius <= max(w, h):
            return None
        return cu + x + origin[0], cv + y + origin[1]

    def _disc_centre(self, image, box) -> tuple[float, float] | None:
        """Where a disc of the marker's area best covers a blob partly hidden by static
        pixels of its colour, frame px; None when the marker's size is not known yet.

        Each pixel says how much of it the marker covers (its chroma over the marker's
        full chroma, from −1 for none to +1 for all); static pixels say nothing. The disc,
        anti-aliased, is correlated with that over the blob's neighbourhood, and the peak,
        refined by a parabola, is its centre: the disc must cover the blob's visible part
        and no plain background, and may reach into the static pixels.
        """
        if self._covered <= 0:
            return None
        radius = math.sqrt(self._covered / math.pi)
        reach = math.ceil(2 * radius) + TOL.marker_rim_px + 1
        x, y, w, h = box
        vx0, vy0, vx1, vy1 = self._view
        xa, ya = max(x - reach, vx0), max(y - reach, vy0)
        xb, yb = min(x + w + reach, vx1), min(y + h + reach, vy1)
        weight = _chroma(cv2.cvtColor(image[ya:yb, xa:xb], cv2.COLOR_BGR2HSV))
        visible = weight[y - ya : y - ya + h, x - xa : x - xa + w]
        full = _full_chroma(visible[visible > 0])
        if full <= 0:
            return None
        static = self._static[ya - vy0 : yb - vy0, xa - vx0 : xb - vx0] > 0
        found = _disc_fit(weight, static, full, radius)
        return None if found is None else (found[0] + xa, found[1] + ya)

    def _lose(self) -> tuple[np.ndarray, float]:
        if self._last is not None:
            self._since += 1
        return np.full(2, np.nan), 0.0


class _Suspect:
    """A round static blob of the marker's colour that may be the still tip."""

    def __init__(self, centre, origin: tuple[int, int], footprint: np.ndarray) -> None:
        self.rest = self.last = centre  # where it stood, and was last seen, frame px
        self.area = 0.0  # its area at rest, px
        self.origin = origin  # the footprint's top-left pixel, frame px
        self.footprint = footprint  # its static pixels, uint8 0/1
        #: the crops it was looked for in, from the first frame: (frame, x0, y0, BGR crop)
        self.history: list[tuple[int, int, int, np.ndarray]] = []


def _disc_fit(weight: np.ndarray, unknown: np.ndarray, full: float, radius: float):
    """Where a disc of ``radius`` px best covers the marker in a crop's chroma ``weight``.

    Each pixel says how much of it the marker covers, from −1 (none) to +1 (all, chroma
    ``full``); pixels ``unknown`` (static ones of its colour) say nothing. The disc,
    anti-aliased, is correlated with that, and the peak, refined by a parabola, is its
    centre. Returns ``(u, v, cover)`` in crop px, ``cover`` the peak over the disc's area
    (1: all of it seen and the marker's), or None under ``TOL.marker_min_cover``.
    """
    cover = np.minimum(weight / full, 1.0) * 2.0 - 1.0
    cover[unknown] = 0.0
    k = math.ceil(radius) + 1
    offsets = np.arange(-k, k + 1, dtype=np.float32)
    distance = np.hypot(offsets[None, :], offsets[:, None])
    disc = np.clip(radius + 0.5 - distance, 0.0, 1.0)
    scores = cv2.filter2D(cover, cv2.CV_32F, disc, borderType=cv2.BORDER_CONSTANT)
    _, peak, _, (iu, iv) = cv2.minMaxLoc(scores)
    share = peak / float(disc.sum())
    if not share >= TOL.marker_min_cover:
        return None
    du, dv = _parabolic_peak(scores, iu, iv)
    return iu + du, iv + dv, min(share, 1.0)


def _full_chroma(weights: np.ndarray) -> float:
    """The chroma weight of a pixel the marker covers whole, from its blob's weights."""
    if weights.size == 0:
        return 0.0
    # the blob's inner pixels, not its brightest: noise and ringing make a few stand out
    return float(np.percentile(weights, 75))


def _chroma(hsv: np.ndarray) -> np.ndarray:
    """Each pixel's chroma less ``TOL.marker_chroma_floor``, at least 0, times 255: float32."""
    # chroma = max − min of B, G, R = S · V / 255 exactly up to the rounding of S
    weight = hsv[:, :, 1].astype(np.float32)
    weight *= hsv[:, :, 2]
    weight -= 255.0 * TOL.marker_chroma_floor
    np.maximum(weight, 0.0, out=weight)
    return weight


class MarkerlessTracker:
    """The tip's own surface, frame after frame, from its pixel in the first frame.

    A strip's end on a still background is where plain Lucas–Kanade fails: a window centred
    on the tip is half background, whose texture stays put, and half strip, whose end edge
    gives no hold along itself, so the track slides along the end and lags the motion (8–19
    px within a second on the synthetic videos). This tracker aligns instead only the tip's
    surface: the pixels whose level, smoothed, is within ``TOL.surface_grey_levels`` of the
    tip's own, with ``TOL.surface_rim_px`` around them for their outline, weighed by a
    Gaussian of σ ``TOL.surface_sigma_px`` about the tip. On a strip's end that is the end
    face (or the strip itself where the end is black throughout), not the background behind
    it nor the strip's other faces, whose motions differ. Those sizes are for 640×480 and
    scale with the frame (the same scene filmed at 1280×720 is 1.5 times larger in pixels).
    The level of a pixel is its grey plus ``TOL.surface_chroma_weight`` times its chroma
    (:func:`_levels`): a grey strip on a green cutting mat, or beside a blue cable, of its
    own grey differs from them in colour only.

    Given ``body_px``, points on the strip just behind the tip, the strip's colour is read
    there in the first frame, and what is aligned is its likeness to it (:func:`_likeness`):
    its silhouette, in which a cutting mat's grid, a cable or the strip's shadow on the
    bench are all flat. The whole Gaussian window is then the surface, with no outline to
    keep clear of a still background. The levels' surface chosen at the tip's pixel, the
    corner of the strip's end, lies mostly on such a bench, and at the onset of motion
    (5–6 px in a frame) its alignment stayed with the bench. Where the colour covers too
    little or too much of the window about the tip (``TOL.silhouette_min_share``,
    ``TOL.silhouette_max_share``: a shiny strip's highlight read as its colour), the levels
    are aligned as without ``body_px``.

    Each frame:

    1. a guess: pyramidal Lucas–Kanade from the last frame where the tip was found, checked
       by tracking back (a step whose forward–backward error is over ``TOL.lk_fb_max_px`` is
       refused), else the last position plus the last frame's motion;
    2. the surface of the key frame (the first, at first) is aligned to the frame from the
       guess by inverse-compositional Gauss–Newton (Baker & Matthews) over a rotation, a
       translation and a gain and offset of the levels (so that brightness drifts and
       the end's turning are followed); the tip is where the alignment puts the key's tip.
       While the tip moves, the pixels that have not changed since the last frame are the
       background's, and are left out of the surface's outline (:meth:`_still`): a
       textured bench that stays put would otherwise hold it back towards where the tip was;
    3. an alignment whose weighted correlation with the surface is under
       ``TOL.surface_min_ncc`` is not the tip: the key's surface is matched around the
       prediction by its core alone (:meth:`_match`: on a textured bench the tip can jump
       past the alignment's reach at the voltage step while its outline's background
       changes), and aligned from the match; failing that, the tip is re-detected by
       template matching
       (normalised cross-correlation with a patch of the last good frame, inside a window
       around the prediction that widens with each lost frame, refined to sub-pixel by a
       parabola through the peak, then aligned as above); a peak under
       ``TOL.template_min_score``, or an alignment under the floor, leaves the frame lost;
    4. once the aligned surface correlates less than ``TOL.surface_renew_ncc`` with the key,
       the current frame becomes the key, its surface's grey level carried over by the
       alignment's gain and offset rather than read again at a tip that may be a pixel off.

    Aligning to a key frame rather than to the previous frame keeps errors from adding up
    into drift while the surface looks the same.

    Parameters
    ----------
    initial_px : (2,) float, px
        The tip in the first frame (``tracking.initial_tip_px`` of the camera).
    roi_px : (4,) float, px, optional
        ``[u0, v0, u1, v1]``: the region the tip moves in; re-detection looks nowhere else,
        and a tip found outside it is lost.
    body_px : (N, 2) float, px, optional
        Points on the strip behind the tip in the first frame (the rest backbone's, through
        the camera, :func:`pipeline.rig.rest_body_px`): the strip's colour is read there,
        and its silhouette aligned rather than its levels (see below).
    """

    def __init__(self, initial_px, *, roi_px=None, body_px=None) -> None:
        u, v = _point(initial_px, "initial_px")
        self._initial = (float(u), float(v))
        self._roi = None if roi_px is None else _box(roi_px, "roi_px")
        self._body = None if body_px is None else _points(body_px, "body_px")
        #: the strip's BGR colour once its silhouette is what is aligned, float32 (3,)
        self._colour: np.ndarray | None = None
        self._view = (0, 0, 0, 0)  # the pixels looked at, set by the first frame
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
        self._scale = 1.0  # of the surface's sizes, set by the first frame's size
        self._surface_half = 0
        self._good: _Crop | None = None  # the last frame where the tip was found
        self._key: _Surface | None = None  # the surface aligned to each frame
        self._angle = 0.0  # the key's turn into the last frame, rad
        self._last = self._initial
        self._velocity = (0.0, 0.0)  # px per frame
        self._since = 1  # frames since the last position: 1 when the last frame was found
        self._previous: np.ndarray | None = None  # the last frame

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
            Weighted correlation of the aligned surface with the key's; 1 for the first frame
            (the given position); 0 when lost.
        """
        if self._key is None:
            self._view = _view(self._roi, image.shape[1], image.shape[0])
            crop = self._crop(image, self._initial)
            crop.tip = self._initial
            self._good = crop
            height, width = image.shape[:2]
            self._scale = min(width / _SURFACE_FRAME[0], height / _SURFACE_FRAME[1])
            # the crop holds the template turned by any angle, and the guess's margin
            self._surface_half = math.ceil(
                self._scale * (math.sqrt(2) * TOL.surface_half_px + TOL.lk_margin_px)
            )
            self._key = self._first_surface(image)
            self._previous = image
            return np.array(self._initial), 1.0
        prediction = (
            self._last[0] + self._velocity[0] * self._since,
            self._last[1] + self._velocity[1] * self._since,
        )
        found = None
        if self._since == 1:
            crop = self._crop(image, prediction)
            step = self._step(self._good, crop, prediction)
            aligned = self._align(image, prediction if step is None else step)
            if aligned is not None:
                found = self._found(crop, *aligned)
        if found is None:
            found = self._match(image, prediction)
        if found is None:
            found = self._redetect(image, prediction)
        self._previous = image
        return found

    def _crop(self, image: np.ndarray, centre: tuple[float, float]) -> _Crop:
        """A grey crop around ``centre``, of the one size LK needs, moved inside the frame."""
        height, width = image.shape[:2]
        side_u, side_v = min(2 * self._half + 1, width), min(2 * self._half + 1, height)
        u0 = min(max(round(centre[0]) - self._half, 0), width - side_u)
        v0 = min(max(round(centre[1]) - self._half, 0), height - side_v)
        grey = cv2.cvtColor(image[v0 : v0 + side_v, u0 : u0 + side_u], cv2.COLOR_BGR2GRAY)
        # LK matches grey levels, and a brightness change between the last good frame and
        # this one pulls it off the tip; crops brought to one mean level hold it off
        mean = cv2.mean(grey)[0]
        grey = cv2.addWeighted(grey, 1.0, grey, 0.0, _MID_GREY - mean)
        return _Crop(grey, u0, v0)

    def _grey(self, image: np.ndarray, centre: tuple[float, float]):
        """The crop's levels the surface is aligned in (:func:`_levels`), and its top-left
        pixel in the frame."""
        height, width = image.shape[:2]
        half = self._surface_half
        side_u, side_v = min(2 * half + 1, width), min(2 * half + 1, height)
        u0 = min(max(round(centre[0]) - half, 0), width - side_u)
        v0 = min(max(round(centre[1]) - half, 0), height - side_v)
        return self._levels(image[v0 : v0 + side_v, u0 : u0 + side_u]), (u0, v0)

    def _levels(self, bgr: np.ndarray) -> np.ndarray:
        """What the surface is aligned on: the strip's likeness (:func:`_likeness`) once its
        colour is known, smoothed by ``TOL.silhouette_blur_px`` (scaled with the frame), else
        the levels (:func:`_levels`).

        Unsmoothed, a likeness through H.264 (4:2:0: the colour at half the resolution, in
        blocks) is ragged along the strip's outline where the colour of the bench beside it
        bleeds in, and the alignment slid back along the strip (40–66 px RMS in the iso view
        at 1280×720); smoothed over the chroma's blocks, 3–7 px."""
        if self._colour is None:
            return _levels(bgr)
        sigma = self._scale * TOL.silhouette_blur_px
        return cv2.GaussianBlur(_likeness(bgr, self._colour), (0, 0), sigma)

    def _first_surface(self, image: np.ndarray) -> _Surface:
        """The first frame's surface: the strip's silhouette where its colour, read at
        ``body_px``, sets it apart about the tip, else its levels' surface."""
        self._colour = self._strip_colour(image)
        if self._colour is not None:
            grey, origin = self._grey(image, self._initial)
            surface = _Surface(grey, origin, self._initial, self._scale, silhouette=True)
            share = float((surface.weights * surface.template).sum() / surface.weights.sum())
            if TOL.silhouette_min_share <= share / 255.0 <= TOL.silhouette_max_share:
                return surface
            self._colour = None
        grey, origin = self._grey(image, self._initial)
        return _Surface(grey, origin, self._initial, self._scale)

    def _strip_colour(self, image: np.ndarray) -> np.ndarray | None:
        """The median BGR of the 3×3 pixels about each of ``body_px`` in the frame, float32;
        None without such points."""
        if self._body is None:
            return None
        height, width = image.shape[:2]
        samples = [
            cv2.getRectSubPix(image, (3, 3), (float(u), float(v))).reshape(-1, 3).mean(axis=0)
            for u, v in self._body
            if 1 <= u <= width - 2 and 1 <= v <= height - 2
        ]
        if not samples:
            return None
        return np.median(samples, axis=0).astype(np.float32)

    def _step(self, source: _Crop, target: _Crop, guess: tuple[float, float]):
        """LK from ``source``'s tip to ``target``, checked back: the tip (u, v) or None."""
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
        height, width = target.grey.shape
        if math.hypot(*(back - start)[0, 0].tolist()) > TOL.lk_fb_max_px or not (
            0 <= u <= width - 1 and 0 <= v <= height - 1
        ):
            return None
        return u + target.u0, v + target.v0

    def _align(self, image: np.ndarray, guess: tuple[float, float], matched: bool = False):
        """The key's surface aligned to the frame from ``guess``: (tip, correlation) or None.

        None when the aligned surface correlates less than ``TOL.surface_min_ncc`` with the
        key's, or puts the tip outside the frame; ``matched`` (the guess is where the
        surface's own pixels match, :meth:`_match`): the floor is
        ``TOL.surface_matched_ncc`` for an alignment that stays within
        ``TOL.surface_match_px`` of the guess. Renews the key when it correlates less than
        ``TOL.surface_renew_ncc``.
        """
        grey, origin = self._grey(image, guess)
        key = self._key
        start = (guess[0] - origin[0], guess[1] - origin[1])
        angle, (u, v), gain, offset, ncc = key.align(
            grey, self._angle, start, self._still(grey, origin)
        )
        tip = (u + origin[0], v + origin[1])
        x0, y0, x1, y1 = self._view
        floor = TOL.surface_min_ncc
        if matched and math.hypot(u - start[0], v - start[1]) <= self._scale * TOL.surface_match_px:
            floor = TOL.surface_matched_ncc
        # written so that NaN (an alignment gone astray) is refused too
        if not (ncc >= floor and x0 <= tip[0] <= x1 - 1 and y0 <= tip[1] <= y1 - 1):
            return None
        self._angle = angle
        if ncc < TOL.surface_renew_ncc:
            self._key = _Surface(
                grey,
                origin,
                tip,
                self._scale,
                gain * key.level + offset,
                silhouette=self._colour is not None,
            )
            self._angle = 0.0
        return tip, ncc

    def _still(self, grey: np.ndarray, origin) -> np.ndarray | None:
        """Where the crop ``grey`` (at ``origin``) has not changed since the last frame, as
        0/1 float32, while the tip moves; None while it is still, or at the start.

        Around a moving tip, what stays put is the background: a cluttered bench's texture
        that would hold the alignment back.
        """
        previous = self._previous
        if self._colour is not None:
            return None  # a silhouette's background is flat already
        if previous is None or math.hypot(*self._velocity) < self._scale * TOL.surface_moving_px:
            return None
        h, w = grey.shape
        before = _levels(previous[origin[1] : origin[1] + h, origin[0] : origin[0] + w])
        change = cv2.absdiff(grey, before)
        return (change < TOL.surface_still_levels).view(np.uint8).astype(np.float32)

    def _match(self, image: np.ndarray, prediction: tuple[float, float]):
        """The key's surface matched around the prediction by its own pixels, then aligned.

        On a textured bench the tip can jump past where Lucas–Kanade and the alignment
        reach (at the voltage step: 5–6 px in a frame) while its outline's background
        changes under it. Its core (the pixels of its level, not the outline) is matched
        instead, by normalised cross-correlation with it as the mask, in a window around
        the prediction that widens with each lost frame; a peak over
        ``TOL.surface_match_score`` is aligned from (:meth:`_align`, ``matched``). None when
        nothing matches.
        """
        key = self._key
        x0, y0, x1, y1 = self._view
        half = key.half + self._scale * TOL.template_window_px * TOL.window_growth ** (
            self._since - 1
        )
        u = min(max(prediction[0], x0), x1 - 1.0)
        v = min(max(prediction[1], y0), y1 - 1.0)
        u0, v0 = max(int(u - half), x0), max(int(v - half), y0)
        u1, v1 = min(int(u + half) + 2, x1), min(int(v + half) + 2, y1)
        side = 2 * key.half + 1
        if u1 - u0 < side or v1 - v0 < side:
            return None
        window = self._levels(image[v0:v1, u0:u1])
        scores = cv2.matchTemplate(window, key.template, cv2.TM_CCOEFF_NORMED, mask=key.core)
        # a masked correlation is not finite where the window under the mask is flat
        np.nan_to_num(scores, copy=False, nan=-1.0, posinf=-1.0, neginf=-1.0)
        _, peak, _, (iu, iv) = cv2.minMaxLoc(scores)
        if not peak >= TOL.surface_match_score:
            return None
        du, dv = _parabolic_peak(scores, iu, iv)
        centre = (u0 + iu + du + key.half, v0 + iv + dv + key.half)
        found = self._align(image, centre, matched=True)
        if found is None:
            return None
        return self._found(self._crop(image, found[0]), *found)

    def _redetect(self, image: np.ndarray, prediction: tuple[float, float]):
        """Template matching around the prediction, aligned; the frame is lost without a peak."""
        x0, y0, x1, y1 = self._view
        half = TOL.template_window_px * TOL.window_growth ** (self._since - 1)
        half += TOL.template_half_px
        if 2 * half >= max(x1 - x0, y1 - y0):
            u0, v0, u1, v1 = x0, y0, x1, y1
        else:
            u = min(max(prediction[0], x0), x1 - 1.0)
            v = min(max(prediction[1], y0), y1 - 1.0)
            u0, v0 = max(int(u - half), x0), max(int(v - half), y0)
            u1, v1 = min(int(u + half) + 2, x1), min(int(v + half) + 2, y1)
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
        found = self._align(image, centre)
        if found is None:
            return self._lose()
        return self._found(self._crop(image, found[0]), *found)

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


class _Surface:
    """The tip's surface in a key frame, ready to be aligned to other frames.

    Holds the template (the key frame's levels about the tip, :func:`_levels`, ``2·half + 1``
    square with ``half`` = ``scale · TOL.surface_half_px``), the weight of each of its
    pixels, and what inverse-compositional Gauss–Newton precomputes from them: the
    steepest-descent images of the rotation about the tip, the translation and the gain and
    offset of the levels, and the solve that turns a residual into a step of all five.

    Parameters
    ----------
    grey : (H, W) float32
        Levels (:func:`_levels`) of a crop of the key frame.
    origin : (2,) int
        The crop's top-left pixel in the frame.
    tip : (2,) float, px
        The tip in the frame.
    scale : float
        Of the surface's sizes in ``TOL`` (for 640×480): the frame's size over that.
    level : float, levels, optional
        The level of the tip's surface in the key frame; by default the median of the
        smoothed 3×3 pixels at the tip.
    silhouette : bool
        ``grey`` is the strip's likeness (:func:`_likeness`), not levels: the background is
        flat in it whatever lies on the bench, so every pixel of the template is the
        surface, weighed by the Gaussian alone (no core, no outline).
    """

    __slots__ = ("_descent", "_outline", "_solve", "core", "half", "level", "template", "weights")

    def __init__(
        self,
        grey: np.ndarray,
        origin,
        tip,
        scale: float,
        level: float | None = None,
        *,
        silhouette: bool = False,
    ) -> None:
        half = round(scale * TOL.surface_half_px)
        side = 2 * half + 1
        centre = (tip[0] - origin[0], tip[1] - origin[1])
        template = cv2.getRectSubPix(grey, (side, side), centre)
        smooth = cv2.GaussianBlur(template, (0, 0), scale * TOL.surface_blur_px)
        if level is None:
            level = float(np.median(smooth[half - 1 : half + 2, half - 1 : half + 2]))
        if silhouette:
            core = surface = np.ones_like(template)
        else:
            core = np.exp(-0.5 * ((smooth - level) / TOL.surface_grey_levels) ** 2)
            rim = 2 * round(scale * TOL.surface_rim_px) + 1
            surface = cv2.dilate(core, np.ones((rim, rim), np.uint8))
        offsets = np.arange(-half, half + 1, dtype=np.float32)
        x, y = np.meshgrid(offsets, offsets)
        weights = surface * np.exp(-0.5 * (x * x + y * y) / (scale * TOL.surface_sigma_px) ** 2)
        # Sobel's 3×3 kernel is 8 times the derivative
        gx = cv2.Sobel(template, cv2.CV_32F, 1, 0, ksize=3) / 8
        gy = cv2.Sobel(template, cv2.CV_32F, 0, 1, ksize=3) / 8
        descent = np.stack(
            [gx, gy, x * gy - y * gx, template, np.ones_like(template)], axis=-1, dtype=np.float64
        ).reshape(-1, 5)
        weighted = descent * weights.reshape(-1, 1)
        # pinv: a surface without contrast along some direction leaves that step at 0
        self._solve = (np.linalg.pinv(weighted.T @ descent) @ weighted.T).astype(np.float32)
        self._descent = descent
        # the outline's share of each pixel's weight: the part a still background may take
        self._outline = (surface - core) / np.maximum(surface, 1e-6)
        self.level = float(level)
        self.template = template
        self.weights = weights
        #: the weights of the tip's own pixels (not its outline), float32
        self.core = (weights * (1.0 - self._outline)).astype(np.float32)
        #: the template's half-size, px
        self.half = half

    def align(self, grey: np.ndarray, angle: float, tip, still: np.ndarray | None = None):
        """Align the surface to a crop of another frame, from a turn and a tip position.

        Parameters
        ----------
        grey : (H, W) float32
            Levels (:func:`_levels`) of a crop of the frame.
        angle : float, rad
            The surface's turn to start from.
        tip : (2,) float, px
            Where to start the tip from, in the crop.
        still : (H, W) float32 in {0, 1}, optional
            Pixels of the crop that have not changed since the last frame while the tip
            moved: the background. The surface's outline (not its core, the tip's own grey
            level) leaves them out, seen from where the alignment starts, so that a textured
            background's stillness does not hold it back; unless that would leave under
            ``TOL.surface_min_kept`` of its weight.

        Returns
        -------
        angle : float, rad
        tip : (2,) float, px
            In the crop.
        gain, offset : float
            Grey levels of the frame ≈ gain · key's + offset, on the surface.
        ncc : float
            Weighted correlation of the aligned frame with the key's surface.
        """
        u, v = float(tip[0]), float(tip[1])
        gain, offset = 1.0, 0.0
        solve, weights = self._solve, self.weights
        if still is not None:
            kept = self.weights * (1.0 - self._sample(still, angle, u, v))
            if kept.sum() >= TOL.surface_min_kept * self.weights.sum():
                weighted = self._descent * kept.reshape(-1, 1)
                solve = np.linalg.pinv(weighted.T @ self._descent) @ weighted.T
                solve, weights = solve.astype(np.float32), kept
        for _ in range(TOL.surface_iterations):
            sampled = self._sample(grey, angle, u, v)
            residual = sampled - (gain * self.template + offset)
            du, dv, dangle, dgain, doffset = (solve @ residual.reshape(-1)).tolist()
            gain += dgain
            offset += doffset
            # inverse composition: the frame's warp is followed by the inverse of the step,
            # a turn by −dangle about the tip after moving it by (−du, −dv) in its own axes
            c, s = math.cos(angle), math.sin(angle)
            cd, sd = math.cos(dangle), math.sin(dangle)
            back_u, back_v = -(cd * du + sd * dv), sd * du - cd * dv
            u += c * back_u - s * back_v
            v += s * back_u + c * back_v
            angle -= dangle
            if math.hypot(du, dv) < TOL.surface_epsilon_px:
                break
        sampled = self._sample(grey, angle, u, v)
        return angle, (u, v), gain, offset, _weighted_ncc(sampled, self.template, weights)

    def _sample(self, grey: np.ndarray, angle: float, u: float, v: float) -> np.ndarray:
        """The crop seen through the warp: template pixel (x, y) from R(angle)·(x, y) + tip."""
        half = self.half
        c, s = math.cos(angle), math.sin(angle)
        warp = np.array([[c, -s, u - half * (c - s)], [s, c, v - half * (s + c)]], dtype=np.float64)
        side = 2 * half + 1
        return cv2.warpAffine(
            grey,
            warp,
            (side, side),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )


def _levels(bgr: np.ndarray) -> np.ndarray:
    """The levels the markerless surface is chosen and aligned on: grey plus
    ``TOL.surface_chroma_weight`` times the chroma (max − min of B, G, R), float32.

    A grey strip over a green cutting mat or a blue cable of its own grey level differs
    from them in chroma only; both terms scale with the light, so a flicker stays a gain.
    """
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    chroma = cv2.subtract(bgr.max(axis=2), bgr.min(axis=2))
    return cv2.scaleAdd(chroma.astype(np.float32), TOL.surface_chroma_weight, grey)


def _likeness(bgr: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """How much each pixel looks like the strip: 255 · exp(−½ (d / σ)²), d the distance of its
    B, G, R from ``colour``'s and σ ``TOL.silhouette_colour_sigma``, float32.

    The strip is 255 in it and a bench of any other colour near 0: its silhouette, which a
    cutting mat's grid, a cable or the strip's shadow under it do not texture.

    >>> bgr = np.array([[[70, 75, 72], [60, 130, 60], [190, 190, 190]]], np.uint8)
    >>> _likeness(bgr, np.array([70, 75, 72], np.float32)).round().tolist()
    [[255.0, 4.0, 0.0]]
    """
    d = bgr.astype(np.float32)
    d -= colour
    d *= d
    # the channels added as sum(axis=2) adds them, (B + G) + R, bit for bit, at half its cost
    # (a reduction over an axis of three is mostly overhead; this runs on every frame)
    power = d[..., 0] + d[..., 1]
    power += d[..., 2]
    power *= -0.5 / TOL.silhouette_colour_sigma**2
    np.exp(power, out=power)
    power *= 255.0
    return power


def _weighted_ncc(a: np.ndarray, b: np.ndarray, weights: np.ndarray) -> float:
    """Normalised cross-correlation of two images, each pixel weighed."""
    total = float(weights.sum())
    if total <= 0:
        return 0.0
    da = a - float((weights * a).sum()) / total
    db = b - float((weights * b).sum()) / total
    denominator = math.sqrt(float((weights * da * da).sum()) * float((weights * db * db).sum()))
    if denominator <= 0:
        return 0.0
    return float((weights * da * db).sum()) / denominator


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
    rest_px=None,
    roi_px=None,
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
    rest_px : (2,) float, px, optional
        Where the rig puts the tip at rest in this view: the first search starts there.
    roi_px : (4,) float, px, optional
        ``[u0, v0, u1, v1]``: the only region looked at.
    progress : callable, optional
        ``progress(done, total)`` every ``PROGRESS_EVERY`` frames, and at the end with
        ``done == total ==`` the frames tracked.
    total : int, optional
        Frames expected, for ``progress``; ``len(frames)`` when it has one.

    Returns
    -------
    track : Track
    """
    tracker = MarkerTracker(
        hsv_low, hsv_high, initial_px=initial_px, rest_px=rest_px, roi_px=roi_px
    )
    return _run(tracker, frames, progress, total, tracker.revised)


def track_markerless(
    frames: Iterable[np.ndarray],
    initial_px,
    *,
    roi_px=None,
    body_px=None,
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
    roi_px : (4,) float, px, optional
        ``[u0, v0, u1, v1]``: the only region looked at.
    body_px : (N, 2) float, px, optional
        Points on the strip behind the tip in the first frame, where its colour is read.
    progress : callable, optional
        ``progress(done, total)`` every ``PROGRESS_EVERY`` frames, and at the end with
        ``done == total ==`` the frames tracked.
    total : int, optional
        Frames expected, for ``progress``; ``len(frames)`` when it has one.

    Returns
    -------
    track : Track
    """
    tracker = MarkerlessTracker(initial_px, roi_px=roi_px, body_px=body_px)
    return _run(tracker, frames, progress, total)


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


def _run(tracker, frames: Iterable[np.ndarray], progress, total: int | None, revised=None) -> Track:
    """The tracker over every frame; ``revised`` ({frame: (px, confidence)}, filled by the
    tracker as it goes) replaces what it said of some frames at first."""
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
    for index, (position, certainty) in (revised or {}).items():
        px[index], confidence[index] = position, certainty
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


def _hue_ranges(low, high, slack: int) -> list[tuple[tuple[int, int, int], tuple[int, int, int]]]:
    """``cv2.inRange`` bounds of an HSV range whose hue may wrap through 0, the hue widened
    by ``slack`` (OpenCV units) at either end."""
    width = (high[0] - low[0]) % (_HUE_MAX + 1) + 2 * slack
    if width >= _HUE_MAX:
        return [((0, low[1], low[2]), (_HUE_MAX, high[1], high[2]))]
    start, stop = (low[0] - slack) % (_HUE_MAX + 1), (high[0] + slack) % (_HUE_MAX + 1)
    if start <= stop:
        return [((start, low[1], low[2]), (stop, high[1], high[2]))]
    return [
        ((start, low[1], low[2]), (_HUE_MAX, high[1], high[2])),
        ((0, low[1], low[2]), (stop, high[1], high[2])),
    ]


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


def _box(value, name: str) -> tuple[float, float, float, float]:
    try:
        b = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        b = np.empty(0)
    if b.shape != (4,) or not np.all(np.isfinite(b)) or not (b[0] < b[2] and b[1] < b[3]):
        raise ValueError(f"{name} must be [u0, v0, u1, v1] px with u0 < u1, v0 < v1, got {value!r}")
    return float(b[0]), float(b[1]), float(b[2]), float(b[3])


def _view(roi, width: int, height: int) -> tuple[int, int, int, int]:
    """The pixels a tracker looks at, ``(x0, y0, x1, y1)`` (ends exclusive): the whole frame,
    or the pixels whose centres lie in the region ``roi`` ([u0, v0, u1, v1] px)."""
    if roi is None:
        return 0, 0, width, height
    x0, y0 = max(math.ceil(roi[0]), 0), max(math.ceil(roi[1]), 0)
    x1, y1 = min(math.floor(roi[2]) + 1, width), min(math.floor(roi[3]) + 1, height)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"roi_px {list(roi)} holds no pixel of the {width}x{height} frame")
    return x0, y0, x1, y1


def _point(value, name: str) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        p = np.empty(0)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be 2 finite numbers (u, v) px, got {value!r}")
    return p


def _points(value, name: str) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        p = np.empty(0)
    if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be a list of [u, v] px, finite, got {value!r}")
    return p
