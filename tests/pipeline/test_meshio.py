"""Mesh file formats: read back by trimesh, checked by the Khronos validator, parsed by hand."""

from __future__ import annotations

import io
import json
import struct
from typing import Any

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.meshio import STL_HEADER, animated_glb_bytes, glb_bytes, stl_bytes
from pipeline.tolerances import TOL
from tests.gltf_validator import errors, validate_glb

# float32 storage of mm coordinates (up to ~20 mm) and of times (up to ~60 s) moves a
# reconstructed vertex by a few 1e-6 mm; this leaves a wide margin and still catches any
# interpolation error of the order of the keyframe tolerance
FLOAT32_SLACK_MM = 1e-4

STATIONS = 625  # 2,500 vertices, 4,996 faces: the size of a real actuator mesh


def upright_m(vertices_mm: np.ndarray) -> np.ndarray:
    """Base-frame vertices (x, y, z) mm as glTF shows them: (x, z, −y) m, +Y up."""
    x, y, z = np.moveaxis(np.asarray(vertices_mm, dtype=float), -1, 0)
    return np.stack([x, z, -y], axis=-1) / 1000


# -- test meshes ---------------------------------------------------------------------------


def strip_faces(stations: int) -> np.ndarray:
    """Faces of a rectangular strip with 4 corners per station: side quads and two end caps."""
    i = np.arange(stations - 1)[:, None]
    k = np.arange(4)[None, :]
    here, turn = 4 * i + k, 4 * i + (k + 1) % 4
    quads = np.stack([here, turn, turn + 4, here + 4], axis=-1).reshape(-1, 4)
    last = 4 * (stations - 1)
    caps = np.array([[3, 2, 1, 0], [last, last + 1, last + 2, last + 3]])
    quads = np.concatenate([quads, caps])
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def strip_vertices(
    height: Any,
    rotation: Any,
    coils: Any,
    stations: int = STATIONS,
    r1: float = 1.5,
    r2: float = 4.5,
    width: float = 1.5,
    thickness: float = 0.17,
) -> np.ndarray:
    """(frames, 4 * stations, 3) vertices, mm, of a strip swept along a conical helix."""
    height, rotation, coils = (
        np.atleast_1d(x).astype(float)[:, None] for x in (height, rotation, coils)
    )
    s = np.linspace(0.0, 1.0, stations)
    angle = 2 * np.pi * coils * s + rotation
    rho = r1 + (r2 - r1) * s
    backbone = np.stack([rho * np.cos(angle), rho * np.sin(angle), height * s], axis=-1)
    tangent = np.gradient(backbone, axis=1)
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    across = np.cross(tangent, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across, axis=-1, keepdims=True)
    normal = np.cross(across, tangent)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [width / 2, thickness / 2]
    corners = (
        backbone[:, :, None]
        + signs[:, 0, None] * across[:, :, None]
        + signs[:, 1, None] * normal[:, :, None]
    )
    return corners.reshape(len(height), -1, 3)


def outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``faces`` wound so that the closed mesh has positive volume."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    return faces if mesh.volume > 0 else faces[:, ::-1].copy()


@pytest.fixture(scope="module")
def strip() -> tuple[np.ndarray, np.ndarray]:
    vertices = strip_vertices(0.0, 0.0, 3.0)[0]
    return vertices, outward(vertices, strip_faces(STATIONS))


@pytest.fixture(scope="module")
def box() -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.box(extents=[12.0, 1.5, 0.17])
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


@pytest.fixture(scope="module")
def motion(strip) -> dict[str, Any]:
    """600 frames at 10 fps of the strip bending down and turning."""
    rest, faces = strip
    times = np.arange(600) / 10.0
    u = times / times[-1]
    ease = u**3 * (10 - 15 * u + 6 * u**2)
    frames = strip_vertices(-8.0 * ease, 0.6 * ease, 3.0 + 0.3 * ease)
    glb, report = animated_glb_bytes(rest, faces, frames, times)
    return dict(rest=rest, faces=faces, frames=frames, times=times, glb=glb, report=report)


# -- reading the files back by hand ---------------------------------------------------------


def read_stl(data: bytes) -> tuple[bytes, np.ndarray]:
    dtype = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])
    (count,) = struct.unpack("<I", data[80:84])
    assert len(data) == 84 + count * dtype.itemsize
    return data[:80], np.frombuffer(data, dtype=dtype, offset=84)


