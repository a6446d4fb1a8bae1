"""From a measured tip trajectory to a fitted model, a reconstructed helix and its meshes.

The science behind ``helixlab model`` and the ``fit``, ``reconstruct`` and ``export`` stages:
each function takes arrays and returns values or bytes; callers do the file I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from helixlab.names import MESH_NAMES
from pipeline import meshio
from pipeline.actuator import Actuator
from pipeline.kinematics import Helix, Model, Reconstruction, backbone, inverse_kinematics, stations
from pipeline.mesh import (
    MAX_MESH_VERTICES,
    MeshOptions,
    check_vertex_budget,
    mesh_stations,
    strip_faces,
    strip_mesh,
    strip_vertices,
)

#: frames of the animation built between two calls of export_meshes' ``checkpoint``: a
#: fraction of a second of work at the largest mesh a request may build
FRAMES_PER_CHECKPOINT = 16


def rest_helix(actuator: Actuator) -> Helix:
    """The flat spiral as cut (v = 0, ψ = 0)."""
    return Helix(
        actuator.inner_radius_mm,
        actuator.outer_radius_mm,
        actuator.coils,
        q=actuator.q,
    )


def reconstruct(
    tip_mm: np.ndarray,
    actuator: Actuator,
    *,
    model: Model = "fixed-length",
    torsion_factor: float = 0.0,
) -> Reconstruction:
    """Per-frame helix of the actuator from its tip track (docs/model.md, inverse kinematics)."""
    return inverse_kinematics(
        tip_mm,
        inner_radius_mm=actuator.inner_radius_mm,
        outer_radius_mm=actuator.outer_radius_mm,
        coils=actuator.coils,
        q=actuator.q,
        model=model,
        torsion_factor=torsion_factor,
        rest_length_mm=actuator.rest_length_mm,
    )


#: the per-frame fields of the reconstruction document, in the order of
#: :meth:`pipeline.kinematics.Reconstruction.frame_records`
FRAME_FIELDS = (
    "t_s",
    "height_mm",
    "rotation_rad",
    "outer_radius_mm",
    "coils",
    "torsion_factor",
    "arc_length_mm",
    "tip_residual_mm",
)


@dataclass(frozen=True, eq=False)
class ReconstructionDocument:
    """``reconstruction.json`` (docs/rest.md ``GET .../reconstruction``): the reconstruction
    of a run, its frame times, the actuator, and the rest and final backbones as a chain.

    Attributes
    ----------
    reconstruction : Reconstruction
        Per-frame helix, ``(F,)`` each. Read back, every frame counts as feasible: the
        document keeps only the count of the others (``infeasible_frames``).
    t_s : (F,) float, s
    actuator : Actuator
    links : int
        The kinematic resolution: the backbones are given at its ``links + 1`` stations (the
        paper's 60-link chain), for plotting the shape.
    infeasible_frames : int
    rest_backbone_mm, final_backbone_mm : (links + 1, 3) float, mm
    """

    reconstruction: Reconstruction
    t_s: np.ndarray
    actuator: Actuator
    links: int
    infeasible_frames: int
    rest_backbone_mm: np.ndarray
    final_backbone_mm: np.ndarray

    @classmethod
    def of(
        cls, reconstruction: Reconstruction, t_s: np.ndarray, actuator: Actuator, links: int = 60
    ) -> ReconstructionDocument:
        """The document of a reconstruction, with its backbones at ``links + 1`` stations."""
        s = stations(links)
        return cls(
            reconstruction=reconstruction,
            t_s=np.asarray(t_s, dtype=np.float64),
            actuator=actuator,
            links=int(links),
            infeasible_frames=int(np.count_nonzero(~reconstruction.feasible)),
            rest_backbone_mm=backbone(rest_helix(actuator), s)[0],
            final_backbone_mm=backbone(reconstruction.helix[-1], s)[0],
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": self.reconstruction.model,
            "links": self.links,
            "torsion_factor": float(self.reconstruction.helix.torsion_factor[0]),
            "actuator": self.actuator.to_dict(),
            "rest_length_mm": self.actuator.rest_length_mm,
            "frames": self.reconstruction.frame_records(self.t_s),
            "infeasible_frames": self.infeasible_frames,
            "rest_backbone_mm": self.rest_backbone_mm,
            "final_backbone_mm": self.final_backbone_mm,
        }

    @classmethod
    def from_dict(cls, document: object) -> ReconstructionDocument:
        """The document as made or after a JSON round trip; ValueError names the field."""
        frames = _frames(document)
        if not isinstance(document.get("actuator"), Mapping):
            raise ValueError("reconstruction document: actuator must be an object")
        actuator = Actuator.from_dict(document["actuator"])
        try:
            column = {k: np.array([f[k] for f in frames], dtype=np.float64) for k in FRAME_FIELDS}
            model, links = document["model"], int(document["links"])
            infeasible = int(document["infeasible_frames"])
            rest = np.asarray(document["rest_backbone_mm"], dtype=np.float64)
            final = np.asarray(document["final_backbone_mm"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(
                f"reconstruction document: malformed frames or fields ({e!r})"
            ) from None
        if not np.all(np.isfinite(column["t_s"])):
            raise ValueError("reconstruction document: frames[].t_s must be finite numbers")
        helix = Helix(
            actuator.inner_radius_mm,
            column["outer_radius_mm"],
            column["coils"],
            column["height_mm"],
            column["rotation_rad"],
            column["torsion_factor"],
            q=actuator.q,
        )
        feasible = np.ones(len(frames), dtype=bool)
        rec = Reconstruction(
            model, helix, column["arc_length_mm"], column["tip_residual_mm"], feasible
        )
        return cls(rec, column["t_s"], actuator, links, infeasible, rest, final)


def _frames(document: object) -> Sequence[Any]:
    """The frames of a reconstruction document, or the ValueError that says it has none."""
    if not isinstance(document, Mapping):
        raise ValueError(
            f"reconstruction document must be an object, got {type(document).__name__}"
        )
    frames = document.get("frames")
    if not isinstance(frames, Sequence) or isinstance(frames, str) or not frames:
        raise ValueError("reconstruction document: frames must be a non-empty list")
    return frames


def reconstruction_document(
    reconstruction: Reconstruction, t_s: np.ndarray, actuator: Actuator, links: int = 60
) -> dict[str, Any]:
    """The docs/rest.md ``reconstruction`` JSON (:class:`ReconstructionDocument`)."""
    return ReconstructionDocument.of(reconstruction, t_s, actuator, links).to_dict()


def final_shape(document: object) -> tuple[float, float]:
    """``height_mm`` and ``rotation_rad`` of the last frame of a reconstruction document.

    Reads that frame alone (a comparison reads it of every run it compares), with the
    messages of :meth:`ReconstructionDocument.from_dict`.
    """
    last = _frames(document)[-1]
    values = []
    for key in ("height_mm", "rotation_rad"):
        value = last.get(key) if isinstance(last, Mapping) else None
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not (number and math.isfinite(value)):
            raise ValueError(
                f"reconstruction document: frames[-1].{key} must be a finite number, got {value!r}"
            )
        values.append(float(value))
    return values[0], values[1]


@dataclass(frozen=True)
class MeshExport:
    """Mesh files of one run and what making them measured."""

    files: dict[str, bytes]
    frame_index: int
    #: what building ``animated.glb`` measured; None when it was not asked for
    animation: meshio.AnimationReport | None


def frame_at(t_s: np.ndarray, time_s: float | None) -> int:
    """Index of the frame nearest ``time_s``; the last frame when it is None."""
    if time_s is None:
        return len(t_s) - 1
    if not np.isfinite(time_s):
        raise ValueError(f"time_s must be finite, got {time_s}")
    return int(np.argmin(np.abs(np.asarray(t_s) - time_s)))


def export_meshes(
    reconstruction: Reconstruction,
    t_s: np.ndarray,
    actuator: Actuator,
    options: MeshOptions = MeshOptions(),
    *,
    time_s: float | None = None,
    max_vertices: int = MAX_MESH_VERTICES,
    checkpoint: Callable[[], None] = meshio.never_stopped,
    names: Iterable[str] = MESH_NAMES,
) -> MeshExport:
    """``final.stl``, ``final.glb``, ``animated.glb`` and ``rest.stl`` of a reconstructed run
    (those of them in ``names``).

    ``final`` is the shape at ``time_s`` (the nearest frame; by default the last). The
    animation starts from the rest shape — at t = 0 when the first frame comes later — and
    passes through every reconstructed frame at its experiment time.

    ``checkpoint`` is called between blocks of frames (:data:`FRAMES_PER_CHECKPOINT`) of the
    animation, which is most of the work; what it raises stops the export (a request whose
    client has gone).

    Each file is made alone, so a file's bytes do not depend on which others are asked for;
    the vertex budget is always that of all four, so a run whose meshes fit is one whose
    every mesh can be made later.

    Raises
    ------
    pipeline.mesh.MeshBudgetError
        When the meshes would have more than ``max_vertices`` vertices (by default
        ``pipeline.mesh.MAX_MESH_VERTICES``, a job's budget).
    """
    names = tuple(names)
    unknown = sorted(set(names) - set(MESH_NAMES))
    if unknown:
        raise ValueError(f"no mesh {', '.join(unknown)}; there are {', '.join(MESH_NAMES)}")
    t_s = np.asarray(t_s, dtype=np.float64)
    if len(t_s) != reconstruction.helix.frames:
        frames = reconstruction.helix.frames
        raise ValueError(f"t_s has {len(t_s)} frames, the reconstruction {frames}")
    index = frame_at(t_s, time_s)
    width, thickness = actuator.width_mm, options.thickness(actuator.thickness_mm)
    rest = rest_helix(actuator)
    # one topology for the whole animation: stations fine enough for its most curled frame
    # (uniform stations, so the finer of two grids satisfies both); final and rest have no
    # more, so the budget is known before anything is built
    s = max(mesh_stations(reconstruction.helix, options), mesh_stations(rest, options), key=len)
    check_vertex_budget(len(s), len(t_s) + 3, max_vertices)

    files = {}
    # strip_mesh applies the options' thickness itself
    if {"final.stl", "final.glb"} & set(names):
        final_vertices, final_faces = strip_mesh(
            reconstruction.helix[index], width, actuator.thickness_mm, options
        )
        if "final.stl" in names:
            files["final.stl"] = meshio.stl_bytes(final_vertices, final_faces)
        if "final.glb" in names:
            files["final.glb"] = meshio.glb_bytes(final_vertices, final_faces)
    report = None
    if "animated.glb" in names:
        files["animated.glb"], report = _animation(
            reconstruction, t_s, rest, s, width, thickness, checkpoint
        )
    if "rest.stl" in names:
        rest_vertices, rest_faces = strip_mesh(rest, width, actuator.thickness_mm, options)
        files["rest.stl"] = meshio.stl_bytes(rest_vertices, rest_faces)
    return MeshExport(
        files={name: files[name] for name in names}, frame_index=index, animation=report
    )


def _animation(
    reconstruction: Reconstruction,
    t_s: np.ndarray,
    rest: Helix,
    s: np.ndarray,
    width: float,
    thickness: float,
    checkpoint: Callable[[], None],
) -> tuple[bytes, meshio.AnimationReport]:
    """``animated.glb``: the rest shape, then every frame, on the stations ``s``."""
    blocks = []
    for start in range(0, reconstruction.helix.frames, FRAMES_PER_CHECKPOINT):
        checkpoint()
        frames = reconstruction.helix[start : start + FRAMES_PER_CHECKPOINT]
        blocks.append(strip_vertices(frames, s, width, thickness))
    frames_vertices = np.concatenate(blocks)
    animated, report = meshio.animated_glb_bytes(
        strip_vertices(rest, s, width, thickness)[0],
        strip_faces(len(s)),
        frames_vertices,
        t_s,
        rest_time_s=0.0 if t_s[0] > 0 else None,
        checkpoint=checkpoint,
    )
    return animated, report
