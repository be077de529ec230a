"""Untangling a surface that intersects itself, before a run.

:func:`intersecting_pairs` finds every pair of triangles that share no vertex and
intersect (or lie closer than the rule's clearance), with the exact test the run's ``[self_intersection]`` rule uses
(``kernels/collision.py``, on float32 positions relative to the centroid, as the
run checks its initial mesh). :func:`repair_self_intersections` smooths the
surface only around those pairs, in a neighbourhood that grows when smoothing
there is not enough, until the test finds none; the rest of the surface does not
move. It reports how many vertices moved and how far, and raises
:class:`RepairError` where local smoothing cannot untangle the surface.

Local smoothing removes what a surface extraction leaves behind: a vertex
poked through a neighbouring sheet, a fold-over flap, two sides of a thin
region pinched through each other. It cannot undo a large-scale crossing (a
whole lobe through another), which needs a mesh tool (FreeSurfer's
``mris_remove_intersection``, MeshLab).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .device import resolve_device
from .errors import MeshError

__all__ = ["RepairError", "RepairResult", "intersecting_pairs", "repair_self_intersections"]

#: Smoothing passes of one round, and the weight of the neighbours' mean in each.
PASSES_PER_ROUND = 10
WEIGHT = 0.5
#: Rounds before the repair gives up; the neighbourhood grows by one ring every ``ROUNDS_PER_RING`` rounds.
MAX_ROUNDS = 40
ROUNDS_PER_RING = 4
#: The repair stops as not local once the smoothed neighbourhood holds this fraction of the vertices.
MAX_REGION_FRACTION = 0.25


class RepairError(MeshError):
    """A self-intersecting surface that local smoothing could not untangle; the message says what to do."""


@dataclass(frozen=True)
class RepairResult:
    """What :func:`repair_self_intersections` did.

    Attributes:
        mesh: the repaired :class:`~cortexwarp.TriangleMesh` (the input itself where nothing intersected).
        pairs_before: intersecting pairs of triangles in the input.
        vertices_moved: vertices whose position changed.
        max_displacement: the largest distance a vertex moved [length of the mesh].
        rounds: smoothing rounds run.
    """

    mesh: object
    pairs_before: int
    vertices_moved: int
    max_displacement: float
    rounds: int

    def summary(self) -> str:
        """One sentence for the command's output."""
        if not self.pairs_before:
            return "no self-intersections: nothing to repair"
        return (
            f"repaired {self.pairs_before} self-intersecting pairs of triangles: moved {self.vertices_moved} vertices, "
            f"the largest displacement {self.max_displacement:.4g} mm ({self.rounds} rounds of local smoothing)"
        )

    def to_dict(self) -> dict:
        """The report for ``run.json``."""
        return {
            "pairs_before": self.pairs_before,
            "vertices_moved": self.vertices_moved,
            "max_displacement": self.max_displacement,
            "rounds": self.rounds,
        }


