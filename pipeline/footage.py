"""What a real lab's footage adds to the clean render (issue 10): the scene conditions.

``pipeline.render`` images the actuator alone on a plain backdrop. A lab's camera also sees
the bench the actuator stands over, with whatever lies on it, the strip's own shadow, its
shine, and the camera's own ways: the shutter's motion blur, mains flicker through a rolling
shutter. :class:`Conditions` says which of these a render has; :func:`lay_bench` builds the
static bench both views share, so that what lies on it is one object seen by two cameras.

None of them moves the truth: the tip marker is still drawn last (nothing hides it) centred on
the projected tip, and rolling-shutter rows differ in their light only, not in when the
geometry is seen (a global shutter for the shape). Motion blur is the exception that cannot
be avoided: the blurred marker's intensity centroid is the tip's mean pixel over the
exposure, centred on the frame's time, which differs from the projected tip by the curvature
of its path over the exposure: under 0.01 px but at the onset, where the velocity jumps from 0
and the frame at the onset's instant, half of whose exposure sees the motion, is ahead of its
truth by an eighth of the tip's travel over an exposure (0.3 px side, 0.6 px iso for the 17 mm
spiral at 3 V, 640×480, 1/60 s).

Everything is pure and deterministic for a seed.

The bench is a horizontal plane ``z = z_mm`` below the actuator's lowest point, white (the
backdrop's own look) with, as the conditions ask, a green cutting mat with its grid, a steel
ruler with millimetre ticks, cables, screws and a red electrode lead: flat decals painted into
one texture in the bench's own coordinates, each view's pixels looked up in it along their
rays, so both views agree on where everything lies.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, fields

import cv2
import numpy as np

from pipeline.actuator import Actuator
from pipeline.camera import Camera

#: the condition names of ``helixlab synth --conditions``, in the order they are documented
NAMES = ("red-lead", "clutter", "shadow", "motion-blur", "flicker", "specular")

#: the shutter of a camera at 1/60 s, the mains frequencies' light flicker (twice the mains)
DEFAULT_SHUTTER_S = 1 / 60
FLICKER_HZ = (100.0, 120.0)
DEFAULT_FLICKER_DEPTH = 0.06

#: the bench lies this far below the strip's lowest edge over the motion, mm
BENCH_GAP_MM = 1.0
#: half the side of the bench's texture, in outer diameters: both views' bench lies inside it
#: for the rig of ``pipeline.render.Rig`` (beyond it the bench is plain white)
BENCH_HALF_SIZE_OD = 4.0
#: the largest texture side, texels (4096² BGRA is 64 MiB, built once per run)
MAX_TEXELS = 4096
#: each view's bench is sampled at SUPERSAMPLE² points a pixel and area-averaged
BENCH_SUPERSAMPLE = 2
#: undistortion is exact on a grid this coarse, px, and interpolated between (the lens's
#: distortion is smooth: under 1e-4 px of error at this step)
UNDISTORT_STEP_PX = 8

#: the electrode lead: a tube of this diameter, its rim, body and highlight colours (BGR),
#: every one inside the marker's HSV range of docs/rig-and-metadata.md (H 0–10, S ≥ 120, V ≥ 80)
LEAD_DIAMETER_MM = 1.2
LEAD_BGR = ((18, 18, 120), (28, 28, 190), (80, 80, 235))

#: the cutting mat: colour, grid pitch and line widths (every second line is thicker), mm
MAT_BGR = (70, 112, 46)
MAT_LINE_BGR = (178, 200, 180)
MAT_HALF_SIZE_OD = 3.0
GRID_MM = 5.0
GRID_LINE_MM = (0.15, 0.3)
#: a steel ruler: width and length, mm, its colour and its ticks' (1, 5, 10 mm) lengths
RULER_MM = (16.0, 150.0)
RULER_BGR = (182, 186, 190)
RULER_TICKS_MM = (2.0, 3.5, 5.0)
RULER_TICK_WIDTH_MM = 0.15
#: cables (BGR, none of them red): black, dark grey, blue, yellow, white
CABLE_BGR = ((28, 28, 30), (55, 52, 50), (150, 90, 30), (40, 180, 205), (215, 215, 210))
CABLE_DIAMETER_MM = (1.0, 2.5)
CABLES = 4
#: screws: head radius range, mm, and how many
SCREW_RADIUS_MM = (1.0, 2.0)
SCREWS = 6

#: the drop shadow: the share of light it takes away at its core, and the angular radius of
#: the lamp (a soft shadow's penumbra grows with the strip's height over the bench), rad
SHADOW_DARKNESS = 0.45
LAMP_RADIUS_RAD = math.radians(5.0)

#: the shiny strip's highlights (Blinn–Phong): the peak a highlight adds, grey levels, its
#: exponent, and the lamp that makes them, low beside the side camera (the overhead light of
#: the Lambert shade cannot: the strip's broad faces are vertical)
SPECULAR_PEAK = 150.0
SHININESS = 12.0
SPECULAR_LIGHT = np.array([0.2, -1.0, 0.1]) / np.linalg.norm([0.2, -1.0, 0.1])

#: motion blur: sub-frames are added until the tip moves at most this far between two, px
#: (the marker's anti-aliased rim is a pixel wide, so steps of a pixel blend into a smear),
#: and at most this many a frame
BLUR_STEP_PX = 1.0
MAX_SUBFRAMES = 32


@dataclass(frozen=True)
class Conditions:
    """Which of a real lab's footage conditions a render has (all off: the clean render).

    Parameters
    ----------
    red_lead : bool
        An electrode lead of the marker's colour lying on the bench, across it behind the
        tip's path in both views and out of frame; static.
    clutter : bool
        A green cutting mat with its grid, a steel ruler with its ticks, cables and screws on
        the bench; static.
    shadow : bool
        The strip's (and clamp's) soft drop shadow on the bench, cast along the Lambert
        shade's light ``pipeline.render.LIGHT``; it moves with the strip.
    shutter_s : float, s
        Exposure of each frame, centred on its time: motion blur. 0 is an instant.
    flicker_hz : float, Hz
        Frequency of the light's flicker (twice the mains: 100 or 120); 0 for steady light.
    flicker_depth : float
        Amplitude of the light's flicker as a fraction of its brightness: an instant's
        exposure of each row sees the gain ``1 + depth·sin(2π f (t + (row − H/2)·line_s) +
        φ)``, ``line_s = 1/(fps·H)`` (the rows are read out over one frame period), φ a phase
        per camera from the seed. A shutter (``shutter_s``) averages the light over each
        row's exposure, as a camera does: the bands keep ``|sinc(f·shutter)|`` of the depth,
        17 % at 100 Hz and 1/60 s, none at 120 Hz and 1/60 s (why 60 Hz countries film at
        1/60 s).
    specular : bool
        A shiny strip: Blinn–Phong highlights (``SPECULAR_PEAK``, ``SHININESS``) from
        ``SPECULAR_LIGHT``, which move along the strip as it turns.
    """

    red_lead: bool = False
    clutter: bool = False
    shadow: bool = False
    shutter_s: float = 0.0
    flicker_hz: float = 0.0
    flicker_depth: float = DEFAULT_FLICKER_DEPTH
    specular: bool = False

    def __post_init__(self) -> None:
        for name in ("shutter_s", "flicker_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not (math.isfinite(self.flicker_depth) and 0 < self.flicker_depth < 1):
            raise ValueError(f"flicker_depth must be in (0, 1), got {self.flicker_depth!r}")

    @classmethod
    def named(
        cls,
        names: tuple[str, ...] | list[str],
        *,
        shutter_s: float = DEFAULT_SHUTTER_S,
        flicker_hz: float = FLICKER_HZ[0],
        flicker_depth: float = DEFAULT_FLICKER_DEPTH,
    ) -> Conditions:
        """The conditions ``names`` (of ``NAMES``) turn on, with their parameters.

        >>> Conditions.named(["shadow", "flicker"]).flicker_hz
        100.0
        """
        unknown = sorted(set(names) - set(NAMES))
        if unknown:
            raise ValueError(f"unknown conditions {', '.join(unknown)}; known: {', '.join(NAMES)}")
        on = set(names)
        return cls(
            red_lead="red-lead" in on,
            clutter="clutter" in on,
            shadow="shadow" in on,
            shutter_s=shutter_s if "motion-blur" in on else 0.0,
            flicker_hz=flicker_hz if "flicker" in on else 0.0,
            flicker_depth=flicker_depth,
            specular="specular" in on,
        )

    @property
    def names(self) -> tuple[str, ...]:
        """The names of the conditions that are on, in ``NAMES`` order."""
        on = (
            self.red_lead,
            self.clutter,
            self.shadow,
            self.shutter_s > 0,
            self.flicker_hz > 0,
            self.specular,
        )
        return tuple(name for name, flag in zip(NAMES, on, strict=True) if flag)

    @property
    def on_bench(self) -> bool:
        """Whether anything lies or falls on the bench (a :class:`Bench` is needed)."""
        return self.red_lead or self.clutter or self.shadow

    def to_dict(self) -> dict:
        """The fields, and ``names``, for truth.json."""
        return {"names": list(self.names), **{f.name: getattr(self, f.name) for f in fields(self)}}


@dataclass(frozen=True, eq=False)
class Bench:
    """The horizontal bench below the actuator and what lies on it, shared by both views.

    Parameters
    ----------
    z_mm : float, mm
        Height of the bench plane in the base frame.
    origin_mm : (2,) float, mm
        (x, y) of the texture's corner: texel (row i, column j) is centred on
        ``origin + (j + ½, i + ½)·texel_mm``.
    texel_mm : float, mm
    texture : (N, N, 4) uint8
        What lies on the bench: BGR premultiplied by alpha, and alpha; 0 where the bench is
        bare (white).
    """

    z_mm: float
    origin_mm: np.ndarray
    texel_mm: float
    texture: np.ndarray


def bench_height(envelope_mm: np.ndarray, actuator: Actuator) -> float:
    """The bench's height: ``BENCH_GAP_MM`` below the strip's lowest edge.

    Parameters
    ----------
    envelope_mm : (N, 3) float, mm
        Backbone points the motion sweeps (``pipeline.render.motion_envelope``).
    """
    lowest = float(np.asarray(envelope_mm, dtype=np.float64)[:, 2].min())
    return lowest - actuator.width_mm / 2 - BENCH_GAP_MM


def lay_bench(
    conditions: Conditions,
    actuator: Actuator,
    envelope_mm: np.ndarray,
    tip_path_mm: np.ndarray,
    cameras: dict[str, Camera],
    seed: int,
) -> Bench:
    """The bench of ``conditions``: its height, and the texture of what lies on it.

    The red lead runs across the bench through the bench points seen just beside the middle
    of the tip's path in each view (so it lies behind that path in both) and out of both
    views; the clutter is laid at random from ``seed``.

    Parameters
    ----------
    conditions : Conditions
    actuator : Actuator
    envelope_mm : (N, 3) float, mm
        Backbone points the motion sweeps.
    tip_path_mm : (T, 3) float, mm
        The tip over the motion, in time order.
    cameras : dict
        ``{"side": Camera, "iso": Camera}``.
    seed : int
    """
    envelope = np.asarray(envelope_mm, dtype=np.float64)
    z = bench_height(envelope, actuator)
    centre = (envelope[:, :2].min(axis=0) + envelope[:, :2].max(axis=0)) / 2
    half = BENCH_HALF_SIZE_OD * actuator.outer_diameter_mm
    # texels no larger than the finest pixel footprint on the bench near the actuator
    footprint = min(
        float(np.linalg.norm(c.centre_mm - [*centre, z])) / float(c.K[0, 0])
        for c in cameras.values()
    )
    n = min(MAX_TEXELS, math.ceil(2 * half / footprint))
    texel = 2 * half / n
    origin = centre - half
    texture = np.zeros((n, n, 4), np.uint8)
    paint = _Painter(texture, origin, texel)
    rng = np.random.default_rng([int(seed), zlib.crc32(b"bench")])
    if conditions.clutter:
        _lay_clutter(paint, rng, centre, actuator.outer_diameter_mm)
    if conditions.red_lead:
        points = _lead_path(z, np.asarray(tip_path_mm, dtype=np.float64), cameras, centre, half)
        for colour, share in zip(LEAD_BGR, (1.0, 0.7, 0.25), strict=True):
            paint.polyline(points, LEAD_DIAMETER_MM * share, colour)
    # premultiplied, so that looking the texture up between texels blends colours rightly
    weight = np.repeat(texture[..., 3:], 4, axis=2)
    weight[..., 3] = 255
    texture = cv2.multiply(texture, weight, scale=1 / 255)
    return Bench(z_mm=z, origin_mm=origin, texel_mm=texel, texture=texture)


class _Painter:
    """Draws on a bench texture in millimetres (anti-aliased, sub-texel vertices)."""

    SHIFT = 4

    def __init__(self, texture: np.ndarray, origin_mm: np.ndarray, texel_mm: float) -> None:
        self.texture, self.origin, self.texel = texture, origin_mm, texel_mm

    def _px(self, points_mm: np.ndarray) -> np.ndarray:
        px = (np.asarray(points_mm, dtype=np.float64) - self.origin) / self.texel - 0.5
        return np.rint(px * 2**self.SHIFT).astype(np.int32)

    def _width(self, mm: float) -> int:
        return max(1, round(mm / self.texel))

    def polygon(self, points_mm: np.ndarray, bgr: tuple) -> None:
        cv2.fillPoly(self.texture, [self._px(points_mm)], (*bgr, 255), cv2.LINE_AA, self.SHIFT)

    def polyline(self, points_mm: np.ndarray, width_mm: float, bgr: tuple) -> None:
        pts = self._px(points_mm)
        colour = (*bgr, 255)
        cv2.polylines(self.texture, [pts], False, colour, self._width(width_mm), cv2.LINE_AA, 4)
        # round ends, as a tube's
        for end in (pts[0], pts[-1]):
            radius = round(width_mm / 2 / self.texel * 2**self.SHIFT)
            cv2.circle(self.texture, tuple(int(v) for v in end), radius, colour, -1, cv2.LINE_AA, 4)

    def line(self, a_mm, b_mm, width_mm: float, bgr: tuple) -> None:
        self.polyline(np.array([a_mm, b_mm]), width_mm, bgr)

    def disc(self, centre_mm, radius_mm: float, bgr: tuple) -> None:
        c = self._px(np.asarray(centre_mm)[None])[0]
        r = round(radius_mm / self.texel * 2**self.SHIFT)
        cv2.circle(self.texture, (int(c[0]), int(c[1])), r, (*bgr, 255), -1, cv2.LINE_AA, 4)


def _rotation(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _lay_clutter(paint: _Painter, rng: np.random.Generator, centre: np.ndarray, od: float):
    """The cutting mat and its grid, a ruler, cables and screws (in that order, bottom up)."""
    turn = _rotation(rng.uniform(-0.15, 0.15))
    half = MAT_HALF_SIZE_OD * od
    corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    paint.polygon(centre + corners @ turn.T, MAT_BGR)
    offset = rng.uniform(0, GRID_MM, 2)
    for axis in (0, 1):
        for k, position in enumerate(np.arange(-half, half, GRID_MM) + offset[axis]):
            if abs(position) >= half:
                continue
            ends = np.array([[position, -half], [position, half]])
            if axis:
                ends = ends[:, ::-1]
            width = GRID_LINE_MM[k % 2]
            paint.line(*(centre + ends @ turn.T), width, MAT_LINE_BGR)
    # the ruler, across the mat beside the actuator, with its ticks along one edge
    angle = rng.uniform(0, np.pi)
    along, across = _rotation(angle) @ [1.0, 0.0], _rotation(angle) @ [0.0, 1.0]
    middle = centre + _rotation(rng.uniform(0, 2 * np.pi)) @ [rng.uniform(1.0, 1.8) * od, 0.0]
    width, length = RULER_MM
    ruler = [middle + a * along * length / 2 + b * across * width / 2 for a, b in _SQUARE]
    paint.polygon(np.array(ruler), RULER_BGR)
    edge = middle - across * width / 2
    for mm in range(int(length) + 1):
        tick = RULER_TICKS_MM[2 if mm % 10 == 0 else 1 if mm % 5 == 0 else 0]
        start = edge + along * (mm - length / 2)
        paint.line(start, start + across * tick, RULER_TICK_WIDTH_MM, (20, 20, 20))
    # cables: smooth curves from one side of the bench to another, none through the clamp
    for k in range(CABLES):
        colour = CABLE_BGR[k % len(CABLE_BGR)]
        diameter = rng.uniform(*CABLE_DIAMETER_MM)
        heading = rng.uniform(0, 2 * np.pi)
        start = centre + _rotation(heading) @ [5.0 * od, 0.0]
        end = centre + _rotation(heading + rng.uniform(2.2, 4.0)) @ [5.0 * od, 0.0]
        via = centre + rng.uniform(-2.0, 2.0, (2, 2)) * od
        points = _smooth(np.array([start, *via, end]))
        _tube(paint, points, diameter, colour)
    # screws: grey heads with a slot and a highlight
    for _ in range(SCREWS):
        at = centre + rng.uniform(-2.5, 2.5, 2) * od
        radius = rng.uniform(*SCREW_RADIUS_MM)
        paint.disc(at, radius, (95, 95, 100))
        paint.disc(at, 0.85 * radius, (150, 150, 156))
        slot = _rotation(rng.uniform(0, np.pi)) @ [0.7 * radius, 0.0]
        paint.line(at - slot, at + slot, 0.2 * radius, (45, 45, 48))
        paint.disc(at - 0.35 * radius, 0.22 * radius, (240, 240, 242))


_SQUARE = ((-1, -1), (1, -1), (1, 1), (-1, 1))


def _tube(paint: _Painter, points: np.ndarray, diameter_mm: float, bgr: tuple) -> None:
    """A cable: a darker rim, its body, and a highlight along its crown."""
    colour = np.asarray(bgr, dtype=np.float64)
    paint.polyline(points, diameter_mm, tuple(int(v) for v in 0.6 * colour))
    paint.polyline(points, 0.7 * diameter_mm, tuple(int(v) for v in colour))
    paint.polyline(points, 0.2 * diameter_mm, tuple(int(v) for v in 0.5 * colour + 120))


def _smooth(points: np.ndarray, per_segment: int = 40) -> np.ndarray:
    """A Catmull–Rom curve through ``points (P, 2)``, sampled ``per_segment`` times a span."""
    padded = np.concatenate([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]])
    t = np.linspace(0.0, 1.0, per_segment, endpoint=False)[:, None]
    out = []
    for k in range(len(points) - 1):
        p0, p1, p2, p3 = padded[k : k + 4]
        out.append(
            0.5
            * (
                2 * p1
                + (p2 - p0) * t
                + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                + (3 * p1 - p0 - 3 * p2 + p3) * t**3
            )
        )
    return np.concatenate([*out, points[-1:]])


def bench_point(camera: Camera, pixels: np.ndarray, z_mm: float) -> np.ndarray:
    """Where the rays through ``pixels (N, 2)`` meet the bench ``z = z_mm``: (N, 2) x, y, mm;
    NaN where a ray goes up, away from it."""
    normalised = camera.undistort(pixels)
    rays = np.column_stack([normalised, np.ones(len(normalised))]) @ camera.R
    centre = camera.centre_mm
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (z_mm - centre[2]) / rays[:, 2]
    depth[~(depth > 0)] = np.nan
    return centre[:2] + depth[:, None] * rays[:, :2]


def _lead_path(
    z_mm: float,
    tip_path_mm: np.ndarray,
    cameras: dict[str, Camera],
    centre: np.ndarray,
    half: float,
) -> np.ndarray:
    """The lead on the bench (P, 2) mm: through the bench points seen just beside the middle
    of the tip's path in each view (so it lies behind that path in both), straight on past the
    texture's edges both ways (so it leaves both views)."""
    via = []
    for camera in cameras.values():
        px = camera.project(tip_path_mm)
        # the middle of the path as the image sees it: half its length in pixels
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(px, axis=0), axis=1))])
        k = int(np.searchsorted(arc, arc[-1] / 2))
        direction = px[-1] - px[0]
        direction /= max(float(np.linalg.norm(direction)), 1e-9)
        # beside the path by what 2 mm at the tip look like
        scale = float(camera.K[0, 0]) / float(camera.to_camera(tip_path_mm[k : k + 1])[0, 2])
        beside = px[k] + np.array([-direction[1], direction[0]]) * 2.0 * scale
        point = bench_point(camera, beside[None], z_mm)[0]
        if np.all(np.isfinite(point)):
            via.append(point)
    if not via:  # no view sees the bench behind the tip (not with pipeline.render's Rig)
        via.append(centre)
    if len(via) == 1 or np.linalg.norm(via[1] - via[0]) < 1e-3 * half:
        via.append(via[0] + [0.0, 1.0])
    via.sort(key=lambda point: -point[1])  # the far end first: the lead runs to the front
    heading = (via[-1] - via[0]) / np.linalg.norm(via[-1] - via[0])
    ends = [via[0] - heading * 3 * half, via[-1] + heading * 3 * half]
    return _smooth(np.array([ends[0], *via, ends[1]]))


