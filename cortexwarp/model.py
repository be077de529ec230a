"""Model (fixed device arrays) and State (what a step changes), struct-of-arrays on one Warp device.

Units: lengths in mm (the mesh's units), areas in mm^2, time in the model's
time unit (the paper's: one step is dt = 0.05 of them).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import warp as wp

from .kernels.worlds import ModelArrays
from .topology import Topology

__all__ = ["Model", "State", "Worlds"]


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


@dataclasses.dataclass
class Worlds:
    """How a batch's model is laid out: worlds concatenated, each a contiguous range.

    World w owns vertices ``vertex_start[w]:vertex_start[w + 1]`` of the batch, and likewise
    its edges and triangles; every index in the batch's arrays is global (offset by the
    world's start), so one kernel thread serves one vertex or edge of the whole batch.
    """

    models: tuple
    """The B worlds' own :class:`Model` objects (their measures and monitor run on them)."""
    vertex_start: np.ndarray
    """(B + 1,) int64 prefix sums of the worlds' vertex counts."""
    edge_start: np.ndarray
    """(B + 1,) int64 prefix sums of the worlds' edge counts."""
    triangle_start: np.ndarray
    """(B + 1,) int64 prefix sums of the worlds' triangle counts."""
    vertex_world: wp.array
    """(V,) int32 the world of each vertex of the batch."""
    edge_world: wp.array
    """(E,) int32 the world of each edge of the batch."""

    def __len__(self) -> int:
        return len(self.models)

    def vertices(self, w: int) -> slice:
        """World w's range of the batch's vertices."""
        return slice(int(self.vertex_start[w]), int(self.vertex_start[w + 1]))

    def edges(self, w: int) -> slice:
        """World w's range of the batch's edges."""
        return slice(int(self.edge_start[w]), int(self.edge_start[w + 1]))

    def triangles(self, w: int) -> slice:
        """World w's range of the batch's triangles."""
        return slice(int(self.triangle_start[w]), int(self.triangle_start[w + 1]))


def _concatenate_topologies(topologies) -> Topology:
    """The disjoint union of meshes: each one's indices offset by the counts before it."""
    V = np.cumsum([0] + [t.num_vertices for t in topologies])
    E = np.cumsum([0] + [t.num_edges for t in topologies])
    T = np.cumsum([0] + [t.num_triangles for t in topologies])

    def offset(name, base, keep_negative=False):
        parts = []
        for t, b in zip(topologies, base):
            a = getattr(t, name).astype(np.int64)
            parts.append(np.where(a >= 0, a + b, a) if keep_negative else a + b)
        return np.ascontiguousarray(np.concatenate(parts), dtype=np.int32)

    def starts(name, lists):
        parts = [getattr(topologies[0], name)[:1].astype(np.int64)]
        for t, b in zip(topologies, lists):
            parts.append(getattr(t, name)[1:].astype(np.int64) + b)
        return np.ascontiguousarray(np.concatenate(parts), dtype=np.int32)

    flap_counts = np.cumsum([0] + [len(t.vertex_flaps) for t in topologies])
    return Topology(
        num_vertices=int(V[-1]),
        faces=offset("faces", V),
        edges=offset("edges", V),
        edge_triangles=offset("edge_triangles", T, keep_negative=True),
        flaps=offset("flaps", V, keep_negative=True),
        vertex_edge_start=starts("vertex_edge_start", 2 * E),
        vertex_edges=offset("vertex_edges", 2 * E),
        vertex_flap_start=starts("vertex_flap_start", flap_counts),
        vertex_flaps=offset("vertex_flaps", 2 * E),
        vertex_triangle_start=starts("vertex_triangle_start", 3 * T),
        vertex_triangles=offset("vertex_triangles", 3 * T),
        boundary_vertex=np.concatenate([t.boundary_vertex for t in topologies]),
    )