def intersecting_pairs(vertices: np.ndarray, faces: np.ndarray, *, clearance: float = 0.0, device: str = "cpu") -> np.ndarray:
    """(P, 2) int64 every pair (t, u), t < u, of triangles that share no vertex and intersect (or,
    with ``clearance`` [length] > 0, lie closer than it), sorted.

    The exact test of the ``[self_intersection]`` rule, run on ``device`` at float32 positions
    relative to the centroid (as the run tests its initial mesh).
    """
    from .kernels import collision as C

    device = resolve_device(device)
    vertices = np.asarray(vertices, dtype=np.float64)
    x = wp.array((vertices - vertices.mean(axis=0)).astype(np.float32), dtype=wp.vec3, device=device)
    tris = wp.array(np.asarray(faces, dtype=np.int32), dtype=wp.vec3i, device=device)
    T = len(faces)
    lowers = wp.empty(T, dtype=wp.vec3, device=device)
    uppers = wp.empty(T, dtype=wp.vec3, device=device)
    wp.launch(C.triangle_bounds, dim=T, inputs=[tris, x], outputs=[lowers, uppers], device=device)
    bvh = wp.Bvh(lowers, uppers, constructor="median")
    count = wp.zeros(1, dtype=wp.int32, device=device)
    found = wp.zeros(1, dtype=wp.vec2i, device=device)
    for _ in range(2):  # count, then gather all of them
        count.zero_()
        wp.launch(
            C.find_intersections, dim=T, inputs=[bvh.id, tris, float(clearance), x, lowers, uppers], outputs=[count, found], device=device
        )
        total = int(count.numpy()[0])
        if total <= len(found):
            break
        found = wp.zeros(total, dtype=wp.vec2i, device=device)
    pairs = found.numpy()[:total].astype(np.int64).reshape(-1, 2)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def _adjacency(edges: np.ndarray, num_vertices: int):
    from scipy.sparse import csr_matrix

    i, j = edges[:, 0], edges[:, 1]
    ones = np.ones(2 * len(edges))
    return csr_matrix((ones, (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(num_vertices, num_vertices))


def default_clearance(params=None):
    """The clearance rule of ``[self_intersection]`` (``params``, default: the section's defaults) as a
    function of a mesh's vertices [length] (:func:`cortexwarp.constraints.clearance_for`)."""
    from types import SimpleNamespace

    from .constraints import clearance_for
    from .scene import SelfIntersectionParams

    params = params if params is not None else SelfIntersectionParams()

    def rule(mesh, vertices: np.ndarray) -> float:
        return clearance_for(params, SimpleNamespace(vertices=vertices, topology=mesh.topology, name=mesh.name), mesh.name)

    return rule


def repair_self_intersections(mesh, *, clearance=None, device: str = "cpu") -> RepairResult:
    """Untangle ``mesh`` (a :class:`~cortexwarp.TriangleMesh`) by local smoothing (module docstring).

    ``clearance``: a function (mesh, (V, 3) vertices) -> the distance [length] below which two
    triangles that share no vertex count as touching, evaluated on the surface of each round; None:
    the run's default rule (:func:`default_clearance`), so that the result passes the run's initial check.

    Each round takes the vertices of the triangles that intersect, grown by one ring of
    neighbours and one more every ``ROUNDS_PER_RING`` rounds, and moves each of them
    ``PASSES_PER_ROUND`` times toward the mean of its neighbours (weight ``WEIGHT``); then the
    exact test runs again. Raises RepairError after ``MAX_ROUNDS`` rounds, or once the
    neighbourhood would hold more than ``MAX_REGION_FRACTION`` of the vertices.
    """
    from .mesh import TriangleMesh

    faces = mesh.faces
    clearance = clearance if clearance is not None else default_clearance()
    pairs = intersecting_pairs(mesh.vertices, faces, clearance=clearance(mesh, mesh.vertices), device=device)
    if not len(pairs):
        return RepairResult(mesh, 0, 0, 0.0, 0)
    original = np.array(mesh.vertices, dtype=np.float64)
    x = original.copy()
    adjacency = _adjacency(mesh.topology.edges, len(x))
    degree = np.asarray(adjacency.sum(axis=1)).reshape(-1)
    boundary = mesh.topology.boundary_vertex
    before = len(pairs)
    rounds = 0
    while len(pairs):
        if rounds == MAX_ROUNDS:
            raise _failure(mesh, len(pairs), before, rounds, x, original, "after the most rounds")
        rings = 1 + rounds // ROUNDS_PER_RING
        region = np.zeros(len(x), dtype=bool)
        region[faces[np.unique(pairs)].reshape(-1)] = True
        for _ in range(rings):
            region |= adjacency @ region.astype(np.float64) > 0
        region &= ~boundary  # a boundary stays where it is: its vertices have no full ring to average
        if region.sum() > MAX_REGION_FRACTION * len(x):
            raise _failure(mesh, len(pairs), before, rounds, x, original, f"once the neighbourhood reached {region.sum()} vertices")
        for _ in range(PASSES_PER_ROUND):
            mean = (adjacency @ x) / degree[:, None]
            x[region] += WEIGHT * (mean[region] - x[region])
        rounds += 1
        pairs = intersecting_pairs(x, faces, clearance=clearance(mesh, x), device=device)
    repaired = TriangleMesh(x, faces, name=mesh.name)
    repaired.notes = [*mesh.notes]
    shift = np.linalg.norm(x - original, axis=1)
    result = RepairResult(repaired, before, int(np.count_nonzero(shift > 0)), float(shift.max()), rounds)
    repaired.notes.append(result.summary())
    return result


def _failure(mesh, left: int, before: int, rounds: int, x, original, when: str) -> RepairError:
    moved = np.linalg.norm(x - original, axis=1)
    return RepairError(
        f"{mesh.name}: the initial mesh intersects itself ({before} pairs of triangles) and local smoothing could not "
        f"untangle it: {left} pairs still intersect {when} ({rounds} rounds, {np.count_nonzero(moved)} vertices moved "
        f"up to {moved.max():.4g} mm); repair it with a mesh tool (FreeSurfer mris_remove_intersection, MeshLab) and "
        "look at it with: cortexwarp check MESH"
    )