def bench_view(bench: Bench, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """What one camera sees of the bench, per pixel.

    Returns
    -------
    colour : (H, W, 4) float32
        The texture's BGR premultiplied by its alpha, and the alpha (0–1), area-averaged over
        ``BENCH_SUPERSAMPLE``² rays a pixel.
    on_bench : (H, W) float32
        The share of each pixel's rays that meet the bench plane (the shadow falls there).
    """
    width, height = camera.image_size
    n = BENCH_SUPERSAMPLE
    step = UNDISTORT_STEP_PX
    # exact rays on a coarse grid, bilinear between: the distortion is smooth
    gu = np.arange(0, width + step, step, dtype=np.float64)
    gv = np.arange(0, height + step, step, dtype=np.float64)
    grid = np.stack(np.meshgrid(gu, gv), axis=-1).reshape(-1, 2)
    normalised = camera.undistort(grid).reshape(len(gv), len(gu), 2).astype(np.float32)
    su = (np.arange(n * width) + 0.5) / n - 0.5
    sv = (np.arange(n * height) + 0.5) / n - 0.5
    map_u = np.broadcast_to((su / step).astype(np.float32), (n * height, n * width))
    map_v = np.broadcast_to((sv / step).astype(np.float32)[:, None], (n * height, n * width))
    xy = cv2.remap(normalised, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    x, y = xy[..., 0], xy[..., 1]
    # the ray (x, y, 1) in camera coordinates, in the world: Rᵀ(x, y, 1), one axis at a time
    r = camera.R.astype(np.float32)
    centre = camera.centre_mm
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(bench.z_mm - centre[2]) / (x * r[0, 2] + y * r[1, 2] + r[2, 2])
    hits = np.isfinite(depth) & (depth > 0)
    depth[~hits] = np.nan  # NaN maps outside the texture: transparent
    to_texel = np.float32(1.0 / bench.texel_mm)
    tx = (x * r[0, 0] + y * r[1, 0] + r[2, 0]) * depth
    tx += np.float32(centre[0] - bench.origin_mm[0])
    tx *= to_texel
    tx -= np.float32(0.5)
    ty = (x * r[0, 1] + y * r[1, 1] + r[2, 1]) * depth
    ty += np.float32(centre[1] - bench.origin_mm[1])
    ty *= to_texel
    ty -= np.float32(0.5)
    np.nan_to_num(tx, copy=False, nan=-10.0, posinf=-10.0, neginf=-10.0)
    np.nan_to_num(ty, copy=False, nan=-10.0, posinf=-10.0, neginf=-10.0)
    sampled = cv2.remap(bench.texture, tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    sampled = sampled.astype(np.float32)
    colour = cv2.resize(sampled, (width, height), interpolation=cv2.INTER_AREA)
    colour[..., 3] /= 255.0
    on_bench = cv2.resize(hits.astype(np.float32), (width, height), interpolation=cv2.INTER_AREA)
    return colour, on_bench


def shadow_on_bench(points_mm: np.ndarray, z_mm: float, light: np.ndarray) -> np.ndarray:
    """Points (N, 3) cast along the unit vector towards the ``light`` onto ``z = z_mm``.

    >>> shadow_on_bench(np.array([[0.0, 0.0, 1.0]]), -1.0, np.array([0.0, -0.6, 0.8]))
    array([[ 0. ,  1.5, -1. ]])
    """
    points = np.asarray(points_mm, dtype=np.float64)
    drop = (points[:, 2:] - z_mm) / light[2]
    cast = points - drop * light
    cast[:, 2] = z_mm
    return cast


def shadow_sigma_px(camera: Camera, z_mm: float, centre_mm: np.ndarray) -> float:
    """σ of the shadow's penumbra in one view, px: the lamp's angular radius times the strip's
    mean height over the bench, seen at the bench under the actuator."""
    point = np.array([centre_mm[0], centre_mm[1], z_mm])
    scale = float(camera.K[0, 0]) / float(camera.to_camera(point[None])[0, 2])
    return max(0.5, 0.5 * abs(z_mm) * math.tan(LAMP_RADIUS_RAD) * scale)


def exposure_offsets(shutter_s: float, step_px: np.ndarray) -> list[np.ndarray]:
    """Sub-frame times of each frame's exposure, relative to the frame's time, s.

    Parameters
    ----------
    shutter_s : float, s
        The exposure, centred on each frame's time.
    step_px : (F,) float, px
        How far the tip moves in the image over each frame's exposure.

    Returns
    -------
    offsets : list of (n_k,) float, s
        The midpoints of ``n_k`` equal slices of ``[−shutter/2, shutter/2]``, ``n_k`` enough
        that the tip moves at most ``BLUR_STEP_PX`` between two (at most ``MAX_SUBFRAMES``);
        ``[0.0]`` for a still frame (or no shutter).

    >>> [np.round(o, 4).tolist() for o in exposure_offsets(0.02, np.array([0.0, 2.4]))]
    [[0.0], [-0.0067, 0.0, 0.0067]]
    """
    if shutter_s <= 0:
        return [np.zeros(1) for _ in step_px]
    counts = np.clip(np.ceil(np.nan_to_num(step_px) / BLUR_STEP_PX), 1, MAX_SUBFRAMES)
    return [shutter_s * ((np.arange(n) + 0.5) / n - 0.5) for n in counts.astype(int)]


def flicker_gain(
    t_s: float,
    rows: int,
    line_s: float,
    conditions: Conditions,
    phase_rad: float,
    exposure_s: float = 0.0,
) -> np.ndarray:
    """Each row's gain under the flickering light, exposed for ``exposure_s`` around ``t_s``
    (rolling shutter: row r's exposure is centred ``(r − rows/2)·line_s`` later).

    Returns
    -------
    gain : (rows,) float32
        The light's mean over each row's exposure: ``1 + depth·sinc(f·exposure)·sin(2π f
        (t + (row − rows/2)·line_s) + phase)``, sinc(x) = sin(πx)/(πx).

    >>> c = Conditions(flicker_hz=100.0, flicker_depth=0.1)
    >>> round(float(np.ptp(flicker_gain(0.0, 300, 1e-4, c, 0.0))) / 2, 3)
    0.1
    >>> float(np.ptp(flicker_gain(0.0, 300, 1e-4, c, 0.0, exposure_s=0.01)))  # a period
    0.0
    """
    row_t = t_s + (np.arange(rows) - rows / 2) * line_s
    wave = np.sin(2 * np.pi * conditions.flicker_hz * row_t + phase_rad)
    depth = conditions.flicker_depth * np.sinc(conditions.flicker_hz * exposure_s)
    return (1.0 + depth * wave).astype(np.float32)