class Model:
    """The fixed part of a simulation: topology, per-triangle parameters and constants.

    Build with :meth:`from_mesh` (one world) or :meth:`concatenate` (a batch); make the
    initial state with :meth:`state`. The parameters (:attr:`FIXED`) are read-only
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
        "pressure",
        "growth_rate",
        "carrying_capacity",
        "growth_rate_host",
        "carrying_capacity_host",
        "origin",
        "initial_vertices",
    )
    """Attributes that raise AttributeError when assigned after construction."""

    worlds: Worlds | None = None
    """The batch layout of a model made by :meth:`concatenate`; None for one world."""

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
        pressure: float = 0.0,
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
            pressure: P [force / mm^2], the pressure inside the closed surface; 0: none.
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
        self.pressure = float(pressure)
        self.growth_rate_host = _per_triangle(growth_rate, self.num_triangles)
        self.carrying_capacity_host = _per_triangle(carrying_capacity, self.num_triangles)
        vertices = np.asarray(vertices, dtype=np.float64)
        self.origin = vertices.mean(axis=0) if len(vertices) else np.zeros(3)
        """(3,) float64 [mm]: device positions are stored relative to this point, the initial
        centroid, so that float32 keeps its resolution for a mesh far from the coordinate
        origin (scanner coordinates); :meth:`Simulation.positions` adds it back."""
        self.initial_vertices = np.ascontiguousarray(vertices - self.origin, dtype=np.float32)
        """(V, 3) float32 initial positions relative to :attr:`origin` [mm]."""
        self._upload()

    @classmethod
    def from_mesh(cls, mesh, params, device: str, *, fields: dict | None = None) -> Model:
        """The model of ``mesh`` (a :class:`~cortexwarp.TriangleMesh`) with the constants of
        ``params`` (a scene's ``[model]``, :class:`~cortexwarp.scene.ModelParams`) on ``device``.

        ``fields``: ``growth_rate`` and ``carrying_capacity`` as numbers or (T,) arrays, in place
        of ``params``' (:meth:`Scene.model_fields <cortexwarp.Scene.model_fields>` evaluates a
        scene's fields on its mesh)."""
        fields = fields or {}
        return cls(
            mesh.vertices,
            mesh.topology,
            elastic_stiffness=params.elastic_stiffness,
            elastic_relaxation_time=params.elastic_relaxation_time,
            bending_stiffness=params.bending_stiffness,
            bending_relaxation_time=params.bending_relaxation_time,
            growth_rate=fields.get("growth_rate", params.growth_rate),
            carrying_capacity=fields.get("carrying_capacity", params.carrying_capacity),
            density=params.density,
            damping=params.damping,
            pressure=params.pressure,
            device=device,
        )

    @classmethod
    def concatenate(cls, models) -> Model:
        """One model of the worlds ``models`` (each a :class:`Model`, all on one device), laid out
        as :class:`Worlds`. Its per-world constants stay on the worlds' models; its own scalar
        constants are None. The positions are stored relative to each world's own origin."""
        models = tuple(models)
        device = models[0].device
        if any(m.device != device for m in models):
            raise ValueError("the worlds of a batch must be on one device")
        self = cls.__new__(cls)
        self.device = device
        self.topology = _concatenate_topologies([m.topology for m in models])
        self.num_vertices = self.topology.num_vertices
        self.num_edges = self.topology.num_edges
        self.num_triangles = self.topology.num_triangles
        for name in ("elastic_stiffness", "elastic_relaxation_time", "bending_stiffness", "bending_relaxation_time"):
            setattr(self, name, None)
        self.density = self.damping = self.pressure = None
        self.growth_rate_host = np.concatenate([m.growth_rate_host for m in models])
        self.carrying_capacity_host = np.concatenate([m.carrying_capacity_host for m in models])
        self.origin = None
        self.initial_vertices = np.concatenate([m.initial_vertices for m in models])
        self._upload()
        counts = lambda name: np.cumsum([0] + [getattr(m, name) for m in models])  # noqa: E731
        vertex_start, edge_start = counts("num_vertices"), counts("num_edges")
        world_of = lambda start: wp.array(  # noqa: E731
            np.repeat(np.arange(len(models), dtype=np.int32), np.diff(start)), dtype=wp.int32, device=device
        )
        self.worlds = Worlds(
            models=models,
            vertex_start=vertex_start,
            edge_start=edge_start,
            triangle_start=counts("num_triangles"),
            vertex_world=world_of(vertex_start),
            edge_world=world_of(edge_start),
        )
        self.arrays.vertex_world = self.worlds.vertex_world
        self.arrays.edge_world = self.worlds.edge_world
        return self

    def _upload(self) -> None:
        """The topology and the per-triangle parameters as device arrays."""
        t = self.topology
        device = self.device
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
        self.arrays = ModelArrays()
        """These arrays as one :class:`~cortexwarp.kernels.worlds.ModelArrays` struct, as the step kernels read them."""
        for name in ModelArrays.vars:
            if name not in ("vertex_world", "edge_world"):
                setattr(self.arrays, name, getattr(self, name))
        self._built = True

    def __setattr__(self, name: str, value) -> None:
        if name in self.FIXED and getattr(self, "_built", False):
            where = f"set model.{name} in the scene" if name in self.FIXED[:9] else "build it from another mesh"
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

    def world_state(self, state: State, w: int) -> State:
        """World w's part of a batch's ``state``: views of its ranges (no copy), laid out as
        that world's own model's state."""
        W = self.worlds
        v, e, t = W.vertices(w), W.edges(w), W.triangles(w)
        return State(
            x=state.x[v],
            v=state.v[v],
            a=state.a[v],
            rest_length=state.rest_length[e],
            bending_rest_length=state.bending_rest_length[e],
            rest_area=state.rest_area[t],
        )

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
