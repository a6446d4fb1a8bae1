"""Import a .glb with Blender's own glTF importer and write what Blender made of it.

Run with the Python of a virtualenv that has ``bpy`` (Blender as a module; see
``requirements.txt`` beside this file)::

    python inspect_glb.py MESH.glb OUT.npz [T0 T1 ...]

``OUT.npz`` holds ``rest`` (the imported mesh's own vertices, without its shape keys, in world
coordinates, m, Blender's z up) with its bounding box ``bbox_min`` and ``bbox_max``, and with
times given ``vertices`` (T, V, 3): the
mesh evaluated with its shape keys at each time (s), in world coordinates, m. Blender's world
is z up like helixlab's base frame, so an upright .glb comes in with base (x, y, z) mm as
Blender (x, y, z) / 1000.
"""

from __future__ import annotations

import sys

import bpy
import numpy as np


def evaluated_vertices(obj) -> np.ndarray:
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        local = np.empty(len(mesh.vertices) * 3)
        mesh.vertices.foreach_get("co", local)
        local = local.reshape(-1, 3)
        world = np.array(evaluated.matrix_world)
        return local @ world[:3, :3].T + world[:3, 3]
    finally:
        evaluated.to_mesh_clear()


def base_vertices(obj) -> np.ndarray:
    """The mesh's own vertices (the basis shape key: no morph target applied), world, m."""
    local = np.empty(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", local)
    world = np.array(obj.matrix_world)
    return local.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3]


def main(path: str, out: str, times: list[float]) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=path)
    (obj,) = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    scene = bpy.context.scene
    fps = scene.render.fps / scene.render.fps_base
    rest = base_vertices(obj)
    frames = []
    for t in times:
        frame = t * fps
        whole = int(np.floor(frame))
        scene.frame_set(whole, subframe=frame - whole)
        frames.append(evaluated_vertices(obj))
    np.savez(
        out,
        bbox_min=rest.min(axis=0),
        bbox_max=rest.max(axis=0),
        rest=rest,
        vertices=np.array(frames, dtype=np.float64).reshape(len(times), len(rest), 3),
        fps=fps,
    )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], [float(t) for t in sys.argv[3:]])
