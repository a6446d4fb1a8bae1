"""Mesh file formats: binary STL, glTF 2.0 binary (.glb) and an animated .glb.

Meshes are triangle meshes in millimetres: ``vertices : (V, 3) float, mm`` and
``faces : (F, 3) int``, indices into ``vertices`` wound counter-clockwise seen from outside.
Every writer returns bytes that depend on its arguments only (no timestamps, JSON with sorted
keys and fixed separators, little-endian float32 buffers), so identical input gives identical
bytes and later stages can cache on the digest.

Units
-----
STL has no unit field; slicers and CAD programs read it as millimetres, which is what we write.

glTF's unit is the metre and its up axis +Y (glTF 2.0 §3.4); helixlab's base frame is z up.
A .glb keeps its vertex data in millimetres in the base frame (the accessors hold the same
numbers as the STL, to float32 precision), and its one node carries
``scale = [0.001, 0.001, 0.001]`` and a turn of −90° about x (``rotation``, a quaternion),
which takes the base frame's z to glTF's +Y and keeps x as +X. So every glTF reader (three.js,
Blender, stock viewers, trimesh, which applies node transforms when it loads a scene) shows the
actuator upright and at its real size::

    mesh = trimesh.load(path, file_type="glb", force="mesh")  # metres, +Y up
    mesh.units                                                # "meters"

The base frame's (x, y, z) mm is glTF's (x, z, −y) / 1000 m.

The .glb deliberately writes no ``extras: {"units": "mm"}``: trimesh copies a mesh's extras
into ``mesh.units``, which would then label coordinates that it has scaled to metres as mm.
Whoever wants millimetres in the base frame for CAD or printing takes the STL.

The animated .glb
-----------------
The base mesh is the rest shape. The frames' displacements from it span few dimensions (the
helix has five parameters), so the morph targets are a basis of them — their leading
principal directions, as few as reproduce every vertex of every frame within
``max_error_mm`` — and each frame is one key of a LINEAR animation of the node's ``weights``:
that frame's coordinates in the basis. Importers such as Blender's clamp morph weights to
[0, 1], so each direction is written as two targets, + and −, and a frame's coordinate c as
the weights (max(c, 0), max(−c, 0)); their difference is c, and it stays linear between keys.
Weights are linear in the vertices, so between two keys a viewer shows exactly the linear
interpolation of the two frames. A run of 600 frames of 2,500
vertices takes about ten targets, whether its frames are smooth or carry tracking noise (which
no thinning of keyframes could drop). No NORMAL attribute is written: glTF readers then
compute flat normals, right for a strip with sharp edges and still right while it moves.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.checks import as_points, check_finite
from pipeline.tolerances import TOL

__all__ = ["STL_HEADER", "AnimationReport", "animated_glb_bytes", "glb_bytes", "stl_bytes"]

STL_HEADER = b"helixlab binary STL, mm".ljust(80, b" ")

_STL_FACET = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])


def never_stopped() -> None:
    """The ``checkpoint`` of work that nobody stops: it raises nothing."""


# glTF enumerations (glTF 2.0 §5)
_FLOAT = 5126
_UNSIGNED = {np.dtype("<u1"): 5121, np.dtype("<u2"): 5123, np.dtype("<u4"): 5125}
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_TRIANGLES = 4

_GLB_MAGIC = b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942

# the node scale that shows millimetre vertex data at its size in glTF's metres
_MM_TO_M = 0.001
# the node rotation (quaternion x, y, z, w) of −90° about x: the base frame's z up to glTF's +Y
_Z_UP_TO_Y_UP = [-(0.5**0.5), 0.0, 0.0, 0.5**0.5]

_MATERIAL = {
    "name": "helixlab strip",
    "pbrMetallicRoughness": {
        "baseColorFactor": [0.8, 0.78, 0.74, 1.0],
        "metallicFactor": 0.0,
        "roughnessFactor": 0.6,
    },
    "doubleSided": False,
}


@dataclass(frozen=True)
class AnimationReport:
    """What :func:`animated_glb_bytes` made of its frames.

    Attributes
    ----------
    frames_in : int
        Frames given; every one is a key of the animation.
    keys : int
        Keys of the animation: the frames, and the rest shape when ``rest_time_s`` was given.
    targets : int
        Morph targets: the basis the frames are written in, each direction as a + and a −
        target where the frames take it both ways (weights stay in [0, 1]).
    max_vertex_error_mm : float
        Largest distance, over every frame and vertex, between the frame and its expression in
        the basis, mm (measured in float64; float32 storage adds about 1e-7 of the
        coordinates' magnitude).
    bytes : int
        Size of the .glb, bytes.
    """

    frames_in: int
    keys: int
    targets: int
    max_vertex_error_mm: float
    bytes: int


def stl_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """Binary STL of a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float, mm
    faces : (F, 3) int
        Indices into ``vertices``, counter-clockwise seen from outside.

    Returns
    -------
    bytes
        An 80-byte header, the facet count (uint32) and per facet its unit normal (from the
        winding; zero where the face is degenerate), its three corners (float32, mm) and a
        zero attribute word; little-endian.

    Examples
    --------
    >>> import trimesh
    >>> box = trimesh.creation.box()
    >>> data = stl_bytes(box.vertices, box.faces)
    >>> len(data) == 80 + 4 + 50 * len(box.faces)
    True
    """
    vertices, faces = _checked_mesh(vertices, faces)
    corners = vertices[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    degenerate = length[:, 0] < TOL.degenerate_face_mm2
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=~degenerate[:, None])

    facets = np.zeros(len(faces), dtype=_STL_FACET)
    facets["normal"] = normals
    facets["vertices"] = corners
    return STL_HEADER + struct.pack("<I", len(faces)) + facets.tobytes()


def glb_bytes(vertices: np.ndarray, faces: np.ndarray, *, name: str = "helixlab actuator") -> bytes:
    """glTF 2.0 binary (.glb) of a triangle mesh: one scene, one node, one mesh.

    Vertex data stay in millimetres and the node scales them to metres (see the module
    docstring, "Units").

    Parameters
    ----------
    vertices : (V, 3) float, mm
    faces : (F, 3) int
        Indices into ``vertices``, counter-clockwise seen from outside.
    name : str
        Name of the node and the mesh.

    Returns
    -------
    bytes
        The .glb file.

    Examples
    --------
    >>> import trimesh
    >>> box = trimesh.creation.box()
    >>> glb_bytes(box.vertices, box.faces)[:4]
    b'glTF'
    """
    vertices, faces = _checked_mesh(vertices, faces)
    gltf = _Gltf()
    gltf.mesh_node(name, gltf.primitive(vertices, faces))
    return gltf.glb()


def animated_glb_bytes(
    rest_vertices: np.ndarray,
    faces: np.ndarray,
    frame_vertices: np.ndarray,
    times_s: np.ndarray,
    *,
    rest_time_s: float | None = None,
    max_error_mm: float = TOL.keyframe_max_error_mm,
    name: str = "helixlab actuator",
    checkpoint: Callable[[], None] = never_stopped,
) -> tuple[bytes, AnimationReport]:
    """Animated .glb of a mesh moving from its rest shape through a sequence of frames.

    The base mesh is the rest shape; the morph targets are the fewest leading principal
    directions of the frames' displacements from it that reproduce every vertex of every frame
    within ``max_error_mm``; each frame is a key of a LINEAR animation of the node's weights
    (its coordinates in that basis) at its experiment time.

    Parameters
    ----------
    rest_vertices : (V, 3) float, mm
        The rest shape, the mesh a viewer shows without animation.
    faces : (F, 3) int
        Indices into the vertices, counter-clockwise seen from outside; the same in every frame.
    frame_vertices : (K, V, 3) float, mm
        The vertices in each frame.
    times_s : (K,) float, s
        Time of each frame; non-negative (glTF's animation clock starts at 0) and strictly
        increasing, also once rounded to float32 as glTF stores it.
    rest_time_s : float, s, optional
        If given, a first key at this time shows the rest shape (all weights 0); it must come
        before ``times_s[0]``.
    max_error_mm : float, mm
        Largest vertex error the basis may leave.
    name : str
        Name of the node, the mesh and (with " motion") the animation.
    checkpoint : callable, optional
        Called between blocks of frames while the basis is sought (most of the work); what it
        raises stops the work (a request whose client has gone).

    Returns
    -------
    glb : bytes
        The .glb file.
    report : AnimationReport
        Frames in, keys, targets, the largest error the basis leaves, the file size.

    Examples
    --------
    A box sliding 10 mm along x needs one target, however many frames it takes:

    >>> import trimesh
    >>> box = trimesh.creation.box()
    >>> times = np.linspace(0.0, 1.0, 11)
    >>> frames = box.vertices + 10.0 * times[:, None, None] ** 2 * [1.0, 0.0, 0.0]
    >>> glb, report = animated_glb_bytes(box.vertices, box.faces, frames, times)
    >>> report.frames_in, report.keys, report.targets, report.max_vertex_error_mm < 1e-9
    (11, 11, 1, True)
    """
    rest, faces = _checked_mesh(rest_vertices, faces)
    frames = check_finite(np.asarray(frame_vertices, dtype=np.float64), "frame_vertices")
    if frames.ndim != 3 or frames.shape[1:] != rest.shape:
        raise ValueError(
            f"frame_vertices must have shape (K, {len(rest)}, 3) to match rest_vertices, "
            f"got {frames.shape}"
        )
    if len(frames) == 0:
        raise ValueError("frame_vertices must hold at least one frame, got 0")
    times = check_finite(np.asarray(times_s, dtype=np.float64), "times_s")
    if times.shape != (len(frames),):
        raise ValueError(
            f"times_s must have shape ({len(frames)},), one time per frame, got {times.shape}"
        )
    _check_times(times)
    if rest_time_s is not None:
        rest_time = float(rest_time_s)
        # compared as float32, as glTF stores them: equal keys are forbidden
        if not 0 <= np.float32(rest_time) < np.float32(times[0]):
            raise ValueError(
                f"rest_time_s must lie in [0, times_s[0]) = [0, {times[0]}), got {rest_time}"
            )
    if not (np.isfinite(max_error_mm) and max_error_mm >= 0):
        raise ValueError(f"max_error_mm must be finite and >= 0, got {max_error_mm}")

    basis, weights, max_error = _shape_basis(frames - rest, max_error_mm, checkpoint)
    basis, weights = _signed_targets(basis, weights)

    gltf = _Gltf()
    primitive = gltf.primitive(rest, faces)
    primitive["targets"] = [
        {"POSITION": gltf.accessor(target, _ARRAY_BUFFER, bounds=True)}
        for target in basis.astype("<f4")
    ]
    gltf.mesh_node(name, primitive, weights=[0.0] * len(basis))

    key_times, key_weights = times, weights
    if rest_time_s is not None:
        key_times = np.concatenate([[rest_time], times])
        key_weights = np.concatenate([np.zeros((1, len(basis))), weights])
    sampler = {
        "input": gltf.accessor(key_times.astype("<f4"), bounds=True),
        "interpolation": "LINEAR",
        "output": gltf.accessor(key_weights.astype("<f4").ravel()),
    }
    gltf.tree["animations"] = [
        {
            "name": f"{name} motion",
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            "samplers": [sampler],
        }
    ]
    glb = gltf.glb()
    report = AnimationReport(
        frames_in=len(frames),
        keys=len(key_times),
        targets=len(basis),
        max_vertex_error_mm=max_error,
        bytes=len(glb),
    )
    return glb, report


def _shape_basis(
    displacements: np.ndarray, max_error_mm: float, checkpoint: Callable[[], None] = never_stopped
) -> tuple[np.ndarray, np.ndarray, float]:
    """The fewest principal directions that express every frame within ``max_error_mm``.

    Parameters
    ----------
    displacements : (K, V, 3) float, mm
    checkpoint : callable
        Called before each block of frames is measured (``animated_glb_bytes``).

    Returns
    -------
    basis : (C, V, 3) float, mm
        Orthogonal directions, each scaled by the largest coordinate of a frame along it, so
        that the weights lie in [-1, 1]; C ≥ 1.
    weights : (K, C) float
        Each frame's coordinates in the basis.
    max_error_mm : float
        The largest vertex distance between a frame and ``weights @ basis``.

    The directions come from a seeded randomised range finder with two power iterations
    (deterministic, and a few matrix products instead of the SVD of a K × 3V matrix); the
    search doubles the rank it asks for until the bound holds, up to the full rank, where
    the frames are reproduced exactly.
    """
    frames, shape = len(displacements), displacements.shape[1:]
    flat = displacements.reshape(frames, -1)
    full = min(flat.shape)
    rank = 8
    while True:
        checkpoint()
        directions = _principal_directions(flat, min(rank + 8, full))
        coordinates = flat @ directions.T
        if len(directions) == full or _within(
            flat, coordinates, directions, max_error_mm, checkpoint
        ):
            break
        rank *= 2
    # the fewest leading directions within the bound, by bisection on the count (each count
    # tried is measured, so the bound holds even where the error is not monotone in it)
    good, bad = len(directions), 0
    while good - bad > 1:
        middle = (good + bad) // 2
        if _within(flat, coordinates[:, :middle], directions[:middle], max_error_mm, checkpoint):
            good = middle
        else:
            bad = middle
    count = max(good, 1)
    coordinates, directions = coordinates[:, :count], directions[:count]
    # targets carry the amplitude, so weights lie in [-1, 1]
    amplitude = np.abs(coordinates).max(axis=0)
    amplitude[amplitude == 0] = 1.0
    return (
        (directions * amplitude[:, None]).reshape(count, *shape),
        coordinates / amplitude,
        _basis_error(flat, coordinates, directions, checkpoint),
    )


def _signed_targets(basis: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Targets and weights with every weight in [0, 1]: each direction as + and −.

    A direction whose coordinates are never negative (or never positive) keeps one target.

    Parameters
    ----------
    basis : (C, V, 3) float, mm
    weights : (K, C) float in [-1, 1]

    Returns
    -------
    basis : (C', V, 3) float, mm
    weights : (K, C') float in [0, 1]
        ``weights @ basis`` is the input's, exactly.

    >>> basis, weights = _signed_targets(np.ones((1, 1, 3)), np.array([[-0.5], [1.0]]))
    >>> basis[:, 0, 0].tolist(), weights.tolist()
    ([1.0, -1.0], [[0.0, 0.5], [1.0, 0.0]])
    """
    targets, keys = [], []
    for direction, coordinate in zip(basis, weights.T, strict=True):
        if (coordinate > 0).any() or not (coordinate < 0).any():
            targets.append(direction)
            keys.append(np.maximum(coordinate, 0.0))
        if (coordinate < 0).any():
            targets.append(-direction)
            keys.append(np.maximum(-coordinate, 0.0))
    return np.stack(targets), np.stack(keys, axis=1)


def _principal_directions(flat: np.ndarray, rank: int) -> np.ndarray:
    """``(rank, D)`` orthonormal leading principal directions of the rows of ``flat (K, D)``."""
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(flat @ rng.standard_normal((flat.shape[1], rank)))
    for _ in range(2):
        q, _ = np.linalg.qr(flat @ (flat.T @ q))
    _, _, directions = np.linalg.svd(q.T @ flat, full_matrices=False)
    return directions


#: frames whose residual is measured at once: a block of a few MB stays in the cache
_ERROR_BLOCK_FRAMES = 16


def _vertex_errors(
    flat: np.ndarray,
    coordinates: np.ndarray,
    directions: np.ndarray,
    checkpoint: Callable[[], None] = never_stopped,
) -> Iterator[float]:
    """Per block of frames, the largest squared vertex distance between the rows of ``flat``
    and ``coordinates @ directions``; ``checkpoint()`` before each block."""
    for start in range(0, len(flat), _ERROR_BLOCK_FRAMES):
        checkpoint()
        block = slice(start, start + _ERROR_BLOCK_FRAMES)
        residual = flat[block] - coordinates[block] @ directions
        residual *= residual
        yield float(residual.reshape(len(residual), -1, 3).sum(axis=-1).max())


def _basis_error(
    flat: np.ndarray,
    coordinates: np.ndarray,
    directions: np.ndarray,
    checkpoint: Callable[[], None] = never_stopped,
) -> float:
    """Largest vertex distance between the rows of ``flat`` and ``coordinates @ directions``."""
    return float(np.sqrt(max(_vertex_errors(flat, coordinates, directions, checkpoint))))


def _within(
    flat: np.ndarray,
    coordinates: np.ndarray,
    directions: np.ndarray,
    max_error_mm: float,
    checkpoint: Callable[[], None] = never_stopped,
) -> bool:
    """Whether ``_basis_error`` is at most ``max_error_mm``, stopping at the first block past it."""
    errors = _vertex_errors(flat, coordinates, directions, checkpoint)
    return all(np.sqrt(error) <= max_error_mm for error in errors)


def _checked_mesh(vertices: Any, faces: Any) -> tuple[np.ndarray, np.ndarray]:
    vertices = as_points(vertices, 3, "vertices", rows="V", min_rows=1)
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must hold integer vertex indices, got dtype {faces.dtype}")
    low, high = int(faces.min()), int(faces.max())
    if low < 0 or high >= len(vertices):
        raise ValueError(
            f"face indices must lie in [0, {len(vertices)}) for {len(vertices)} vertices, "
            f"got [{low}, {high}]"
        )
    return vertices, faces.astype(np.int64)


def _check_times(times: np.ndarray) -> None:
    if times[0] < 0:
        raise ValueError(f"times_s must be >= 0 (glTF animation time starts at 0), got {times[0]}")
    # glTF stores times as float32: two float64 times rounding to one float32 would be a
    # repeated key, which glTF forbids
    steps = np.flatnonzero(np.diff(times.astype(np.float32)) <= 0)
    if len(steps):
        i = int(steps[0]) + 1
        raise ValueError(
            f"times_s must be strictly increasing (also as float32), got "
            f"times_s[{i}] = {times[i]} after times_s[{i - 1}] = {times[i - 1]}"
        )


class _Gltf:
    """A glTF document under construction, with its one binary buffer."""

    def __init__(self) -> None:
        self.tree: dict[str, Any] = {
            "asset": {"version": "2.0", "generator": "helixlab"},
            "scene": 0,
            "scenes": [{"nodes": [0]}],
            "materials": [_MATERIAL],
            "accessors": [],
            "bufferViews": [],
        }
        self._chunks: list[bytes] = []
        self._length = 0

    def mesh_node(self, name: str, primitive: dict[str, Any], **mesh: Any) -> None:
        """Make ``primitive`` the document's one mesh, on its one node, which scales the mm
        vertex data to glTF's metres and turns the base frame's z up to glTF's +Y."""
        self.tree["meshes"] = [{"name": name, "primitives": [primitive], **mesh}]
        self.tree["nodes"] = [
            {"mesh": 0, "name": name, "rotation": _Z_UP_TO_Y_UP, "scale": [_MM_TO_M] * 3}
        ]

    def primitive(self, vertices: np.ndarray, faces: np.ndarray) -> dict[str, Any]:
        """A triangle primitive (POSITION and indices) with the document's material."""
        # the largest value of an index type is reserved (primitive restart), hence <, not <=
        index_type = next(dtype for dtype in _UNSIGNED if len(vertices) - 1 < np.iinfo(dtype).max)
        return {
            "attributes": {
                "POSITION": self.accessor(vertices.astype("<f4"), _ARRAY_BUFFER, bounds=True)
            },
            "indices": self.accessor(faces.astype(index_type).ravel(), _ELEMENT_ARRAY_BUFFER),
            "material": 0,
            "mode": _TRIANGLES,
        }

    def accessor(self, data: np.ndarray, target: int | None = None, bounds: bool = False) -> int:
        """Append ``data`` (SCALAR if 1-D, VEC3 if (n, 3)) in its own buffer view; its index.

        ``bounds`` writes the accessor's min and max, which glTF requires for POSITION and
        animation input."""
        view: dict[str, Any] = {"buffer": 0, "byteOffset": self._length, "byteLength": data.nbytes}
        if target is not None:
            view["target"] = target
        self.tree["bufferViews"].append(view)
        raw = data.tobytes()
        # 4-byte alignment keeps every view's offset a multiple of its component size
        self._chunks.append(raw + bytes(-len(raw) % 4))
        self._length += len(self._chunks[-1])

        accessor: dict[str, Any] = {
            "bufferView": len(self.tree["bufferViews"]) - 1,
            "componentType": _UNSIGNED.get(data.dtype, _FLOAT),
            "count": len(data),
            "type": "SCALAR" if data.ndim == 1 else "VEC3",
        }
        if bounds:
            accessor["min"] = _float_list(data.min(axis=0))
            accessor["max"] = _float_list(data.max(axis=0))
        self.tree["accessors"].append(accessor)
        return len(self.tree["accessors"]) - 1

    def glb(self) -> bytes:
        """The document as .glb bytes: header, JSON chunk (space-padded), BIN chunk."""
        binary = b"".join(self._chunks)
        self.tree["buffers"] = [{"byteLength": len(binary)}]
        text = json.dumps(self.tree, sort_keys=True, separators=(",", ":"), allow_nan=False)
        text_bytes = text.encode("utf-8")
        text_bytes += b" " * (-len(text_bytes) % 4)
        length = 12 + 8 + len(text_bytes) + 8 + len(binary)
        return b"".join(
            [
                _GLB_MAGIC + struct.pack("<II", 2, length),
                struct.pack("<II", len(text_bytes), _CHUNK_JSON),
                text_bytes,
                struct.pack("<II", len(binary), _CHUNK_BIN),
                binary,
            ]
        )


def _float_list(values: np.ndarray) -> list[float]:
    """float32 values as JSON numbers that read back as exactly the same float32."""
    return [float(v) for v in np.atleast_1d(values)]
