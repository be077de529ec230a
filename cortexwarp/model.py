"""Model (fixed device arrays) and State (what a step changes), struct-of-arrays on one Warp device.

Units: lengths in mm (the mesh's units), areas in mm^2, time in the model's
time unit (the paper's: one step is dt = 0.05 of them).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import warp as wp

from .topology import Topology

__all__ = ["Model", "State"]


@dataclasses.dataclass
class State:
    """Everything a step changes. V vertices, E edges, T triangles."""

    x: wp.array
    """(V,) vec3 positions [mm], relative to the model's ``origin``."""
    v: wp.array
    """(V,) vec3 velocities [mm / time]."""
    a: wp.array
    """(V,) vec3 accelerations [mm / time^2]."""
    rest_length: wp.array
    """(E,) float32 elastic rest lengths L_e [mm]."""
    bending_rest_length: wp.array
    """(E,) float32 bending rest lengths B_e [mm] (unused on boundary edges)."""
    rest_area: wp.array
    """(T,) float32 triangle rest areas A_t [mm^2]."""

    def clone(self, *, share: tuple[str, ...] = ()) -> State:
        """A copy on the same device; the fields named in ``share`` alias this state's arrays."""
        return State(
            **{
                f.name: getattr(self, f.name) if f.name in share else wp.clone(getattr(self, f.name))
                for f in dataclasses.fields(self)
            }
        )

    def assign(self, other: State) -> None:
        """Copy every field of ``other`` into this state (device to device)."""
        for f in dataclasses.fields(self):
            dst, src = getattr(self, f.name), getattr(other, f.name)
            if dst.ptr != src.ptr:
                wp.copy(dst, src)


def _per_triangle(value, num_triangles: int) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 0:
        array = np.full(num_triangles, float(array))
    return array.astype(np.float32)


