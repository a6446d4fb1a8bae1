"""The strip as a closed triangle mesh (docs/model.md Mesh).

The 60 links are the model's kinematic resolution, not the mesh's: by default the mesh
resamples the continuous backbone so that neither the tangent nor the cross-section turns by
more than ``TOL.mesh_max_turn_rad`` between two stations; ``links`` asks for the coarse chain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.kinematics import Helix, cross_section, stations, turning_rate
from pipeline.tolerances import TOL

#: vertices one export may build, its four meshes together (the animation's every frame
#: counts): 4 per station and shape. A paper run (11 s at 30 fps, 2° stations) builds about
#: 1.5 million; past this budget a mesh is tens of megabytes per file and seconds to minutes
#: of work, for stations finer than any printer or viewer shows
MAX_MESH_VERTICES = 10_000_000


class MeshBudgetError(ValueError):
    """An export that would build more than :data:`MAX_MESH_VERTICES` vertices."""


def check_vertex_budget(n_stations: int, shapes: int, budget: int = MAX_MESH_VERTICES) -> None:
    """Refuse meshes of ``shapes`` shapes (frames of the animation, final and rest) over
    ``n_stations`` cross-sections each, when they hold more than ``budget`` vertices.

    Examples
    --------
    >>> check_vertex_budget(600, 333)
    >>> check_vertex_budget(90_000, 333)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    pipeline.mesh.MeshBudgetError: the meshes would have 119880000 vertices (90000 stations ...
    """
    vertices = 4 * n_stations * shapes
    if vertices > budget:
        raise MeshBudgetError(
            f"the meshes would have {vertices} vertices ({n_stations} stations × 4 corners × "
            f"{shapes} shapes: the animation's frames, final and rest), more than the "
            f"{budget} one export may build; ask for fewer links"
        )


@dataclass(frozen=True)
class MeshOptions:
    """Export options of docs/model.md.

    Parameters
    ----------
    links : int, optional
        Segments of the mesh; by default enough that the strip turns at most 2° per segment.
    thickness_scale : float
        Factor on the strip's thickness (a 0.17 mm strip prints on few machines), 0.01 to 100.
    min_thickness_mm : float
        Floor on the scaled thickness.
    """

    links: int | None = None
    thickness_scale: float = 1.0
    min_thickness_mm: float = 0.0

    def __post_init__(self) -> None:
        if self.links is not None and (int(self.links) != self.links or self.links < 1):
            raise ValueError(f"links must be a positive whole number, got {self.links!r}")
        # a strip thinned a hundredfold is already thinner than a printer's layer; below that
        # the cross-section degenerates (5e-324 made a mesh of zero-area faces)
        if not (np.isfinite(self.thickness_scale) and 0.01 <= self.thickness_scale <= 100):
            raise ValueError(f"thickness_scale must be 0.01 to 100, got {self.thickness_scale!r}")
        if not (np.isfinite(self.min_thickness_mm) and self.min_thickness_mm >= 0):
            raise ValueError(f"min_thickness_mm must be >= 0, got {self.min_thickness_mm!r}")

    def thickness(self, thickness_mm: float) -> float:
        """The thickness the mesh is built with, mm."""
        return max(thickness_mm * self.thickness_scale, self.min_thickness_mm)


def mesh_stations(helix: Helix, options: MeshOptions = MeshOptions()) -> np.ndarray:
    """Stations ``s`` of the mesh, shared by all frames of ``helix`` (one topology per run).

    Returns
    -------
    s : (M,) float in [0, 1]
    """
    if options.links is not None:
        return stations(options.links)
    # the sampled rate averages over a sample's span; the margin covers a peak inside one
    rate = 1.05 * float(turning_rate(helix).max())
    return stations(max(1, int(np.ceil(rate / TOL.mesh_max_turn_rad))))


def strip_faces(n_stations: int) -> np.ndarray:
    """Triangles of a rectangular tube over ``n_stations`` cross-sections, both ends capped.

    Vertex ``4i + j`` is corner ``j`` of station ``i``; corners run counter-clockwise about the
    tangent, so every triangle winds outward.

    >>> strip_faces(2).shape
    (12, 3)
    """
    if n_stations < 2:
        raise ValueError(f"a strip needs at least 2 stations, got {n_stations}")
    i = np.arange(n_stations - 1)[:, None]
    j = np.arange(4)[None, :]
    a = 4 * i + j
    b = 4 * i + (j + 1) % 4
    c = b + 4
    d = a + 4
    # A twisted quad is not planar, and its diagonal bends it in or out by about a quarter of
    # its twist times its width (on a 0.17 mm strip, percent of the volume). Opposite faces take
    # mirror-image diagonals so that one bulges where the other dents and the volumes cancel.
    mirrored = (j == 1) | (j == 2)
    first = np.where(mirrored[..., None], np.stack((a, b, d), -1), np.stack((a, b, c), -1))
    second = np.where(mirrored[..., None], np.stack((b, c, d), -1), np.stack((a, c, d), -1))
    sides = np.stack((first, second), axis=2).reshape(-1, 3)
    last = 4 * (n_stations - 1)
    caps = np.array([[0, 2, 1], [0, 3, 2], [last, last + 1, last + 2], [last, last + 2, last + 3]])
    return np.concatenate((sides, caps)).astype(np.int64)


def strip_vertices(helix: Helix, s: np.ndarray, width_mm: float, thickness_mm: float) -> np.ndarray:
    """Vertices of the strip for every frame, in the order ``strip_faces`` expects.

    Returns
    -------
    vertices : (F, 4·M, 3) float, mm
    """
    corners = cross_section(helix, s, width_mm, thickness_mm)
    return corners.reshape(corners.shape[0], -1, 3)


def strip_mesh(
    helix: Helix, width_mm: float, thickness_mm: float, options: MeshOptions = MeshOptions()
) -> tuple[np.ndarray, np.ndarray]:
    """The closed, outward-wound mesh of one shape.

    Parameters
    ----------
    helix : Helix
        A single frame (``helix.frames == 1``).

    Returns
    -------
    vertices : (V, 3) float, mm
    faces : (T, 3) int
    """
    if helix.frames != 1:
        raise ValueError(f"strip_mesh takes one frame, got {helix.frames}; index the helix")
    s = mesh_stations(helix, options)
    vertices = strip_vertices(helix, s, width_mm, options.thickness(thickness_mm))[0]
    return vertices, strip_faces(len(s))