def read_glb(data: bytes) -> tuple[dict[str, Any], bytes]:
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert (magic, version, length) == (b"glTF", 2, len(data))
    json_length, json_type = struct.unpack("<II", data[12:20])
    assert json_type == 0x4E4F534A and json_length % 4 == 0
    text = data[20 : 20 + json_length]
    assert len(text) - len(text.rstrip(b" ")) < 4  # padded with at most 3 spaces
    bin_length, bin_type = struct.unpack("<II", data[20 + json_length : 28 + json_length])
    assert bin_type == 0x004E4942 and bin_length % 4 == 0
    assert 28 + json_length + bin_length == len(data)
    return json.loads(text), data[28 + json_length :]


def accessor(gltf: dict[str, Any], binary: bytes, index: int) -> np.ndarray:
    acc = gltf["accessors"][index]
    view = gltf["bufferViews"][acc["bufferView"]]
    dtype = {5121: "<u1", 5123: "<u2", 5125: "<u4", 5126: "<f4"}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC3": 3}[acc["type"]]
    offset = view["byteOffset"] + acc.get("byteOffset", 0)
    values = np.frombuffer(binary, dtype=dtype, count=acc["count"] * width, offset=offset)
    return values.reshape(-1, 3) if width == 3 else values


def animated_positions(data: bytes, at_s: np.ndarray) -> np.ndarray:
    """(len(at_s), V, 3) vertices, mm, that a viewer shows at each time: the file's base mesh,
    morph targets and LINEAR weight keys, interpolated as glTF prescribes."""
    gltf, binary = read_glb(data)
    primitive = gltf["meshes"][0]["primitives"][0]
    base = accessor(gltf, binary, primitive["attributes"]["POSITION"]).astype(float)
    targets = np.stack([accessor(gltf, binary, t["POSITION"]) for t in primitive["targets"]])
    sampler = gltf["animations"][0]["samplers"][0]
    keys = accessor(gltf, binary, sampler["input"]).astype(float)
    weights = accessor(gltf, binary, sampler["output"]).reshape(len(keys), len(targets))
    if len(keys) == 1:
        at_weights = np.repeat(weights, len(at_s), axis=0)
    else:
        i = np.clip(np.searchsorted(keys, at_s, side="right") - 1, 0, len(keys) - 2)
        u = np.clip((at_s - keys[i]) / (keys[i + 1] - keys[i]), 0.0, 1.0)[:, None]
        at_weights = (1 - u) * weights[i] + u * weights[i + 1]
    moved = at_weights @ targets.reshape(len(targets), -1).astype(float)
    return base + moved.reshape(len(at_s), -1, 3)


def assert_valid(tmp_path, data: bytes) -> None:
    path = tmp_path / "mesh.glb"
    path.write_bytes(data)
    report = validate_glb(path)
    assert report["numErrors"] == 0, errors(report)
    assert report["numWarnings"] == 0, report["messages"]


# -- STL -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["box", "strip"])
def test_stl_reloads_with_the_same_triangles_and_normals(name, request):
    vertices, faces = request.getfixturevalue(name)
    data = stl_bytes(vertices, faces)

    mesh = trimesh.load(io.BytesIO(data), file_type="stl")
    expected = vertices[faces].astype(np.float32)
    np.testing.assert_allclose(mesh.triangles, expected, rtol=0, atol=1e-6)
    assert mesh.is_watertight
    assert len(mesh.vertices) == len(vertices)

    _, facets = read_stl(data)
    true_normals = trimesh.Trimesh(vertices, faces, process=False).face_normals
    np.testing.assert_allclose(facets["normal"], true_normals, rtol=0, atol=1e-6)
    # trimesh recomputes normals from the float32 corners, and the strip's faces are slivers
    np.testing.assert_allclose(mesh.face_normals, true_normals, rtol=0, atol=1e-5)
    assert not facets["attribute"].any()


def test_stl_header_count_and_determinism(box):
    vertices, faces = box
    data = stl_bytes(vertices, faces)
    header, facets = read_stl(data)
    assert header == STL_HEADER and len(header) == 80
    assert not header.startswith(b"solid")  # would make readers try ASCII STL
    assert len(facets) == len(faces)
    assert stl_bytes(vertices.copy(), faces.copy()) == data


def test_stl_degenerate_face_gets_zero_normal():
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [2.0, 0.0, 0.0]])
    faces = np.array([[0, 1, 2], [0, 1, 3]])  # the second is three collinear points
    _, facets = read_stl(stl_bytes(vertices, faces))
    np.testing.assert_array_equal(facets["normal"], [[0, 0, 1], [0, 0, 0]])