class Model:
    """The fixed part of a simulation: topology, per-triangle parameters and constants.

    Make the initial state with :meth:`state`. The parameters (:attr:`FIXED`) are read-only
    once built: the solver compiles its kernels for them (a zero stiffness or damping leaves
    its term out) and captured graphs hold their values, so a later change could not take
    effect. Set them in the scene and build a new :class:`~cortexwarp.Simulation`.
    """

    FIXED = (
        "elastic_stiffness",
        "elastic_relaxation_time",
        "bending_stiffness",
        "bending_relaxation_time",
        "density",
        "damping",
        "growth_rate",
        "carrying_capacity",
        "growth_rate_host",
        "carrying_capacity_host",
        "origin",
        "initial_vertices",
    )
    """Attributes that raise AttributeError when assigned after construction."""

    def __init__(
        self,
        vertices: np.ndarray,
        topology: Topology,
        *,
        elastic_stiffness: float,
        elastic_relaxation_time: float,
        bending_stiffness: float,
        bending_relaxation_time: float,
        growth_rate,
        carrying_capacity,
        density: float,
        damping: float,
        device: str,
    ):
        """
        Args:
            vertices: (V, 3) initial positions [mm]; the initial mesh is stress-free. Stored on
                the device relative to their centroid (:attr:`origin`).
            topology: the mesh's :class:`~cortexwarp.topology.Topology`.
            elastic_stiffness: K_c [force].
            elastic_relaxation_time: tau_ce [time]; ``inf`` turns elastic plasticity off.
            bending_stiffness: K_b [force].
            bending_relaxation_time: tau_cb [time]; ``inf`` turns bending plasticity off.
            growth_rate: m [1 / time], a scalar or (T,) per triangle.
            carrying_capacity: k [mm^2], a scalar or (T,) per triangle.
            density: rho [mass / mm^2]; vertex mass m_i = rho * A_i.
            damping: c [1 / time], mass-proportional damping.
            device: Warp device alias.
        """
        self.device = device
        self.topology = topology
        self.num_vertices = topology.num_vertices
        self.num_edges = topology.num_edges
        self.num_triangles = topology.num_triangles
        self.elastic_stiffness = float(elastic_stiffness)
        self.elastic_relaxation_time = float(elastic_relaxation_time)
        self.bending_stiffness = float(bending_stiffness)
        self.bending_relaxation_time = float(bending_relaxation_time)
        self.density = float(density)
        self.damping = float(damping)
        self.growth_rate_host = _per_triangle(growth_rate, self.num_triangles)
        self.carrying_capacity_host = _per_triangle(carrying_capacity, self.num_triangles)
        vertices = np.asarray(vertices, dtype=np.float64)
        self.origin = vertices.mean(axis=0) if len(vertices) else np.zeros(3)
        """(3,) float64 [mm]: device positions are stored relative to this point, the initial
        centroid, so that float32 keeps its resolution for a mesh far from the coordinate
        origin (scanner coordinates); :meth:`Simulation.positions` adds it back."""
        self.initial_vertices = np.ascontiguousarray(vertices - self.origin, dtype=np.float32)
        """(V, 3) float32 initial positions relative to :attr:`origin` [mm]."""

        t = topology
        arr = lambda data, dtype: wp.array(data, dtype=dtype, device=device)  # noqa: E731
        self.faces = arr(t.faces, wp.vec3i)
        """(T,) vec3i triangle vertex indices."""
        self.edges = arr(t.edges, wp.vec2i)
        """(E,) vec2i edge end points (i, j)."""
        self.flaps = arr(t.flaps, wp.vec2i)
        """(E,) vec2i flap vertices (p, q), -1 on boundary edges."""
        self.edge_triangles = arr(t.edge_triangles, wp.vec2i)
        """(E,) vec2i the edge's triangles, -1 for a missing second one."""
        self.edge_owns = arr(self._edge_ownership(t), wp.int32)
        """(E,) int32 bit s set: this edge writes the grown rest area of edge_triangles[e, s]."""
        self.vertex_edge_start = arr(t.vertex_edge_start, wp.int32)
        self.vertex_edges = arr(t.vertex_edges, wp.int32)
        self.vertex_flap_start = arr(t.vertex_flap_start, wp.int32)
        self.vertex_flaps = arr(t.vertex_flaps, wp.int32)
        self.vertex_triangle_start = arr(t.vertex_triangle_start, wp.int32)
        self.vertex_triangles = arr(t.vertex_triangles, wp.int32)
        self.boundary_vertex = arr(t.boundary_vertex.astype(np.int32), wp.int32)
        self.growth_rate = arr(self.growth_rate_host, wp.float32)
        """(T,) float32 m per triangle [1 / time]."""
        self.carrying_capacity = arr(self.carrying_capacity_host, wp.float32)
        """(T,) float32 k per triangle [mm^2]."""
        self._built = True

    def __setattr__(self, name: str, value) -> None:
        if name in self.FIXED and getattr(self, "_built", False):
            where = f"set model.{name} in the scene" if name in self.FIXED[:8] else "build it from another mesh"
            raise AttributeError(
                f"Model.{name} is fixed once the Simulation is built (its kernels and graphs are made for it); "
                f"{where} and build a new Simulation"
            )
        super().__setattr__(name, value)

    @staticmethod
    def _edge_ownership(t: Topology) -> np.ndarray:
        # Each triangle's rest area is written by exactly one of its edges: the lowest-numbered.
        owner = np.full(t.num_triangles, t.num_edges, dtype=np.int64)
        tris = t.edge_triangles.reshape(-1)
        eids = np.repeat(np.arange(t.num_edges), 2)
        valid = tris >= 0
        np.minimum.at(owner, tris[valid], eids[valid])
        owns = np.zeros(t.num_edges, dtype=np.int32)
        for side in range(2):
            tri = t.edge_triangles[:, side]
            mine = (tri >= 0) & (owner[np.maximum(tri, 0)] == np.arange(t.num_edges))
            owns |= mine.astype(np.int32) << side
        return owns

    @property
    def has_growth(self) -> bool:
        return bool(np.any(self.growth_rate_host != 0.0))

    @property
    def has_elastic_plasticity(self) -> bool:
        return math.isfinite(self.elastic_relaxation_time)

    @property
    def has_bending_plasticity(self) -> bool:
        return math.isfinite(self.bending_relaxation_time)

    def state(self) -> State:
        """The initial state: the mesh at rest (v = a = 0), rest lengths and areas measured on it."""
        x = self.initial_vertices.astype(np.float64)  # the float32 positions, measured exactly
        t = self.topology
        lengths = np.linalg.norm(x[t.edges[:, 0]] - x[t.edges[:, 1]], axis=1)
        interior = t.flaps[:, 0] >= 0
        bend = np.zeros(self.num_edges)
        p, q = t.flaps[interior, 0], t.flaps[interior, 1]
        bend[interior] = np.linalg.norm(x[p] - x[q], axis=1)
        f = t.faces
        areas = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1)
        d = self.device
        return State(
            x=wp.array(self.initial_vertices, dtype=wp.vec3, device=d),
            v=wp.zeros(self.num_vertices, dtype=wp.vec3, device=d),
            a=wp.zeros(self.num_vertices, dtype=wp.vec3, device=d),
            rest_length=wp.array(lengths.astype(np.float32), dtype=wp.float32, device=d),
            bending_rest_length=wp.array(bend.astype(np.float32), dtype=wp.float32, device=d),
            rest_area=wp.array(areas.astype(np.float32), dtype=wp.float32, device=d),
        )
