"""An independent float64 NumPy implementation of the discrete model (the contract in docs/model.md).

The tests compare the Warp simulator against this module. It is written from
the model's contract alone and shares no code with the simulator: it builds its
own topology, forces, explicit Newmark step, rest-state update and measures.

Orderings: edges are the unique undirected vertex pairs sorted by
(smaller index, larger index); flaps are the interior edges in the same order.
Units: lengths in the mesh's units (mm), areas in squared mesh units, time in
the model's time units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

__all__ = [
    "MEASURE_NAMES",
    "RefTopology",
    "ReferenceSimulation",
    "angles",
    "compact",
    "convex_hull_area",
    "edge_permutation",
    "cotangents",
    "hex_patch",
    "icosphere",
    "jittered_sphere",
    "measures",
    "pressure_energy",
    "pressure_forces",
    "reference_topology",
    "spring_energy",
    "spring_forces",
    "torus",
    "torus_curvatures",
    "triangle_areas",
    "vertex_areas",
]

MEASURE_NAMES = (
    "area",
    "mean_abs_gaussian_curvature",
    "mean_abs_mean_curvature",
    "gyrification_index",
)


@dataclass(frozen=True)
class RefTopology:
    """Edges and flaps of a triangle mesh.

    ``E`` edges, ``F`` interior edges (flaps), ``T`` triangles, ``V`` vertices.
    """

    num_vertices: int
    faces: np.ndarray
    """(T, 3) int64 vertex indices."""
    edges: np.ndarray
    """(E, 2) int64 (i, j) with i < j, sorted lexicographically."""
    edge_triangles: np.ndarray
    """(E, 2) int64 triangles holding the edge; second entry -1 on a boundary edge."""
    flap_edges: np.ndarray
    """(F,) int64 indices into :attr:`edges` of the interior edges, ascending."""
    flaps: np.ndarray
    """(F, 2) int64 (p, q): the vertices opposite flap edge ``flap_edges[f]``."""
    boundary_vertex: np.ndarray
    """(V,) bool: vertex lies on an edge with a single triangle."""


def reference_topology(faces: np.ndarray, num_vertices: int) -> RefTopology:
    """Edges, edge triangles and flaps of a manifold triangle mesh, by brute force over half-edges."""
    faces = np.asarray(faces, dtype=np.int64)
    found: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for t, tri in enumerate(faces):
        for c in range(3):
            a, b, opposite = int(tri[c]), int(tri[(c + 1) % 3]), int(tri[(c + 2) % 3])
            found.setdefault((min(a, b), max(a, b)), []).append((t, opposite))
    keys = sorted(found)
    E = len(keys)
    edges = np.array(keys, dtype=np.int64).reshape(E, 2)
    edge_triangles = np.full((E, 2), -1, dtype=np.int64)
    flap_edges, flaps = [], []
    for e, key in enumerate(keys):
        entries = found[key]
        if len(entries) > 2:
            raise ValueError(f"non-manifold edge {key}")
        for side, (t, _) in enumerate(entries):
            edge_triangles[e, side] = t
        if len(entries) == 2:
            flap_edges.append(e)
            flaps.append((entries[0][1], entries[1][1]))
    boundary_vertex = np.zeros(num_vertices, dtype=bool)
    boundary_vertex[edges[edge_triangles[:, 1] < 0].reshape(-1)] = True
    return RefTopology(
        num_vertices=int(num_vertices),
        faces=faces,
        edges=edges,
        edge_triangles=edge_triangles,
        flap_edges=np.array(flap_edges, dtype=np.int64),
        flaps=np.array(flaps, dtype=np.int64).reshape(-1, 2),
        boundary_vertex=boundary_vertex,
    )


# --------------------------------------------------------------------------- geometry


def triangle_areas(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(T,) areas of the triangles of positions ``x`` (V, 3)."""
    a, b, c = (x[faces[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def vertex_areas(triangle_area: np.ndarray, faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(V,) vertex areas A_i = sum over triangles containing i of A_t / 3."""
    out = np.zeros(num_vertices)
    for k in range(3):
        np.add.at(out, faces[:, k], triangle_area / 3.0)
    return out


def angles(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(T, 3) interior angle of each triangle at each of its corners (radians)."""
    out = np.empty(faces.shape, dtype=np.float64)
    for k in range(3):
        p = x[faces[:, k]]
        u = x[faces[:, (k + 1) % 3]] - p
        w = x[faces[:, (k + 2) % 3]] - p
        out[:, k] = np.arctan2(np.linalg.norm(np.cross(u, w), axis=1), np.einsum("ij,ij->i", u, w))
    return out


def cotangents(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(T, 3) cotangent of each triangle's angle at each corner."""
    out = np.empty(faces.shape, dtype=np.float64)
    for k in range(3):
        p = x[faces[:, k]]
        u = x[faces[:, (k + 1) % 3]] - p
        w = x[faces[:, (k + 2) % 3]] - p
        out[:, k] = np.einsum("ij,ij->i", u, w) / np.linalg.norm(np.cross(u, w), axis=1)
    return out


def convex_hull_area(x: np.ndarray) -> float:
    """Surface area of the convex hull of the points ``x`` (V, 3)."""
    return float(ConvexHull(np.asarray(x, dtype=np.float64)).area)


# --------------------------------------------------------------------------- springs


def _pair_energy(x, pairs, rest, stiffness):
    d = x[pairs[:, 0]] - x[pairs[:, 1]]
    length = np.linalg.norm(d, axis=1)
    return float(np.sum(stiffness * (length - rest - rest * np.log(length / rest))))


def _pair_forces(x, pairs, rest, stiffness, out):
    d = x[pairs[:, 0]] - x[pairs[:, 1]]
    length = np.linalg.norm(d, axis=1)
    f = (-stiffness * (length - rest) / length**2)[:, None] * d
    np.add.at(out, pairs[:, 0], f)
    np.add.at(out, pairs[:, 1], -f)


def spring_energy(x, topo: RefTopology, rest_lengths, bending_rest_lengths, elastic_stiffness, bending_stiffness) -> float:
    """Spring energy sum_e K (l - L - L ln(l / L)) of the elastic edges and the bending flaps.

    ``rest_lengths`` (E,) in edge order, ``bending_rest_lengths`` (F,) in flap order.
    Its negative gradient is the force law of the model.
    """
    x = np.asarray(x, dtype=np.float64)
    energy = _pair_energy(x, topo.edges, rest_lengths, elastic_stiffness)
    if len(topo.flaps):
        energy += _pair_energy(x, topo.flaps, bending_rest_lengths, bending_stiffness)
    return energy


def spring_forces(x, topo: RefTopology, rest_lengths, bending_rest_lengths, elastic_stiffness, bending_stiffness) -> np.ndarray:
    """(V, 3) elastic + bending spring forces f = -K (l - L) / l^2 d at positions ``x``."""
    x = np.asarray(x, dtype=np.float64)
    out = np.zeros_like(x)
    _pair_forces(x, topo.edges, rest_lengths, elastic_stiffness, out)
    if len(topo.flaps):
        _pair_forces(x, topo.flaps, bending_rest_lengths, bending_stiffness, out)
    return out


# --------------------------------------------------------------------------- the step


class ReferenceSimulation:
    """The model stepped in float64 with explicit Newmark (beta = 0, any gamma) and damping.

    Parameters carry the scene's names; ``growth_rate`` (m, 1 / time) and
    ``carrying_capacity`` (k, squared length) are scalars or (T,) arrays.
    State: ``x``, ``v``, ``a`` (V, 3); ``rest_lengths`` (E,); ``bending_rest_lengths`` (F,);
    ``rest_areas`` (T,); ``time``; ``step_count``.
    """

    def __init__(
        self,
        vertices,
        faces,
        *,
        elastic_stiffness=1.0,
        elastic_relaxation_time=1000.0,
        bending_stiffness=5.0,
        bending_relaxation_time=1000.0,
        growth_rate=0.002,
        carrying_capacity=3.0,
        density=1.0,
        damping=0.5,
        pressure=0.0,
        dt=0.05,
        beta=0.0,
        gamma=0.5,
    ):
        if beta != 0.0:
            raise ValueError("the reference implements explicit Newmark only (beta = 0)")
        self.x = np.array(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.topo = reference_topology(self.faces, len(self.x))
        T = len(self.faces)
        self.v = np.zeros_like(self.x)
        self.a = np.zeros_like(self.x)
        self.rest_lengths = self._edge_lengths(self.x)
        self.bending_rest_lengths = self._flap_lengths(self.x)
        self.rest_areas = triangle_areas(self.x, self.faces)
        self.Kc = float(elastic_stiffness)
        self.Kb = float(bending_stiffness)
        self.tau_c = float(elastic_relaxation_time)
        self.tau_b = float(bending_relaxation_time)
        self.m = np.broadcast_to(np.asarray(growth_rate, dtype=np.float64), (T,)).copy()
        self.k = np.broadcast_to(np.asarray(carrying_capacity, dtype=np.float64), (T,)).copy()
        self.rho = float(density)
        self.c = float(damping)
        self.P = float(pressure)
        self.dt = float(dt)
        self.gamma = float(gamma)
        self.time = 0.0
        self.step_count = 0
        self.masses = self._masses()

    def _edge_lengths(self, x):
        e = self.topo.edges
        return np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)

    def _flap_lengths(self, x):
        f = self.topo.flaps
        return np.linalg.norm(x[f[:, 0]] - x[f[:, 1]], axis=1)

    def _masses(self):
        return self.rho * vertex_areas(self.rest_areas, self.faces, len(self.x))

    def spring_forces(self, x=None) -> np.ndarray:
        """(V, 3) spring forces at ``x`` (default: the current positions) with the current rest lengths."""
        return spring_forces(
            self.x if x is None else x, self.topo, self.rest_lengths, self.bending_rest_lengths, self.Kc, self.Kb
        )

    def step(self, n: int = 1) -> None:
        """Advance ``n`` steps of size ``dt`` in the order of docs/model.md, *The step*."""
        for _ in range(n):
            self._step()

    def _update_rest_state(self, x_new) -> None:
        """Spec step 5 at the positions after the step: growth, rest-length growth, plasticity, masses."""
        dt = self.dt
        old = self.rest_areas
        new = self.k / (1.0 + (self.k / old - 1.0) * np.exp(-self.m * dt))
        g = new / old
        et = self.topo.edge_triangles
        has_two = et[:, 1] >= 0
        g_sum = g[et[:, 0]] + np.where(has_two, g[np.maximum(et[:, 1], 0)], 0.0)
        s = np.sqrt(g_sum / np.where(has_two, 2.0, 1.0))
        rest = self.rest_lengths * s
        bending = self.bending_rest_lengths * s[self.topo.flap_edges]
        lengths = self._edge_lengths(x_new)
        self.rest_lengths = lengths + (rest - lengths) * np.exp(-dt / self.tau_c)
        flap_lengths = self._flap_lengths(x_new)
        self.bending_rest_lengths = flap_lengths + (bending - flap_lengths) * np.exp(-dt / self.tau_b)
        self.rest_areas = new
        self.masses = self._masses()

    def _step(self) -> None:
        dt, gamma, c = self.dt, self.gamma, self.c
        # 1. predictor (beta = 0)
        x_new = self.x + dt * self.v + 0.5 * dt * dt * self.a
        v_pred = self.v + dt * (1.0 - gamma) * self.a
        # 2. acceleration at x_{n+1}, masses from the current rest areas
        force = self.spring_forces(x_new) + pressure_forces(x_new, self.faces, self.P)
        a_new = (force / self.masses[:, None] - c * v_pred) / (1.0 + gamma * dt * c)
        # 3. corrector
        v_new = v_pred + gamma * dt * a_new
        self.x, self.v, self.a = x_new, v_new, a_new
        # 5. rest state: growth, rest-length growth, plasticity, masses
        self._update_rest_state(x_new)
        self.step_count += 1
        self.time = self.step_count * dt


def pressure_energy(x, faces, pressure: float) -> float:
    """-P V of a closed surface, V = (1/6) sum over triangles of x_0 . (x_1 x x_2)."""
    x = np.asarray(x, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    volume = np.einsum("ij,ij->", x[f[:, 0]], np.cross(x[f[:, 1]], x[f[:, 2]])) / 6.0
    return -float(pressure) * volume


def pressure_forces(x, faces, pressure: float) -> np.ndarray:
    """(V, 3) forces P dV/dx_i of a pressure P inside a closed surface: triangle (0, 1, 2) adds
    P (x_1 x x_2) / 6 to vertex 0, and likewise cyclically."""
    x = np.asarray(x, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    out = np.zeros_like(x)
    for k in range(3):
        np.add.at(out, f[:, k], np.cross(x[f[:, (k + 1) % 3]], x[f[:, (k + 2) % 3]]))
    return float(pressure) / 6.0 * out


# --------------------------------------------------------------------------- measures


def measures(vertices, faces, *, per_vertex: bool = False) -> dict:
    """The model's measures of a surface, in float64.

    Returns ``area`` (squared length), ``mean_abs_gaussian_curvature`` (1 / length^2),
    ``mean_abs_mean_curvature`` (1 / length), ``gyrification_index`` (dimensionless);
    with ``per_vertex`` also ``gaussian_curvature`` and ``mean_curvature`` (V,), NaN on
    boundary vertices, and ``vertex_area`` (V,) (current area / 3 per triangle).
    """
    x = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    V = len(x)
    topo = reference_topology(faces, V)
    area_t = triangle_areas(x, faces)
    area_v = vertex_areas(area_t, faces, V)

    angle_sum = np.zeros(V)
    ang = angles(x, faces)
    for k in range(3):
        np.add.at(angle_sum, faces[:, k], ang[:, k])
    K = (2.0 * np.pi - angle_sum) / area_v

    # Cotangent Laplacian: the corner k's cotangent weighs the edge opposite it.
    cot = cotangents(x, faces)
    lap = np.zeros_like(x)
    for k in range(3):
        i = faces[:, (k + 1) % 3]
        j = faces[:, (k + 2) % 3]
        w = cot[:, k][:, None]
        np.add.at(lap, i, w * (x[j] - x[i]))
        np.add.at(lap, j, w * (x[i] - x[j]))
    lap /= 2.0 * area_v[:, None]
    normal = np.zeros_like(x)
    cross = np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]])
    for k in range(3):
        np.add.at(normal, faces[:, k], cross)
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    H = -0.5 * np.einsum("ij,ij->i", lap, normal)

    interior = ~topo.boundary_vertex
    K[~interior] = np.nan
    H[~interior] = np.nan
    w = area_v[interior]
    total = float(area_t.sum())
    out = {
        "area": total,
        "mean_abs_gaussian_curvature": float(np.sum(w * np.abs(K[interior])) / np.sum(w)),
        "mean_abs_mean_curvature": float(np.sum(w * np.abs(H[interior])) / np.sum(w)),
        "gyrification_index": total / convex_hull_area(x),
    }
    if per_vertex:
        out["gaussian_curvature"] = K
        out["mean_curvature"] = H
        out["vertex_area"] = area_v
    return out


# --------------------------------------------------------------------------- test surfaces


def icosphere(subdivisions: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A geodesic sphere: vertices (V, 3) float64 on the sphere of ``radius``, outward faces (T, 3)."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.array(sphere.vertices, dtype=np.float64), np.array(sphere.faces, dtype=np.int64)


def jittered_sphere(subdivisions: int, radius: float, jitter: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere whose vertices are moved radially by a factor 1 + U(-jitter, jitter)."""
    x, faces = icosphere(subdivisions, radius)
    rng = np.random.default_rng(seed)
    return x * (1.0 + jitter * rng.uniform(-1.0, 1.0, size=(len(x), 1))), faces


def torus(R: float, r: float, nu: int, nv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A torus on a regular (u, v) grid, outward faces.

    x = ((R + r cos v) cos u, (R + r cos v) sin u, r sin v); ``nu`` samples of u
    around the axis, ``nv`` of v around the tube. Returns vertices (V, 3),
    faces (2 nu nv, 3), and the parameters u, v (V,) of each vertex.
    """
    u, v = np.meshgrid(2 * np.pi * np.arange(nu) / nu, 2 * np.pi * np.arange(nv) / nv, indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    x = np.stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u), r * np.sin(v)], axis=1)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    i, j = i.reshape(-1), j.reshape(-1)
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    c = ((i + 1) % nu) * nv + (j + 1) % nv
    d = i * nv + (j + 1) % nv
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return x, faces, u, v


def torus_curvatures(R: float, r: float, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Gaussian and mean curvature (outward normal) of the torus at tube angle ``v``."""
    rho = R + r * np.cos(v)
    return np.cos(v) / (r * rho), (R + 2 * r * np.cos(v)) / (2 * r * rho)


def hex_patch(rings: int, edge: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat hexagonal patch of equilateral triangles of side ``edge`` in the z = 0 plane, faces up (+z)."""
    points = {}
    for a in range(-rings, rings + 1):
        for b in range(-rings, rings + 1):
            if abs(a + b) <= rings:
                points[(a, b)] = len(points)
    x = np.array(
        [[edge * (a + 0.5 * b), edge * (np.sqrt(3.0) / 2.0) * b, 0.0] for (a, b) in points], dtype=np.float64
    )
    faces = []
    for a in range(-rings - 1, rings + 1):
        for b in range(-rings - 1, rings + 1):
            up = (points.get((a, b)), points.get((a + 1, b)), points.get((a, b + 1)))
            down = (points.get((a + 1, b)), points.get((a + 1, b + 1)), points.get((a, b + 1)))
            faces += [tri for tri in (up, down) if None not in tri]
    return x, np.array(faces, dtype=np.int64)


def compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop vertices no triangle uses and renumber the faces."""
    used = np.unique(faces)
    index = np.full(len(vertices), -1, dtype=np.int64)
    index[used] = np.arange(len(used))
    return np.asarray(vertices)[used], index[faces]


def edge_permutation(topo: RefTopology, edges: np.ndarray) -> np.ndarray:
    """(E,) indices p such that ``values[p]`` puts per-edge ``values`` given in the order of ``edges`` (E, 2) into ``topo``'s edge order."""
    edges = np.asarray(edges, dtype=np.int64)
    key = np.minimum(edges[:, 0], edges[:, 1]) * topo.num_vertices + np.maximum(edges[:, 0], edges[:, 1])
    ref_key = topo.edges[:, 0] * topo.num_vertices + topo.edges[:, 1]
    order = np.argsort(key)
    pos = np.searchsorted(key[order], ref_key)
    if len(edges) != len(ref_key) or not np.array_equal(key[order][pos], ref_key):
        raise ValueError("the two edge lists are not the same set of edges")
    return order[pos]


# --------------------------------------------------------------------------- implicit Newmark


def spring_stiffness_matrix(
    x, topo: RefTopology, rest_lengths, bending_rest_lengths, elastic_stiffness, bending_stiffness, *, projected=False
):
    """(3V, 3V) scipy CSR matrix K = -dF/dx of the spring forces at ``x``.

    For a spring with d = x_i - x_j, l = |d|, u = d / l the block is
    H = K_s [(l - L) / l^2 (I - u u^T) + L / l^2 u u^T], placed as [[H, -H], [-H, H]].
    Exact by default; ``projected`` clamps the transverse eigenvalue (l - L) / l^2 of a
    compressed spring to 0, making each block positive semi-definite.
    """
    import scipy.sparse as sp

    x = np.asarray(x, dtype=np.float64)
    n = 3 * len(x)
    rows, cols, vals = [], [], []
    groups = [(topo.edges, rest_lengths, elastic_stiffness)]
    if len(topo.flaps):
        groups.append((topo.flaps, bending_rest_lengths, bending_stiffness))
    eye = np.eye(3)
    for pairs, rest, stiffness in groups:
        if stiffness == 0.0:
            continue
        d = x[pairs[:, 0]] - x[pairs[:, 1]]
        length = np.linalg.norm(d, axis=1)
        u = d / length[:, None]
        uu = u[:, :, None] * u[:, None, :]
        transverse = (np.maximum(length - rest, 0.0) if projected else length - rest) / length**2
        H = stiffness * (transverse[:, None, None] * (eye - uu) + (rest / length**2)[:, None, None] * uu)
        k3 = np.arange(3)
        for a, sa in ((0, 1.0), (1, -1.0)):
            for b, sb in ((0, 1.0), (1, -1.0)):
                r = 3 * pairs[:, a][:, None, None] + k3[None, :, None]
                c = 3 * pairs[:, b][:, None, None] + k3[None, None, :]
                rows.append(np.broadcast_to(r, H.shape).reshape(-1))
                cols.append(np.broadcast_to(c, H.shape).reshape(-1))
                vals.append((sa * sb * H).reshape(-1))
    if not rows:
        return sp.csr_matrix((n, n))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


class ImplicitReferenceSimulation(ReferenceSimulation):
    """The model stepped in float64 with implicit Newmark (any beta > 0, any gamma) and damping.

    Each step solves R(a) = M a - F_s(x~ + beta dt^2 a) + c M (v~ + gamma dt a) = 0 for
    a = a_{n+1}, starting from a = a_n, by Newton's method with the exact Jacobian
    J = (1 + c gamma dt) M + beta dt^2 K(x) (K from :func:`spring_stiffness_matrix`, not
    projected) and a sparse direct solve (``scipy.sparse.linalg.spsolve``). R is the
    gradient of the incremental potential
    Phi(a) = 1/2 (1 + c gamma dt) a.M a + c a.M v~ + E(x~ + beta dt^2 a) / (beta dt^2)
    (E: :func:`spring_energy`, bounded below), so Newton is globalised on Phi: a
    backtracking line search, and where the exact step does not get half its length
    (far from the root, J not positive definite) a step of the projected tangent
    (``projected=True``, positive definite) instead. The solve stops when an exact
    Newton correction moves the positions by at most ``newton_tolerance`` (default
    1e-13) times their size, |beta dt^2 delta| <= tol |x~| (2-norms over all vertices);
    that last correction is applied, and Newton converging quadratically there, the
    root is exact to float64 round-off. (A relative residual test cannot serve: near equilibrium F_s and M a are
    both small and the round-off of the spring forces, of order 1e-16 K |x| / L,
    dominates them.) The rest-state update is the explicit reference's. Parameters and
    state as :class:`ReferenceSimulation`, plus ``beta``, ``newton_tolerance`` and
    ``newton_max_iterations``; ``newton_iterations`` counts the Newton iterations of the
    last step.
    """

    def __init__(self, vertices, faces, *, beta=0.25, newton_tolerance=1e-13, newton_max_iterations=50, **params):
        super().__init__(vertices, faces, **params)
        if not beta > 0.0:
            raise ValueError("implicit Newmark needs beta > 0")
        self.beta = float(beta)
        self.newton_tolerance = float(newton_tolerance)
        self.newton_max_iterations = int(newton_max_iterations)
        self.newton_iterations = 0

    def _solve_acceleration(self, x_pred, v_pred):
        """a_{n+1} from the predictor (x~, v~): Newton on R(a) = grad Phi(a), see the class docstring."""
        from scipy.sparse import diags
        from scipy.sparse.linalg import spsolve

        h = self.beta * self.dt**2
        gamma_dt = self.gamma * self.dt
        mass = np.repeat(self.masses, 3)
        inertia = diags((1.0 + self.c * gamma_dt) * mass)
        drag = self.c * mass * v_pred.reshape(-1)
        position_scale = np.linalg.norm(x_pred)

        def positions(acceleration):
            return x_pred + h * acceleration.reshape(-1, 3)

        def potential(acceleration):
            x = positions(acceleration)
            with np.errstate(invalid="ignore", divide="ignore"):
                energy = spring_energy(x, self.topo, self.rest_lengths, self.bending_rest_lengths, self.Kc, self.Kb)
            value = 0.5 * acceleration @ (inertia @ acceleration) + drag @ acceleration + energy / h
            return value if np.isfinite(value) else np.inf

        def residual(acceleration):
            return inertia @ acceleration + drag - self.spring_forces(positions(acceleration)).reshape(-1)

        def line_search(a, r, delta):
            """Armijo backtracking on Phi along -delta (0 if -delta does not descend); a full step
            that lowers |R| is taken as well, since near the root the decrease of Phi drowns in
            its round-off."""
            slope = r @ delta
            if not slope > 0.0:
                return 0.0
            phi, step = potential(a), 1.0
            while potential(a - step * delta) > phi - 1e-4 * step * slope:
                if step == 1.0 and np.linalg.norm(residual(a - delta)) < np.linalg.norm(r):
                    break
                step *= 0.5
                if step < 1e-10:
                    return 0.0
            return step

        a = self.a.reshape(-1).copy()
        for iteration in range(1, self.newton_max_iterations + 1):
            r = residual(a)
            x = positions(a)
            springs = (x, self.topo, self.rest_lengths, self.bending_rest_lengths, self.Kc, self.Kb)
            delta = spsolve((inertia + h * spring_stiffness_matrix(*springs)).tocsc(), r)
            if h * np.linalg.norm(delta) <= self.newton_tolerance * position_scale:
                self.newton_iterations = iteration
                return (a - delta).reshape(-1, 3)
            step = line_search(a, r, delta)
            if step < 0.5:
                # Far from the root (J not positive definite, or a poor model of R): a step of
                # the projected tangent, which is positive definite, so always descends Phi.
                delta = spsolve((inertia + h * spring_stiffness_matrix(*springs, projected=True)).tocsc(), r)
                step = line_search(a, r, delta)
            a = a - step * delta
        raise RuntimeError(f"reference Newton solve did not converge in {self.newton_max_iterations} iterations")

    def _step(self) -> None:
        dt, beta, gamma = self.dt, self.beta, self.gamma
        x_pred = self.x + dt * self.v + dt * dt * (0.5 - beta) * self.a
        v_pred = self.v + dt * (1.0 - gamma) * self.a
        a_new = self._solve_acceleration(x_pred, v_pred)
        x_new = x_pred + beta * dt * dt * a_new
        self.v = v_pred + gamma * dt * a_new
        self.x, self.a = x_new, a_new
        self._update_rest_state(x_new)
        self.step_count += 1
        self.time = self.step_count * dt


__all__ += ["ImplicitReferenceSimulation", "spring_stiffness_matrix"]
