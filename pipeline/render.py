"""Synthetic camera images of an actuation: the forward model seen through calibrated cameras.

A frame is the actuator's true strip (the closed strip of ``pipeline.mesh``, from the
cross-sections of Eq. 17), dark on a light, faintly textured background, with a dark clamp
post at the base frame's origin and, optionally, a red marker on the tip (the backbone point
s = 1), drawn last so that it is never hidden. Faces are drawn far to near with back faces
culled and a Lambert shade, so the strip's two sides and its edges differ slightly.
Everything is pure: arrays in, arrays out. A real lab's footage (a cluttered bench, a
same-coloured lead, the drop shadow, motion blur, flicker, a shiny strip) is added by
``ViewRenderer``'s ``conditions`` (``pipeline.footage``).

Sub-pixel fidelity is the point, since trackers are held to a few tenths of a pixel against
these images. Faces are filled 4× supersampled (vertices with fixed-point ``shift`` bits) in
their bounding box only and area-averaged down, so edges are anti-aliased and adjacent faces
leave no seams. The marker is the image of a sphere: a disc of the sphere's projected radius
centred on the projection of its centre, with an analytic anti-aliased edge, so its intensity
centroid is the projected tip to about 0.01 px. (A sphere's true perspective image is an
ellipse whose centre is off the projected centre by about (r/d)² times the centre's distance
from the principal point: for the 0.4 mm marker 18 mm from the 8.5 mm rig's cameras, 150 px
off-axis, 0.07 px. It is left out, so the truth is exactly the projected tip.)

Pixels follow ``cv2.projectPoints``: pixel (row i, column j) has its centre at u = j, v = i.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from pipeline.actuator import Actuator
from pipeline.camera import Camera, look_at
from pipeline.footage import (
    SHADOW_DARKNESS,
    SHININESS,
    SPECULAR_LIGHT,
    SPECULAR_PEAK,
    Bench,
    Conditions,
    bench_view,
    exposure_offsets,
    flicker_gain,
    shadow_on_bench,
    shadow_sigma_px,
)
from pipeline.kinematics import Helix, backbone, cross_section, stations, turning_rate
from pipeline.synthetic import StepResponse

#: the marker's colour, BGR; HSV (0, 220, 220) in OpenCV's ranges (H 0–179), inside the
#: example range of docs/rig-and-metadata.md, which ``MARKER_HSV`` repeats for metadata
MARKER_BGR = (30.0, 30.0, 220.0)
MARKER_HSV = {"hsv_low": [0, 120, 80], "hsv_high": [10, 255, 255]}

#: largest turn of the strip between two rendered stations; at the paper's scales (0.6 of
#: the frame's width per outer diameter) the chord's sagitta is then under 0.1 px
RENDER_MAX_TURN_RAD = math.radians(3.0)

#: the light of the Lambert shade (from above, in front of the side camera), and the grey
#: levels of an unlit and a fully lit face
LIGHT = np.array([-0.3, -0.5, 1.0]) / np.linalg.norm([-0.3, -0.5, 1.0])
STRIP_SHADE = (35.0, 85.0)
CLAMP_SHADE = (20.0, 60.0)

#: the background: a grey level, the peak-to-peak of a diagonal illumination gradient and the
#: σ of a smooth texture (grey levels); all far above the strip's shades
BACKGROUND_LEVEL = 200.0
BACKGROUND_GRADIENT = 24.0
BACKGROUND_TEXTURE = 3.0

#: sides of the clamp's polygonal cylinder
CLAMP_SIDES = 32

SUPERSAMPLE = 4
#: fractional bits of the fixed-point vertices given to cv2's polygon fill
SHIFT_BITS = 8


@dataclass(frozen=True)
class Style:
    """How an experiment is imaged.

    Parameters
    ----------
    noise_sigma : float, grey levels
        σ of Gaussian sensor noise added to each channel of each frame.
    blur_sigma_px : float, px
        σ of a Gaussian blur of the optics (before the noise); 0 for none.
    marker : bool
        Draw the red tip marker.
    marker_radius_mm : float, mm
        Radius of the marker sphere.
    """

    noise_sigma: float = 0.0
    blur_sigma_px: float = 0.0
    marker: bool = True
    marker_radius_mm: float = 0.4

    def __post_init__(self) -> None:
        for name in ("noise_sigma", "blur_sigma_px"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not (math.isfinite(self.marker_radius_mm) and self.marker_radius_mm > 0):
            raise ValueError(f"marker_radius_mm must be positive, got {self.marker_radius_mm!r}")


@dataclass(frozen=True)
class Rig:
    """Where the two cameras stand (README: a side and an oblique iso view).

    The side camera looks along +y at the centre of the motion, perpendicular to the x–z
    bending plane, z up: R = [[1, 0, 0], [0, 0, −1], [0, 1, 0]] as in the docs. The iso camera
    looks down at it from azimuth ``iso_azimuth_rad`` (from +x towards +y) and elevation
    ``iso_elevation_rad``, with radial distortion ``iso_k1``. Both stand ``distance_ratio``
    times the motion's largest extent away, their focal lengths chosen so that the motion
    fills ``fill`` of the frame.

    Parameters
    ----------
    image_size : (2,) int
        Width and height, px.
    fill : float
        Fraction of the frame's width or height (whichever binds) the motion spans.
    distance_ratio : float
        Camera distance over the motion's largest extent.
    iso_azimuth_rad, iso_elevation_rad : float, rad
    iso_k1 : float
        k1 of the iso camera's distortion [k1, 0, 0, 0, 0].
    """

    image_size: tuple[int, int] = (640, 480)
    fill: float = 0.6
    distance_ratio: float = 2.5
    iso_azimuth_rad: float = -math.pi / 4
    iso_elevation_rad: float = math.radians(35.0)
    iso_k1: float = -0.05


def clamp(actuator: Actuator, sides: int = CLAMP_SIDES) -> tuple[np.ndarray, np.ndarray]:
    """The clamp: a post around the origin holding the strip's inner end, as a closed prism.

    A cylinder of radius r1, so the backbone leaves it at its clamped end R(0) = (r1, 0, 0),
    reaching 0.5 mm above and below the strip; drawn as a ``sides``-gon prism whose caps are
    fans of quads.

    Returns
    -------
    vertices : (2·sides + 2, 3) float, mm
        The bottom ring, the top ring, then the bottom and top centres.
    quads : (Q, 4) int
        Faces wound counter-clockwise seen from outside.
    """
    if sides < 4 or sides % 2:
        raise ValueError(f"sides must be an even number >= 4, got {sides}")
    angle = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = actuator.inner_radius_mm * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    z = actuator.thickness_mm / 2 + 0.5
    vertices = np.concatenate(
        [
            np.column_stack([ring, np.full(sides, -z)]),
            np.column_stack([ring, np.full(sides, z)]),
            [[0.0, 0.0, -z], [0.0, 0.0, z]],
        ]
    )
    i = np.arange(sides)
    nxt = (i + 1) % sides
    walls = np.stack([i, nxt, nxt + sides, i + sides], axis=1)
    k = np.arange(0, sides, 2)
    fan = np.stack([k, k + 1, (k + 2) % sides], axis=1)
    bottom = np.column_stack([np.full(len(k), 2 * sides), fan[:, ::-1]])
    top = np.column_stack([np.full(len(k), 2 * sides + 1), fan + sides])
    return vertices, np.concatenate([walls, bottom, top])


def render_stations(helix: Helix, max_turn_rad: float = RENDER_MAX_TURN_RAD) -> np.ndarray:
    """Stations fine enough to draw every frame of ``helix``, shared by all of them.

    Parameters
    ----------
    helix : Helix
        Every shape to be drawn.
    max_turn_rad : float, rad
        Largest turn of the strip from one station to the next.

    Returns
    -------
    s : (M,) float in [0, 1]
    """
    # a chunk of frames at a time keeps memory flat in the run's length
    rate = max(float(turning_rate(helix[i : i + 64]).max()) for i in range(0, helix.frames, 64))
    return stations(max(1, math.ceil(1.05 * rate / max_turn_rad)))


def place_cameras(envelope_mm: np.ndarray, rig: Rig = Rig(), iso_offset_s: float = 0.0) -> dict:
    """The side and iso cameras of ``rig`` framing the points ``envelope_mm``.

    Parameters
    ----------
    envelope_mm : (N, 3) float, mm
        Points the motion sweeps (e.g. backbones at rest and settled, and the clamp's).
    rig : Rig
    iso_offset_s : float, s
        When the iso camera's first frame happened on the side camera's clock.

    Returns
    -------
    cameras : dict
        ``{"side": Camera, "iso": Camera}``.

    Examples
    --------
    >>> cams = place_cameras(np.array([[-8.5, -8.5, -4.0], [8.5, 8.5, 0.5]]))
    >>> cams["side"].R.round(12).tolist()
    [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    """
    points = np.asarray(envelope_mm, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
        raise ValueError(f"envelope_mm must have shape (N, 3), N >= 2, got {points.shape}")
    low, high = points.min(axis=0), points.max(axis=0)
    centre = (low + high) / 2
    distance = rig.distance_ratio * float((high - low).max())
    el, az = rig.iso_elevation_rad, rig.iso_azimuth_rad
    directions = {
        "side": np.array([0.0, -1.0, 0.0]),
        "iso": np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]),
    }
    width, height = rig.image_size
    cameras = {}
    for name, direction in directions.items():
        unit = look_at(
            centre + distance * direction, centre, [0, 0, 1], focal_px=1.0, image_size=(1, 1)
        )
        seen = unit.to_camera(points)
        span = np.ptp(seen[:, :2] / seen[:, 2:], axis=0)
        focal = rig.fill * min(width / span[0], height / span[1])
        camera = look_at(
            centre + distance * direction,
            centre,
            [0, 0, 1],
            focal_px=focal,
            image_size=(width, height),
            name=name,
            offset_s=iso_offset_s if name == "iso" else 0.0,
        )
        if name == "iso":
            camera = dataclasses.replace(camera, dist=np.array([rig.iso_k1, 0, 0, 0, 0]))
        cameras[name] = camera
    return cameras


def motion_cameras(
    actuator: Actuator, response: StepResponse, rig: Rig = Rig(), iso_offset_s: float = 0.0
) -> dict:
    """The rig's cameras framing everything an actuation sweeps: the clamp and the strip from
    rest to its settled shape.

    Parameters
    ----------
    actuator : Actuator
    response : StepResponse
        The actuation; its settled shape (t → ∞) bounds the motion.
    rig : Rig
    iso_offset_s : float, s
        When the iso camera's first frame happened on the side camera's clock.

    Returns
    -------
    cameras : dict
        ``{"side": Camera, "iso": Camera}``, as ``place_cameras``.
    """
    envelope = np.concatenate([motion_envelope(actuator, response), clamp(actuator)[0]])
    return place_cameras(envelope, rig, iso_offset_s=iso_offset_s)


def motion_envelope(actuator: Actuator, response: StepResponse) -> np.ndarray:
    """Backbone points (N, 3) mm of the strip at rest and settled: what the motion sweeps."""
    extremes = response.helix(actuator, np.array([0.0, np.inf]))
    return backbone(extremes, np.linspace(0.0, 1.0, 257)).reshape(-1, 3)


def tip_path(actuator: Actuator, response: StepResponse, points: int = 64) -> np.ndarray:
    """The tip (points, 3) mm from the onset to five time constants after, in time order."""
    t = response.onset_s + response.time_constant_s * np.linspace(0.0, 5.0, points)
    return backbone(response.helix(actuator, t), np.array([1.0]))[:, 0]


def background(camera: Camera, seed: int) -> np.ndarray:
    """The lit, faintly textured backdrop one camera sees, the same in every frame.

    Returns
    -------
    image : (H, W) float32, grey levels
    """
    width, height = camera.image_size
    rng = np.random.default_rng([seed, _stream(camera.name), 0])
    u = np.linspace(-0.5, 0.5, width, dtype=np.float32)
    v = np.linspace(-0.5, 0.5, height, dtype=np.float32)
    image = BACKGROUND_LEVEL - BACKGROUND_GRADIENT * (u[None, :] + v[:, None]) / 2
    # smooth blotches about 16 px across: texture, not noise
    coarse = rng.standard_normal((height // 16 + 2, width // 16 + 2)).astype(np.float32)
    texture = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    texture *= BACKGROUND_TEXTURE / float(texture.std())
    return (image + texture).astype(np.float32)


def _stream(name: str) -> int:
    # a stable number per camera name, so each view draws its own random numbers
    return zlib.crc32(name.encode())


class ViewRenderer:
    """Renders one camera's frames of one actuator.

    Parameters
    ----------
    camera : Camera
    actuator : Actuator
    s : (M,) float
        Stations of the strip, shared by all frames (``render_stations``).
    style : Style
    seed : int
        Seeds the background texture and every frame's noise; frame ``k``'s noise depends
        only on ``seed``, the camera's name and ``k``, never on the order frames are drawn.
    conditions : Conditions
        A real lab's footage (``pipeline.footage``); none by default, and then every frame is
        exactly the clean render. With any, frames are composed in colour and rounded once.
    bench : Bench, optional
        The bench both views share (``pipeline.footage.lay_bench``); needed by the red lead,
        the clutter and the shadow.
    fps : float, 1/s
        The frame rate: the rolling shutter reads the rows out over 1/fps (flicker), and
        ``frames`` times frame k at k/fps.
    """

    def __init__(
        self,
        camera: Camera,
        actuator: Actuator,
        s: np.ndarray,
        style: Style,
        seed: int = 0,
        *,
        conditions: Conditions = Conditions(),
        bench: Bench | None = None,
        fps: float = 30.0,
    ) -> None:
        if conditions.on_bench and bench is None:
            raise ValueError(f"conditions {', '.join(conditions.names)} need a bench (lay_bench)")
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps!r}")
        self.camera = camera
        self.conditions = conditions
        self.bench = bench
        self.fps = float(fps)
        self.actuator = actuator
        self.s = np.asarray(s, dtype=np.float64)
        self.style = style
        self.seed = int(seed)
        self._background = background(camera, self.seed)
        width, height = camera.image_size
        self._quads = _strip_quads(len(self.s))
        self._neighbours = _neighbours(self._quads)
        post, post_quads = clamp(actuator)
        self._clamp = _visible_faces(post, post_quads, _neighbours(post_quads), camera, CLAMP_SHADE)
        self._clamp_size = actuator.inner_radius_mm, float(post[:, 2].max())
        # the planes of the clamp's faces turned to the camera, outward: (n, n·p)
        normal = self._clamp.normal / np.linalg.norm(self._clamp.normal, axis=1, keepdims=True)
        self._clamp_planes = normal, np.einsum("ij,ij->i", normal, self._clamp.centre_mm)
        self._noise = None
        if style.noise_sigma > 0:
            # every frame's noise is a window, at a random offset, of one i.i.d. Gaussian field
            # twice the frame's size: each frame's noise is i.i.d. Gaussian, two frames at
            # different offsets share no sample at any pixel, and a frame costs an add instead
            # of 0.9 M normal draws (9 ms)
            rng = np.random.default_rng([self.seed, _stream(camera.name), 1])
            field = rng.standard_normal((2 * height, 2 * width, 3), dtype=np.float32)
            self._noise = field * np.float32(style.noise_sigma)
        self._scene = None
        if conditions != Conditions():
            self._scene = self._lay_scene()

    def _lay_scene(self) -> np.ndarray:
        """The static scene in colour (H, W, 3) float32: the backdrop and the bench's decals,
        lit by the backdrop's own illumination; with what the shadow needs."""
        grey = self._background
        scene = np.repeat(grey[..., None], 3, axis=2)
        if self.bench is None:
            return scene
        colour, self._on_bench = bench_view(self.bench, self.camera)
        alpha = colour[..., 3:]
        light = (grey / BACKGROUND_LEVEL)[..., None]
        scene = scene * (1.0 - alpha) + colour[..., :3] * light
        centre = np.zeros(3)
        self._shadow_sigma = shadow_sigma_px(self.camera, self.bench.z_mm, centre)
        post = clamp(self.actuator)[0]
        self._clamp_shadow = self.camera.project(shadow_on_bench(post, self.bench.z_mm, LIGHT))[
            clamp(self.actuator)[1]
        ]
        return scene.astype(np.float32)

    def frame(
        self,
        helix: Helix,
        index: int = 0,
        *,
        marker: bool = True,
        t_s: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """One image of the shape ``helix`` (one frame).

        Parameters
        ----------
        helix : Helix
            The true shape, ``helix.frames == 1``; under motion blur (``conditions.shutter_s``)
            the shapes at the exposure's sub-frame times, which the image averages.
        index : int
            The frame's number in its video; selects its noise.
        marker : bool
            False hides the marker in this frame (when the style draws one).
        t_s : (helix.frames,) float, s, optional
            The time of each shape, on the clock of the light's flicker (default
            ``index / fps``); only flicker needs it.

        Returns
        -------
        image : (H, W, 3) uint8, BGR
        """
        if self._scene is not None:
            return self._finish(self._conditioned(helix, index, marker, t_s), index)
        if helix.frames != 1:
            raise ValueError(f"frame takes one shape, got {helix.frames}; index the helix")
        layers, _ = self._strip_layers(helix)
        grey = self._background.copy()
        _fill_faces(
            grey,
            np.concatenate([layer.pixels for layer in layers]),
            np.concatenate([layer.shade for layer in layers]),
            np.concatenate([layer.silhouette for layer in layers]),
        )
        image = cv2.cvtColor(_to_uint8(grey), cv2.COLOR_GRAY2BGR)
        if self.style.marker and marker:
            tip = backbone(helix, np.array([1.0]))[0, 0]
            _draw_marker(image, self.camera, tip, self.style.marker_radius_mm)
        return self._finish(image, index)

    def _finish(self, image: np.ndarray, index: int) -> np.ndarray:
        """The optics' blur and the sensor's noise on a frame's image (H, W, 3) uint8."""
        if self.style.blur_sigma_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), self.style.blur_sigma_px)
        if self._noise is not None:
            width, height = self.camera.image_size
            rng = np.random.default_rng([self.seed, _stream(self.camera.name), 2, int(index)])
            dy, dx = rng.integers(0, height + 1), rng.integers(0, width + 1)
            # rounds and saturates in the one pass
            image = cv2.add(image, self._noise[dy : dy + height, dx : dx + width], dtype=cv2.CV_8U)
        return image

    def _strip_layers(self, helix: Helix) -> tuple[list[_Faces], np.ndarray]:
        """The faces of one shape (frames == 1) in the painter's order, and its vertices."""
        corners = cross_section(helix, self.s, self.actuator.width_mm, self.actuator.thickness_mm)
        vertices = corners[0].reshape(-1, 3)
        # the strip's inner end is inside the clamp, where it would only fight the clamp's faces
        # in the painter's order
        radius, half_height = self._clamp_size
        hidden = (np.hypot(vertices[:, 0], vertices[:, 1]) <= radius) & (
            np.abs(vertices[:, 2]) <= half_height
        )
        drawn = ~np.all(hidden[self._quads], axis=1)
        specular = SPECULAR_PEAK if self.conditions.specular else 0.0
        strip = _visible_faces(
            vertices, self._quads, self._neighbours, self.camera, STRIP_SHADE, drawn, specular
        )
        # The painter's order of small strip faces against the clamp's large ones goes wrong
        # near the clamp, so the clamp is a layer of its own. It is convex: a ray that enters
        # it has crossed every plane of its faces turned to the camera, so a point is in front
        # of it exactly when it is outside one of those planes.
        normal, offset = self._clamp_planes
        front = np.any(strip.centre_mm @ normal.T > offset, axis=1)
        return [_far_to_near(strip, ~front), self._clamp, _far_to_near(strip, front)], vertices

    def _conditioned(
        self, helix: Helix, index: int, marker: bool, t_s: np.ndarray | float | None
    ) -> np.ndarray:
        """A frame under ``conditions``: the mean of its sub-frames, each the scene with the
        shadow, the strip, the marker and the flicker's gain, rounded once at the end."""
        conditions = self.conditions
        if helix.frames != 1 and conditions.shutter_s <= 0:
            raise ValueError(f"frame takes one shape without a shutter, got {helix.frames}")
        times = np.broadcast_to(
            np.asarray(index / self.fps if t_s is None else t_s, dtype=np.float64), helix.frames
        )
        width, height = self.camera.image_size
        n = helix.frames
        subframes = []
        for j in range(n):
            layers, vertices = self._strip_layers(helix[j])
            shadow = self._shadow_quads(vertices) if conditions.shadow else None
            tip = (
                backbone(helix[j], np.array([1.0]))[0, 0] if self.style.marker and marker else None
            )
            subframes.append((layers, shadow, tip))
        gains = np.ones((n, height), np.float32)
        if conditions.flicker_hz > 0:
            # each sub-frame stands for its slice of the exposure, and sees the light's mean
            # over it: the mean of the slices' means is the whole exposure's
            line_s = 1.0 / (self.fps * height)
            for j in range(n):
                gains[j] = flicker_gain(
                    times[j],
                    height,
                    line_s,
                    conditions,
                    self._flicker_phase,
                    conditions.shutter_s / n,
                )
        # Under motion blur only what moves differs between sub-frames: they are drawn in the
        # box around everything they draw, and the static scene outside it takes the mean gain.
        x0, y0, x1, y1 = (0, 0, width, height) if n == 1 else self._moving_box(subframes)
        total = np.zeros((y1 - y0, x1 - x0, 3), np.float32)
        for j, (layers, shadow, tip) in enumerate(subframes):
            image = self._scene[y0:y1, x0:x1].copy()
            if shadow is not None:
                self._darken_shadow(image, shadow, (x0, y0))
            _fill_faces(
                image,
                np.concatenate([layer.pixels for layer in layers]) - [x0, y0],
                np.concatenate([layer.shade for layer in layers]),
                np.concatenate([layer.silhouette for layer in layers]),
            )
            if tip is not None:
                _draw_marker(image, self.camera, tip, self.style.marker_radius_mm, (x0, y0))
            if conditions.flicker_hz > 0:
                image *= gains[j, y0:y1, None, None]
            if n == 1:
                return _to_uint8(image)
            total += image
        out = self._scene * gains.mean(axis=0)[:, None, None]
        out[y0:y1, x0:x1] = total / np.float32(n)
        return _to_uint8(out)

    def _moving_box(self, subframes: list) -> tuple[int, int, int, int]:
        """The pixels ``(x0, y0, x1, y1)`` any sub-frame's strip, clamp, shadow or marker may
        touch (with the margins of their anti-aliasing, penumbra and disc)."""
        points = []
        for layers, shadow, tip in subframes:
            points.append(np.concatenate([layer.pixels for layer in layers]).reshape(-1, 2))
            if shadow is not None and len(shadow):
                pad = math.ceil(3 * self._shadow_sigma) + 2
                corners = shadow.reshape(-1, 2)
                points.append(
                    np.concatenate([corners.min(axis=0) - pad, corners.max(axis=0) + pad]).reshape(
                        -1, 2
                    )
                )
            if tip is not None:
                across = self.camera.R[0] * self.style.marker_radius_mm
                u, v = self.camera.project(np.stack([tip, tip + across]))
                r = float(np.hypot(*(v - u))) + 2
                points.append(np.array([u - r, u + r]))
        points = np.concatenate(points)
        points = points[np.all(np.isfinite(points), axis=1)]
        width, height = self.camera.image_size
        if len(points) == 0:
            return 0, 0, width, height
        x0, y0 = np.floor(points.min(axis=0)).astype(int) - 2
        x1, y1 = np.ceil(points.max(axis=0)).astype(int) + 3
        return max(x0, 0), max(y0, 0), max(min(x1, width), 1), max(min(y1, height), 1)

    @property
    def _flicker_phase(self) -> float:
        # the light's phase when this camera's clock reads 0: each camera's own
        rng = np.random.default_rng([self.seed, _stream(self.camera.name), 3])
        return float(rng.uniform(0.0, 2 * np.pi))

    def _shadow_quads(self, vertices: np.ndarray) -> np.ndarray:
        """The strip's and clamp's shadow on the bench, as quads (P, 4, 2) px in the image."""
        cast = self.camera.project(shadow_on_bench(vertices, self.bench.z_mm, LIGHT))
        # one of the strip's two broad faces casts its whole shadow: every station's quad
        # across the cross-section's longest edge
        across = np.linalg.norm(vertices[[1, 2, 3, 0]] - vertices[:4], axis=1)
        broad = self._quads[: 4 * (len(self.s) - 1)][int(np.argmax(across)) :: 4]
        quads = np.concatenate([cast[broad], self._clamp_shadow])
        return quads[np.all(np.isfinite(quads), axis=(1, 2))]

    def _darken_shadow(
        self, image: np.ndarray, quads: np.ndarray, origin: tuple[int, int] = (0, 0)
    ) -> None:
        """Darken the bench under the shadow ``quads`` (P, 4, 2) px, in place; ``image`` is
        the part of the frame whose top-left pixel is ``origin``."""
        if len(quads) == 0:
            return
        quads = quads - origin
        on_bench = self._on_bench[origin[1] :, origin[0] :]
        height, width = image.shape[:2]
        pad = math.ceil(3 * self._shadow_sigma) + 2
        x0, y0 = np.floor(quads.reshape(-1, 2).min(axis=0)).astype(int) - pad
        x1, y1 = np.ceil(quads.reshape(-1, 2).max(axis=0)).astype(int) + pad
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
        if x1 <= x0 or y1 <= y0:
            return
        # A penumbra σ pixels wide needs no finer raster than σ/2: the shadow is filled and
        # blurred at 1/f of the image's resolution and scaled back up (pixel centres map as
        # cv2.resize maps them), which at 1080p is 50 times cheaper than blurring in full.
        f = max(1, int(self._shadow_sigma // 2))
        small = -(-(y1 - y0) // f), -(-(x1 - x0) // f)
        mask = np.zeros(small, np.uint8)
        at = (quads - [x0, y0] - (f - 1) / 2) / f
        for quad in np.rint(at * 2**SHIFT_BITS).astype(np.int32):
            # the penumbra's blur makes anti-aliasing moot
            cv2.fillConvexPoly(mask, quad, 255, cv2.LINE_8, SHIFT_BITS)
        soft = cv2.GaussianBlur(mask.astype(np.float32) / 255.0, (0, 0), self._shadow_sigma / f)
        if f > 1:
            soft = cv2.resize(soft, (small[1] * f, small[0] * f), interpolation=cv2.INTER_LINEAR)
            soft = soft[: y1 - y0, : x1 - x0]
        soft *= SHADOW_DARKNESS * on_bench[y0:y1, x0:x1]
        image[y0:y1, x0:x1] *= np.repeat((1.0 - soft)[..., None], 3, axis=2)

    def exposed_frames(
        self, response: StepResponse, t_s: np.ndarray, hidden: Iterable[int] = ()
    ) -> Iterator[np.ndarray]:
        """The images of an actuation at the frame times ``t_s (F,)`` s (of ``response``'s
        clock), each exposed for ``conditions.shutter_s`` around its time; lazily.

        Without a shutter this is ``frames(response.helix(actuator, t_s), hidden)``.
        """
        t_s = np.asarray(t_s, dtype=np.float64)
        hidden = frozenset(int(k) for k in hidden)
        shutter = self.conditions.shutter_s
        if shutter > 0:
            half = np.array([-shutter / 2, 0.0, shutter / 2])
            around = backbone(
                response.helix(self.actuator, (t_s[:, None] + half).ravel()), np.array([1.0])
            )
            px = self.camera.project(around[:, 0]).reshape(len(t_s), 3, 2)
            step = np.sum(np.linalg.norm(np.diff(px, axis=1), axis=2), axis=1)
        else:
            step = np.zeros(len(t_s))
        offsets = exposure_offsets(shutter, step)
        times = [t + o for t, o in zip(t_s, offsets, strict=True)]
        helix = response.helix(self.actuator, np.concatenate(times))
        start = 0
        for k, exposure in enumerate(times):
            shapes = helix[start : start + len(exposure)]
            start += len(exposure)
            if self._scene is None:
                yield self.frame(shapes, k, marker=k not in hidden)
            else:
                yield self.frame(shapes, k, marker=k not in hidden, t_s=exposure)

    def frames(self, helix: Helix, hidden: Iterable[int] = ()) -> Iterator[np.ndarray]:
        """The images of every frame of ``helix``, one at a time (memory flat in its length).

        ``hidden`` lists frame numbers whose marker is left out.
        """
        hidden = frozenset(int(k) for k in hidden)
        for k in range(helix.frames):
            yield self.frame(helix[k], k, marker=k not in hidden)


def _to_uint8(image: np.ndarray) -> np.ndarray:
    """Grey levels rounded (not truncated) and saturated to uint8."""
    if image.ndim == 3:  # OpenCV's saturating cast rounds half to even, as np.rint: faster
        return cv2.convertScaleAbs(image)
    return np.clip(np.rint(image), 0.0, 255.0).astype(np.uint8)


def _strip_quads(n_stations: int) -> np.ndarray:
    """Vertex indices (Q, 4) of the strip's faces as quads, wound outward.

    The side quads are the pairs of triangles of ``pipeline.mesh.strip_faces`` (vertex
    ``4i + j`` is corner ``j`` of station ``i``); the caps are the end rectangles.
    """
    i = np.arange(n_stations - 1)[:, None]
    j = np.arange(4)[None, :]
    sides = np.stack([4 * i + j, 4 * i + (j + 1) % 4, 4 * i + 4 + (j + 1) % 4, 4 * i + 4 + j], -1)
    last = 4 * (n_stations - 1)
    caps = np.array([[0, 3, 2, 1], [last, last + 1, last + 2, last + 3]])
    return np.concatenate((sides.reshape(-1, 4), caps))


class _Faces(NamedTuple):
    """Faces of a surface seen by one camera; every field has the faces along its first axis."""

    pixels: np.ndarray  # (P, 4, 2) float, px
    silhouette: np.ndarray  # (P, 4) bool: edge k (vertex k to k + 1) borders a hidden face
    shade: np.ndarray  # (P,) float, grey levels
    depth: np.ndarray  # (P,) float, mm along the camera's axis, of the centre
    centre_mm: np.ndarray  # (P, 3) float, mm
    normal: np.ndarray  # (P, 3) float, outward, not normalised

    def take(self, index: np.ndarray) -> _Faces:
        return _Faces(*(field[index] for field in self))


def _neighbours(quads: np.ndarray) -> np.ndarray:
    """The face across each edge of a quad mesh.

    Returns
    -------
    neighbours : (Q, 4) int
        Across edge k of quad q (from vertex k to k + 1), the other quad sharing it; −1 where
        none does.
    """
    start, end = quads, np.roll(quads, -1, axis=1)
    key = (np.minimum(start, end) * (int(quads.max()) + 1) + np.maximum(start, end)).ravel()
    order = np.argsort(key, kind="stable")
    pair = np.nonzero(key[order][1:] == key[order][:-1])[0]
    out = np.full(key.size, -1)
    out[order[pair]] = order[pair + 1] // 4
    out[order[pair + 1]] = order[pair] // 4
    return out.reshape(quads.shape)


def _visible_faces(
    vertices_mm: np.ndarray,
    quads: np.ndarray,
    neighbours: np.ndarray,
    camera: Camera,
    shade: tuple[float, float],
    drawn: np.ndarray | None = None,
    specular: float = 0.0,
) -> _Faces:
    """The faces turned towards a camera, in pixels, with their Lambert grey levels.

    Parameters
    ----------
    vertices_mm : (V, 3) float, mm
    quads : (Q, 4) int
        Vertex indices of a closed surface's planar-ish quads, wound counter-clockwise seen
        from outside.
    neighbours : (Q, 4) int
        ``_neighbours(quads)``.
    shade : (unlit, lit) grey levels
    drawn : (Q,) bool, optional
        The quads to draw at all (default every one).
    specular : float, grey levels
        Peak of a Blinn–Phong highlight from ``SPECULAR_LIGHT`` added to the shade (a shiny
        surface); 0 for a matt one.
    """
    faces = vertices_mm[quads]
    a, b, c, d = (faces[:, k] for k in range(4))
    normal = np.cross(c - a, d - b)
    centre = faces.mean(axis=1)
    # a closed surface shows only the faces turned towards the eye; the others are behind
    facing = np.einsum("ij,ij->i", normal, camera.centre_mm - centre) > 0
    if drawn is not None:
        facing &= drawn
    shown = np.append(facing, False)  # neighbour −1, no face, is not shown
    normal, centre = normal[facing], centre[facing]
    lit = np.clip(normal @ LIGHT / np.linalg.norm(normal, axis=1), 0.0, 1.0)
    grey = shade[0] + (shade[1] - shade[0]) * lit
    if specular > 0:
        unit = normal / np.linalg.norm(normal, axis=1, keepdims=True)
        view = camera.centre_mm - centre
        half = view / np.linalg.norm(view, axis=1, keepdims=True) + SPECULAR_LIGHT
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        gloss = np.clip(np.einsum("ij,ij->i", unit, half), 0.0, 1.0) ** SHININESS
        grey = np.minimum(grey + specular * gloss, 255.0)
    return _Faces(
        pixels=camera.project(vertices_mm)[quads[facing]],
        silhouette=~shown[neighbours[facing]],
        shade=grey,
        depth=camera.to_camera(centre)[:, 2],
        centre_mm=centre,
        normal=normal,
    )


def _far_to_near(faces: _Faces, subset: np.ndarray) -> _Faces:
    """Some of the faces in the painter's order, farthest first."""
    chosen = faces.take(subset)
    return chosen.take(np.argsort(-chosen.depth, kind="stable"))


def _fill_faces(
    grey: np.ndarray, faces_px: np.ndarray, shades: np.ndarray, silhouette: np.ndarray
) -> None:
    """Paint grey faces (in order) onto ``grey`` (H, W) or (H, W, 3) in place, anti-aliased by
    supersampling.

    Only the faces' bounding box is supersampled: the coverage and the premultiplied shade
    are filled at ``SUPERSAMPLE``× into two channels and area-averaged down, then composited
    over the background there. Silhouette edges are moved in by what the fill adds to them
    (``_inset_for_fill``); edges between two drawn faces are not, so no seam opens there.

    Parameters
    ----------
    faces_px : (P, 4, 2) float, px
    shades : (P,) float, grey levels
    silhouette : (P, 4) bool
        Whether edge k of each face (vertex k to k + 1) is on the drawn surface's outline.
    """
    height, width = grey.shape[:2]
    finite = np.all(np.isfinite(faces_px), axis=(1, 2))
    faces_px, shades, silhouette = faces_px[finite], shades[finite], silhouette[finite]
    if len(faces_px) == 0:
        return
    x0, y0 = np.floor(faces_px.reshape(-1, 2).min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(faces_px.reshape(-1, 2).max(axis=0)).astype(int) + 2
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if x1 <= x0 or y1 <= y0:
        return
    n = SUPERSAMPLE
    # 1× pixel j covers n× pixels n(j − x0) … n(j − x0) + n − 1, whose mean centre is
    # n(j − x0) + (n − 1)/2
    origin = np.array([x0, y0]) - (n - 1) / (2 * n)
    canvas_px = _inset_for_fill((faces_px - origin) * n, silhouette)
    fixed = np.rint(canvas_px * 2**SHIFT_BITS).astype(np.int32)
    canvas = np.zeros((n * (y1 - y0), n * (x1 - x0), 2), dtype=np.uint8)
    for quad, shade in zip(fixed, shades.tolist(), strict=True):
        cv2.fillConvexPoly(canvas, quad, (255, shade), cv2.LINE_8, SHIFT_BITS)
    small = cv2.resize(canvas, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    small = small.astype(np.float32)
    alpha = small[..., 0] / 255.0
    roi = grey[y0:y1, x0:x1]
    if roi.ndim == 3:  # every channel alike: the faces are grey
        # repeated, not broadcast: numpy's inner loop over 3 channels is slow
        roi *= np.repeat((1.0 - alpha)[..., None], 3, axis=2)
        roi += np.repeat(small[..., 1:2], 3, axis=2)
        return
    roi *= 1.0 - alpha
    roi += small[..., 1]


def _inset_for_fill(quads: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """Convex quads' edges moved in by as much as ``cv2.fillConvexPoly`` spreads them out.

    OpenCV fills a polygon's scanlines and also draws its outline as an 8-connected line one
    pixel wide, so the filled area reaches half a pixel's line width, 0.5·max(|n_x|, |n_y|)
    along each edge's unit normal n, beyond the true edge: half a supersampled pixel, 0.125 px
    of the image, around every silhouette. The chosen edges are moved in by that much (and the
    vertices to where the moved edges meet), so the fill lands on the true edge. A quad thinner
    than that would turn inside out; it is drawn as its midline, which the outline widens to
    one pixel.

    Parameters
    ----------
    quads : (P, 4, 2) float
        Vertices in the canvas's pixels, either winding.
    moved : (P, 4) bool
        The edges to move (edge k from vertex k to k + 1).

    Returns
    -------
    quads : (P, 4, 2) float
    """
    edge = np.roll(quads, -1, axis=1) - quads  # edge k runs from vertex k to k + 1
    area = np.sum(_cross(quads, np.roll(quads, -1, axis=1)), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        # the edge's left normal points inside a polygon of positive area
        normal = np.stack([-edge[..., 1], edge[..., 0]], axis=-1) * np.sign(area)[:, None, None]
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        spread = 0.5 * np.abs(normal).max(axis=-1)
        offset = np.einsum("pkc,pkc->pk", normal, quads) + np.where(moved, spread, 0.0)
        # vertex k is where edges k − 1 and k meet once moved
        prev_normal, prev_offset = np.roll(normal, 1, axis=1), np.roll(offset, 1, axis=1)
        det = _cross(prev_normal, normal)
        inset = np.stack(
            [
                (prev_offset * normal[..., 1] - offset * prev_normal[..., 1]) / det,
                (offset * prev_normal[..., 0] - prev_offset * normal[..., 0]) / det,
            ],
            axis=-1,
        )
    turns = _cross(np.roll(inset, -1, axis=1) - inset, np.roll(inset, -2, axis=1) - inset)
    kept = np.all(np.isfinite(inset), axis=(1, 2)) & np.all(turns * area[:, None] > 0, axis=1)
    if np.all(kept):
        return inset
    thin = quads[~kept]
    # the midline joins the midpoints of the two shorter opposite edges
    along = (thin[:, [0, 1]] + thin[:, [3, 2]]) / 2
    across = (thin[:, [1, 2]] + thin[:, [0, 3]]) / 2
    longer = np.linalg.norm(along[:, 1] - along[:, 0], axis=-1) >= np.linalg.norm(
        across[:, 1] - across[:, 0], axis=-1
    )
    line = np.where(longer[:, None, None], along, across)
    inset[~kept] = line[:, [0, 1, 1, 0]]
    return inset


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of the cross product of 2D vectors (..., 2)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _draw_marker(
    image: np.ndarray,
    camera: Camera,
    centre_mm: np.ndarray,
    radius_mm: float,
    origin: tuple[int, int] = (0, 0),
):
    """Composite the image of the marker sphere onto ``image`` (H, W, 3) in place: uint8
    (rounded) or float32; ``image`` is the part of the frame whose top-left pixel is
    ``origin``.

    The disc's radius is the projected distance from the centre to a point ``radius_mm``
    beside it across the line of sight, so the lens's local magnification (distortion
    included) sets it; its edge is a one-pixel linear ramp in the distance from the centre.
    """
    across = camera.R[0]  # the camera's x axis in the world: perpendicular to the view
    u, v = camera.project(np.stack([centre_mm, centre_mm + radius_mm * across]))
    if not np.all(np.isfinite(u)):
        return
    r = float(np.hypot(*(v - u)))
    u = u - origin
    height, width = image.shape[:2]
    j0, i0 = np.floor(u - r - 1).astype(int)
    j1, i1 = np.ceil(u + r + 2).astype(int)
    j0, i0, j1, i1 = max(j0, 0), max(i0, 0), min(j1, width), min(i1, height)
    if j1 <= j0 or i1 <= i0:
        return
    jj, ii = np.meshgrid(np.arange(j0, j1), np.arange(i0, i1))
    alpha = np.clip(r + 0.5 - np.hypot(jj - u[0], ii - u[1]), 0.0, 1.0).astype(np.float32)
    patch = image[i0:i1, j0:j1].astype(np.float32)
    patch *= (1.0 - alpha)[..., None]
    patch += alpha[..., None] * np.array(MARKER_BGR, dtype=np.float32)
    image[i0:i1, j0:j1] = patch if image.dtype == np.float32 else np.rint(patch)


def brightness_drift(frames: Iterable[np.ndarray], per_frame: float) -> Iterator[np.ndarray]:
    """Frames whose brightness drifts, as under a camera's auto-exposure: frame ``k`` gains
    ``k·per_frame`` grey levels on every channel (saturating), lazily.

    >>> frames = [np.full((1, 1, 3), 250, np.uint8)] * 3
    >>> [int(f[0, 0, 0]) for f in brightness_drift(frames, 3.0)]
    [250, 253, 255]
    """
    for k, frame in enumerate(frames):
        shifted = frame.astype(np.float32) + np.float32(k * per_frame)
        yield np.clip(np.rint(shifted), 0, 255).astype(np.uint8)
