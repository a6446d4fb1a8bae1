"""The strip mesh: closed, outward, the right volume, and files viewers and printers accept."""

import io
import json
import struct

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.actuator import Actuator
from pipeline.kinematics import Helix, arc_length, tangents
from pipeline.mesh import MeshOptions, mesh_stations, strip_mesh
from pipeline.model import FRAMES_PER_CHECKPOINT, export_meshes, reconstruct
from pipeline.synthetic import PAPER_ACTUATORS, tip_track
from pipeline.tolerances import TOL
from tests.gltf_validator import errors, require_validator, validate_glb

WIDTH, THICKNESS = 0.6, 0.17


@st.composite
def shapes(draw):
    # r2 clear of r1: with r1 = r2 and v = 0 the strip is a circle lying on itself, its two
    # ends in one place, and no closed mesh of it exists
    r1 = draw(st.floats(0.5, 3.0))
    return Helix(
        inner_radius_mm=r1,
        outer_radius_mm=draw(st.floats(max(3.0, r1 + 0.5), 12.0)),
        coils=draw(st.floats(1.0, 5.0)),
        height_mm=draw(st.floats(-15.0, 15.0)),
        rotation_rad=draw(st.floats(-np.pi, np.pi)),
        torsion_factor=draw(st.floats(-2.0, 2.0)),
        q=draw(st.sampled_from([-1, 1])),
    )


def _volume_error(h: Helix, options: MeshOptions = MeshOptions()) -> float:
    mesh = trimesh.Trimesh(*strip_mesh(h, WIDTH, THICKNESS, options))
    length = float(arc_length(h.inner_radius_mm, h.outer_radius_mm, h.coils, h.height_mm)[0])
    return mesh.volume / (WIDTH * options.thickness(THICKNESS) * length) - 1


@given(shapes())
@settings(max_examples=60, deadline=None)
def test_mesh_is_closed_outward_and_of_the_strips_volume(h):
    vertices, faces = strip_mesh(h, WIDTH, THICKNESS)
    mesh = trimesh.Trimesh(vertices, faces)
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 0  # outward normals
    assert abs(_volume_error(h)) <= 0.005


@given(shapes())
@settings(max_examples=30, deadline=None)
def test_default_resolution_turns_at_most_two_degrees_per_station(h):
    s = mesh_stations(h)
    t = tangents(h, s)[0]
    turn = np.arccos(np.clip(np.sum(t[1:] * t[:-1], axis=-1), -1, 1))
    assert turn.max() <= TOL.mesh_max_turn_rad


@pytest.mark.parametrize(("height", "torsion"), [(0.0, 0.0), (-4.0, 0.0), (-12.0, 0.5), (4.0, -2)])
def test_volume_converges_as_the_resolution_grows(height, torsion):
    h = Helix(1.5, 8.0, 3.0, height, 0.3, torsion, q=-1)
    errors_ = [abs(_volume_error(h, MeshOptions(links=n))) for n in (60, 240, 960)]
    assert errors_[0] > errors_[1] > errors_[2]
    assert errors_[2] < 0.25 * errors_[1]  # second order in the segment's turn


def test_paper_chain_of_sixty_links_loses_the_volume_spec_states():
    rest = Helix(1.5, 8.0, 3.0, q=-1)
    assert _volume_error(rest, MeshOptions(links=60)) == pytest.approx(-0.016, abs=0.002)
    vertices, _ = strip_mesh(rest, WIDTH, THICKNESS, MeshOptions(links=60))
    assert len(vertices) == 4 * 61


def test_thickness_options_scale_the_volume():
    h = Helix(1.5, 8.0, 3.0, -3.0, q=-1)
    thin = trimesh.Trimesh(*strip_mesh(h, WIDTH, THICKNESS)).volume
    thick = MeshOptions(thickness_scale=3)
    scaled = trimesh.Trimesh(*strip_mesh(h, WIDTH, THICKNESS, thick)).volume
    floored = trimesh.Trimesh(
        *strip_mesh(h, WIDTH, THICKNESS, MeshOptions(min_thickness_mm=1.0))
    ).volume
    assert scaled / thin == pytest.approx(3.0, rel=1e-3)
    assert floored / thin == pytest.approx(1.0 / THICKNESS, rel=1e-3)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"links": 0}, "links must be a positive whole number"),
        ({"thickness_scale": 0.0}, "thickness_scale must be 0.01 to 100"),
        # the fuzzer's 5e-324 made a mesh of zero-area faces, and a 500
        ({"thickness_scale": 5e-324}, "thickness_scale must be 0.01 to 100"),
        ({"min_thickness_mm": -1.0}, "min_thickness_mm must be >= 0"),
    ],
)
def test_bad_mesh_options_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        MeshOptions(**options)