# -- GLB -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["box", "strip"])
def test_glb_reloads_at_real_size_in_metres(name, request):
    vertices, faces = request.getfixturevalue(name)
    data = glb_bytes(vertices, faces)

    mesh = trimesh.load(io.BytesIO(data), file_type="glb", force="mesh")
    assert len(mesh.vertices) == len(vertices)
    assert mesh.units == "meters"
    # upright: the base frame's z is glTF's +Y (SPEC §3), as every glTF reader shows it
    np.testing.assert_allclose(mesh.vertices, upright_m(vertices), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(mesh.faces, faces)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(trimesh.Trimesh(vertices, faces).volume * 1e-9, rel=1e-5)


def test_glb_keeps_millimetres_in_the_buffer(strip):
    vertices, faces = strip
    gltf, binary = read_glb(glb_bytes(vertices, faces, name="strip"))
    assert gltf["asset"] == {"version": "2.0", "generator": "helixlab"}
    (node,) = gltf["nodes"]
    assert node["scale"] == [0.001, 0.001, 0.001] and node["name"] == "strip"
    # −90° about x: (x, y, z) → (x, z, −y)
    np.testing.assert_allclose(node["rotation"], [-(0.5**0.5), 0, 0, 0.5**0.5], atol=1e-15)
    (primitive,) = gltf["meshes"][0]["primitives"]
    assert set(primitive["attributes"]) == {"POSITION"}
    position = gltf["accessors"][primitive["attributes"]["POSITION"]]
    stored = accessor(gltf, binary, primitive["attributes"]["POSITION"])
    np.testing.assert_array_equal(stored, vertices.astype(np.float32))
    assert position["min"] == stored.min(axis=0).tolist()
    assert position["max"] == stored.max(axis=0).tolist()
    indices = accessor(gltf, binary, primitive["indices"])
    np.testing.assert_array_equal(indices.reshape(-1, 3), faces)
    assert (
        gltf["bufferViews"][gltf["accessors"][primitive["indices"]]["bufferView"]]["target"]
        == 34963
    )
    assert all(view["byteOffset"] % 4 == 0 for view in gltf["bufferViews"])
    material = gltf["materials"][primitive["material"]]
    assert material["doubleSided"] is False and "pbrMetallicRoughness" in material


@pytest.mark.parametrize(
    ("vertex_count", "component_type"),
    [(255, 5121), (256, 5123), (65535, 5123), (65536, 5125)],
)
def test_glb_indices_use_the_smallest_type(vertex_count, component_type):
    # the type's largest value is glTF's primitive restart and may not be an index
    vertices = np.random.default_rng(0).random((vertex_count, 3))
    faces = np.arange(vertex_count - 3, vertex_count)[None, :]
    gltf, binary = read_glb(glb_bytes(vertices, faces))
    index = gltf["meshes"][0]["primitives"][0]["indices"]
    assert gltf["accessors"][index]["componentType"] == component_type
    np.testing.assert_array_equal(accessor(gltf, binary, index), faces[0])


def test_glb_is_deterministic_and_valid(strip, tmp_path):
    vertices, faces = strip
    data = glb_bytes(vertices, faces)
    assert glb_bytes(vertices.copy(), faces.copy()) == data
    assert_valid(tmp_path, data)


# -- animated GLB --------------------------------------------------------------------------


def test_animation_is_valid_and_small(motion, tmp_path):
    report = motion["report"]
    assert report.frames_in == 600
    assert report.bytes == len(motion["glb"]) <= 10_000_000
    assert_valid(tmp_path, motion["glb"])


def test_animation_keys_are_the_frames_in_a_few_targets(motion):
    report, times = motion["report"], motion["times"]
    gltf, binary = read_glb(motion["glb"])
    mesh = gltf["meshes"][0]
    (primitive,) = mesh["primitives"]
    assert report.keys == report.frames_in == 600
    # the strip's motion has a handful of parameters, and so a handful of targets
    assert len(primitive["targets"]) == report.targets <= 16
    assert mesh["weights"] == [0.0] * report.targets
    (animation,) = gltf["animations"]
    (channel,) = animation["channels"]
    assert channel["target"] == {"node": 0, "path": "weights"}
    (sampler,) = animation["samplers"]
    assert sampler["interpolation"] == "LINEAR"
    keys = accessor(gltf, binary, sampler["input"])
    np.testing.assert_array_equal(keys, times.astype(np.float32))
    assert gltf["accessors"][sampler["input"]]["max"] == [float(np.float32(times[-1]))]
    weights = accessor(gltf, binary, sampler["output"]).reshape(len(keys), -1)
    # within [0, 1], which importers such as Blender's clamp to (SPEC §3)
    assert weights.min() >= 0 and weights.max() == pytest.approx(1.0)


def test_animation_reproduces_every_frame(motion):
    report = motion["report"]
    assert 0 < report.max_vertex_error_mm <= TOL.keyframe_max_error_mm
    shown = animated_positions(motion["glb"], motion["times"])
    error = np.linalg.norm(shown - motion["frames"], axis=-1).max()
    assert error <= TOL.keyframe_max_error_mm + FLOAT32_SLACK_MM
    # the measured error is the basis's, not an upper bound far above it
    assert error >= report.max_vertex_error_mm - FLOAT32_SLACK_MM


def test_noisy_frames_still_take_few_targets(strip):
    rest, faces = strip
    rng = np.random.default_rng(3)
    times = np.arange(300) / 30.0
    ease = 1 - np.exp(-times)
    # tracking noise in the shape parameters, as a reconstruction from measured tips has
    frames = strip_vertices(
        -8.0 * ease + rng.normal(0, 0.01, 300), 0.6 * ease + rng.normal(0, 1e-3, 300), 3.0
    )
    glb, report = animated_glb_bytes(rest, faces, frames, times)
    assert report.targets <= 16 and report.bytes < 1_000_000
    error = np.linalg.norm(animated_positions(glb, times) - frames, axis=-1).max()
    assert error <= TOL.keyframe_max_error_mm + FLOAT32_SLACK_MM


def test_animation_base_mesh_is_the_rest_shape(motion):
    mesh = trimesh.load(io.BytesIO(motion["glb"]), file_type="glb", force="mesh")
    np.testing.assert_allclose(mesh.vertices, upright_m(motion["rest"]), rtol=0, atol=1e-8)


def test_animation_is_deterministic(motion):
    glb, _ = animated_glb_bytes(motion["rest"], motion["faces"], motion["frames"], motion["times"])
    assert glb == motion["glb"]


def test_still_frames_take_one_target(box, tmp_path):
    vertices, faces = box
    frames = np.repeat(vertices[None] + [0.0, 0.0, 2.0], 50, axis=0)
    glb, report = animated_glb_bytes(vertices, faces, frames, np.linspace(0.0, 5.0, 50))
    assert (report.frames_in, report.keys, report.targets) == (50, 50, 1)
    assert report.max_vertex_error_mm < 1e-12
    assert_valid(tmp_path, glb)


def test_no_motion_at_all_is_one_zero_target(box, tmp_path):
    vertices, faces = box
    glb, report = animated_glb_bytes(vertices, faces, np.repeat(vertices[None], 5, 0), range(5))
    assert (report.targets, report.max_vertex_error_mm) == (1, 0.0)
    np.testing.assert_allclose(animated_positions(glb, np.arange(5.0)), [vertices] * 5, atol=1e-6)
    assert_valid(tmp_path, glb)


def test_one_frame_is_one_key(box, tmp_path):
    vertices, faces = box
    glb, report = animated_glb_bytes(vertices, faces, vertices[None] + 1.0, [2.0])
    assert (report.frames_in, report.keys, report.targets) == (1, 1, 1)
    np.testing.assert_allclose(animated_positions(glb, np.array([2.0]))[0], vertices + 1.0)
    assert_valid(tmp_path, glb)


def test_rest_time_adds_a_zero_weight_key(box, tmp_path):
    vertices, faces = box
    times = np.linspace(1.0, 3.0, 21)
    frames = vertices + (times[:, None, None] - 1.0) ** 2 * [0.0, 0.0, 1.0]
    glb, report = animated_glb_bytes(vertices, faces, frames, times, rest_time_s=0.25)
    gltf, binary = read_glb(glb)
    sampler = gltf["animations"][0]["samplers"][0]
    keys = accessor(gltf, binary, sampler["input"])
    assert len(keys) == report.keys == 22 and keys[0] == 0.25
    weights = accessor(gltf, binary, sampler["output"]).reshape(len(keys), -1)
    assert not weights[0].any()
    shown = animated_positions(glb, np.concatenate([[0.25], times]))
    np.testing.assert_allclose(shown[0], vertices, rtol=0, atol=1e-6)
    assert np.abs(shown[1:] - frames).max() <= TOL.keyframe_max_error_mm + FLOAT32_SLACK_MM
    assert_valid(tmp_path, glb)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    count=st.integers(1, 40),
    max_error_mm=st.sampled_from([0.0, 0.001, 0.01, 0.1]),
)
def test_error_bound_holds_for_any_motion(seed, count, max_error_mm):
    rng = np.random.default_rng(seed)
    rest = rng.normal(size=(6, 3))
    # a random walk: smooth stretches, kinks and still stretches all occur
    steps = rng.normal(scale=0.02, size=(count, 6, 3)) * (rng.random((count, 1, 1)) < 0.7)
    frames = rest + np.cumsum(steps, axis=0)
    times = np.cumsum(rng.uniform(0.01, 1.0, count))
    faces = np.array([[0, 1, 2], [3, 4, 5]])

    glb, report = animated_glb_bytes(rest, faces, frames, times, max_error_mm=max_error_mm)
    gltf, binary = read_glb(glb)
    assert len(gltf["meshes"][0]["primitives"][0]["targets"]) == report.targets
    keys = accessor(gltf, binary, gltf["animations"][0]["samplers"][0]["input"])
    assert keys[0] == np.float32(times[0]) and keys[-1] == np.float32(times[-1])
    # at full rank (a bound of 0) the basis is exact up to float64 rounding
    assert report.max_vertex_error_mm <= max_error_mm + 1e-12
    error = np.linalg.norm(animated_positions(glb, times) - frames, axis=-1).max()
    assert error <= max_error_mm + FLOAT32_SLACK_MM


