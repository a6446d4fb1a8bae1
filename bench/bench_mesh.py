"""Mesh export: one STL at the default resolution, and the animated glb of a 600-frame run.

    .venv/bin/python bench/bench_mesh.py

1. The final shape of a 17 mm run, meshed at the default resolution (≤ 2° per station) and
   written as binary STL: helixlab's writer against trimesh's STL export of the same mesh,
   same run. Target (issue 2): ≤ 10 ms.
2. ``export_meshes`` of a 20 s run at 30 fps (600 frames, 0.01 mm tracking noise) —
   reconstruction excluded, all four files included: its time against computing the frames'
   vertices alone (same run), and the animated glb's size against one morph target per frame.
   Targets: ≤ 1 s and ≤ 10 MB, with the largest vertex error of the animation ≤ 0.01 mm.
"""

from __future__ import annotations

import io
import time

import trimesh

from pipeline import meshio
from pipeline.mesh import MeshOptions, mesh_stations, strip_mesh, strip_vertices
from pipeline.model import export_meshes, reconstruct, rest_helix
from pipeline.synthetic import PAPER_ACTUATORS, tip_track


def best_of(repeats: int, function, *args, **kwargs) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function(*args, **kwargs)
        best = min(best, time.perf_counter() - start)
    return best, result


def main() -> None:
    actuator = PAPER_ACTUATORS[17.0]
    t_s, tip, _ = tip_track(actuator, duration_s=20.0 - 1 / 30, fps=30.0, noise_mm=0.01)
    rec = reconstruct(tip, actuator)

    vertices, faces = strip_mesh(rec.helix[-1], actuator.width_mm, actuator.thickness_mm)
    ours, _ = best_of(20, meshio.stl_bytes, vertices, faces)
    theirs, _ = best_of(
        20, lambda: trimesh.Trimesh(vertices, faces, process=False).export(file_type="stl")
    )
    mesh_time, _ = best_of(20, strip_mesh, rec.helix[-1], actuator.width_mm, actuator.thickness_mm)
    print(f"final shape, default resolution: {len(vertices)} vertices, {len(faces)} faces")
    print(f"  mesh + STL bytes:       {(mesh_time + ours) * 1e3:6.2f} ms  (target <= 10 ms)")
    print(f"  STL bytes alone:        {ours * 1e3:6.2f} ms")
    print(f"  trimesh STL export:     {theirs * 1e3:6.2f} ms  (baseline, same run)")
    print(f"  ratio helixlab / trimesh: {ours / theirs:.2f}")

    seconds, export = best_of(3, export_meshes, rec, t_s, actuator)
    report = export.animation
    rest = rest_helix(actuator)
    s = max(mesh_stations(rec.helix), mesh_stations(rest), key=len)
    geometry, frames = best_of(
        3, strip_vertices, rec.helix, s, actuator.width_mm, actuator.thickness_mm
    )
    # one float32 morph target per frame, the encoding without a basis
    one_per_frame = frames.size * 4
    print(f"run of {len(t_s)} frames at 30 fps: {frames.shape[1]} vertices per frame")
    print(f"  export_meshes (4 files): {seconds:6.3f} s  (target <= 1 s)")
    print(
        f"  the frames' vertices alone: {geometry:6.3f} s (baseline, same run); "
        f"ratio {seconds / geometry:.1f}"
    )
    print(
        f"  animated.glb: {report.bytes / 1e6:6.2f} MB, {report.keys} keys, {report.targets} "
        f"targets, largest vertex error {report.max_vertex_error_mm:.4f} mm "
        f"(targets <= 10 MB, <= 0.01 mm)"
    )
    print(
        f"  one target per frame would hold {one_per_frame / 1e6:.2f} MB of targets; "
        f"ratio {report.bytes / one_per_frame:.3f}"
    )
    reloaded = trimesh.load(io.BytesIO(export.files["final.glb"]), file_type="glb", force="mesh")
    assert len(reloaded.vertices) == len(vertices)
    assert MeshOptions().links is None


if __name__ == "__main__":
    main()