# -- the exported files of a whole run ------------------------------------------------------


@pytest.fixture(scope="module")
def run():
    actuator = PAPER_ACTUATORS[17.0]
    t_s, tip, _ = tip_track(actuator, noise_mm=0.01)
    rec = reconstruct(tip, actuator)
    return actuator, t_s, rec, export_meshes(rec, t_s, actuator)


def _glb_json(data: bytes) -> dict:
    length = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20 : 20 + length])


def test_exported_meshes_are_closed_with_the_strips_volume(run):
    actuator, _, _, export = run
    for name in ("final.stl", "rest.stl"):
        mesh = trimesh.load(io.BytesIO(export.files[name]), file_type="stl")
        assert mesh.is_watertight and mesh.is_winding_consistent, name
        volume = actuator.width_mm * actuator.thickness_mm * actuator.rest_length_mm
        assert mesh.volume == pytest.approx(volume, rel=0.005), name


def test_reloaded_glb_has_the_vertex_count_written(run):
    _, _, rec, export = run
    vertices, _ = strip_mesh(rec.helix[-1], 1.0, 0.17)
    mesh = trimesh.load(io.BytesIO(export.files["final.glb"]), file_type="glb", force="mesh")
    assert len(mesh.vertices) == len(vertices)


def test_animation_ends_at_the_last_frame_and_starts_at_rest(run):
    _, t_s, _, export = run
    gltf = _glb_json(export.files["animated.glb"])
    sampler = gltf["animations"][0]["samplers"][0]
    times = gltf["accessors"][sampler["input"]]
    assert np.float32(times["max"][0]) == np.float32(t_s[-1])
    assert times["min"][0] == 0.0
    assert export.animation.frames_in == len(t_s)
    assert export.animation.max_vertex_error_mm <= TOL.keyframe_max_error_mm


def test_exports_are_byte_identical_for_identical_input(run):
    actuator, t_s, rec, export = run
    again = export_meshes(rec, t_s, actuator)
    assert again.files == export.files


class Stop(Exception):
    pass


def stop_after(n: int):
    """A checkpoint that passes ``n`` times, then raises :class:`Stop`."""
    passed = []

    def checkpoint() -> None:
        if len(passed) == n:
            raise Stop
        passed.append(None)

    checkpoint.passed = passed
    return checkpoint


def test_a_checkpoint_that_raises_stops_the_export_between_blocks_of_frames(run):
    actuator, t_s, rec, export = run
    counting = stop_after(10**9)
    assert export_meshes(rec, t_s, actuator, checkpoint=counting).files == export.files
    # the frames' vertices a block at a time, then the animation's basis, block by block
    calls = len(counting.passed)
    assert calls > len(t_s) / FRAMES_PER_CHECKPOINT + 1
    for n in (0, 3, calls - 1):
        with pytest.raises(Stop):
            export_meshes(rec, t_s, actuator, checkpoint=stop_after(n))


def test_final_shape_follows_time_s(run):
    actuator, t_s, rec, export = run
    early = export_meshes(rec, t_s, actuator, time_s=0.5)
    assert early.frame_index == int(np.argmin(np.abs(t_s - 0.5)))
    assert early.files["final.stl"] != export.files["final.stl"]
    assert early.files["rest.stl"] == export.files["rest.stl"]


@pytest.mark.parametrize("name", ["final.glb", "animated.glb"])
def test_khronos_validator_reports_no_errors(run, name, tmp_path):
    require_validator()
    path = tmp_path / name
    path.write_bytes(run[3].files[name])
    report = validate_glb(path)
    assert errors(report) == [], report


def test_right_handed_actuator_exports_too():
    actuator = Actuator(outer_diameter_mm=10.5, width_mm=0.8, handedness="right")
    t_s, tip, _ = tip_track(actuator, duration_s=3.0)
    rec = reconstruct(tip, actuator)
    mesh = trimesh.load(
        io.BytesIO(export_meshes(rec, t_s, actuator).files["final.stl"]), file_type="stl"
    )
    assert mesh.is_watertight and mesh.volume > 0