# -- bad input -----------------------------------------------------------------------------


TRIANGLE = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
FACE = np.array([[0, 1, 2]])


@pytest.mark.parametrize("write", [stl_bytes, glb_bytes])
@pytest.mark.parametrize(
    ("vertices", "faces", "match"),
    [
        (TRIANGLE[:, :2], FACE, r"vertices must have shape \(V, 3\).*got \(3, 2\)"),
        (np.zeros((0, 3)), FACE, r"vertices must have shape \(V, 3\) with V >= 1, got \(0, 3\)"),
        (TRIANGLE, FACE.ravel(), r"faces must have shape \(F, 3\).*got \(3,\)"),
        (
            TRIANGLE,
            FACE.astype(float),
            r"faces must hold integer vertex indices, got dtype float64",
        ),
        (TRIANGLE, FACE + 1, r"face indices must lie in \[0, 3\) for 3 vertices, got \[1, 3\]"),
        (TRIANGLE, FACE - 1, r"face indices must lie in \[0, 3\).*got \[-1, 1\]"),
        (
            np.where(np.eye(3) == 1, np.nan, TRIANGLE),
            FACE,
            r"vertices must be finite: vertices\[0, 0\]=nan",
        ),
    ],
)
def test_bad_mesh_is_refused(write, vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        write(vertices, faces)


FRAMES = np.stack([TRIANGLE, TRIANGLE + 1.0])


@pytest.mark.parametrize(
    ("frames", "times", "extra", "match"),
    [
        (
            FRAMES[:, :2],
            [0.0, 1.0],
            {},
            r"frame_vertices must have shape \(K, 3, 3\).*got \(2, 2, 3\)",
        ),
        (FRAMES[:0], [], {}, r"at least one frame, got 0"),
        (
            FRAMES,
            [0.0, 1.0, 2.0],
            {},
            r"times_s must have shape \(2,\), one time per frame, got \(3,\)",
        ),
        (
            FRAMES,
            [1.0, 1.0],
            {},
            r"strictly increasing.*times_s\[1\] = 1.0 after times_s\[0\] = 1.0",
        ),
        (FRAMES, [1000.0, 1000.00001], {}, r"strictly increasing \(also as float32\)"),
        (FRAMES, [-0.5, 1.0], {}, r"times_s must be >= 0.*got -0.5"),
        (FRAMES, [0.0, np.inf], {}, r"times_s must be finite: times_s\[1\]=inf"),
        (FRAMES * np.nan, [0.0, 1.0], {}, r"frame_vertices must be finite"),
        (
            FRAMES,
            [1.0, 2.0],
            {"rest_time_s": 1.0},
            r"rest_time_s must lie in \[0, times_s\[0\]\) = \[0, 1.0\), got 1.0",
        ),
        (FRAMES, [1.0, 2.0], {"rest_time_s": -1.0}, r"rest_time_s must lie in.*got -1.0"),
        (
            FRAMES,
            [1.0, 2.0],
            {"max_error_mm": -0.1},
            r"max_error_mm must be finite and >= 0, got -0.1",
        ),
    ],
)
def test_bad_animation_is_refused(frames, times, extra, match):
    with pytest.raises(ValueError, match=match):
        animated_glb_bytes(TRIANGLE, FACE, frames, times, **extra)
