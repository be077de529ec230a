"""The mesh topology of the model (edges, flaps, incidence lists), built once in NumPy.

Everything here is host data; :class:`cortexwarp.model.Model` copies it to the
device. Orderings are deterministic (sorted by vertex index), so a run is
repeatable bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MeshError

__all__ = ["Topology", "build_topology"]


@dataclass(frozen=True)
class Topology:
    """Edges, flaps and per-vertex incidence lists of a triangle mesh.

    ``E`` is the number of undirected edges, ``V`` of vertices, ``T`` of triangles.
    Missing entries (the second triangle and the flap of a boundary edge) are -1.
    """

    num_vertices: int
    faces: np.ndarray
    """(T, 3) int32 vertex indices, counter-clockwise seen from outside."""
    edges: np.ndarray
    """(E, 2) int32 (i, j): the edge as it runs in its first triangle ``edge_triangles[e, 0]``."""
    edge_triangles: np.ndarray
    """(E, 2) int32: the triangle holding i -> j, then the one holding j -> i (-1 on a boundary)."""
    flaps: np.ndarray
    """(E, 2) int32 (p, q): the vertices opposite the edge in its two triangles (-1 on a boundary)."""
    vertex_edge_start: np.ndarray
    """(V + 1,) int32 CSR offsets into :attr:`vertex_edges`."""
    vertex_edges: np.ndarray
    """(2E,) int32 ``2 e + side``: vertex is ``edges[e, side]``."""
    vertex_flap_start: np.ndarray
    """(V + 1,) int32 CSR offsets into :attr:`vertex_flaps`."""
    vertex_flaps: np.ndarray
    """(2 E_interior,) int32 ``2 e + side``: vertex is ``flaps[e, side]``."""
    vertex_triangle_start: np.ndarray
    """(V + 1,) int32 CSR offsets into :attr:`vertex_triangles`."""
    vertex_triangles: np.ndarray
    """(3T,) int32 ``3 t + corner``: vertex is ``faces[t, corner]``."""
    boundary_vertex: np.ndarray
    """(V,) bool: the vertex lies on a boundary edge."""

    @property
    def num_edges(self) -> int:
        return len(self.edges)

    @property
    def num_triangles(self) -> int:
        return len(self.faces)

    @property
    def is_closed(self) -> bool:
        return bool(np.all(self.edge_triangles[:, 1] >= 0))

    @property
    def euler_characteristic(self) -> int:
        return self.num_vertices - self.num_edges + self.num_triangles


def _csr(owner: np.ndarray, code: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort((code, owner))
    start = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(owner, minlength=n), out=start[1:])
    return start.astype(np.int32), code[order].astype(np.int32)


def _check_fans(faces: np.ndarray, edges: np.ndarray, edge_triangles: np.ndarray, num_vertices: int) -> None:
    """Raise MeshError where a vertex's triangles form more than one fan (a pinched,
    non-manifold vertex: two sheets touching at one point). ``edges`` and ``edge_triangles``
    are the interior edges and their two triangles."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    T = len(faces)
    if T == 0:
        return
    # Nodes are corners 3 t + c; across an interior edge, each end point's corners in its two
    # triangles are one fan.
    joins = []
    for side in range(2):
        x = edges[:, side]
        ends = [3 * edge_triangles[:, k] + np.argmax(faces[edge_triangles[:, k]] == x[:, None], axis=1) for k in range(2)]
        joins.append(np.stack(ends, axis=1))
    joins = np.concatenate(joins) if joins else np.zeros((0, 2), dtype=np.int64)
    graph = coo_matrix((np.ones(len(joins)), (joins[:, 0], joins[:, 1])), shape=(3 * T, 3 * T))
    _, fan = connected_components(graph, directed=False)
    pairs = np.unique(faces.reshape(-1).astype(np.int64) * (3 * T) + fan)  # (vertex, fan), each once
    fans = np.bincount(pairs // (3 * T), minlength=num_vertices)
    pinched = np.flatnonzero(fans > 1)
    if len(pinched):
        v = int(pinched[0])
        raise MeshError(
            f"non-manifold vertex {v}: its triangles form {int(fans[v])} separate fans (two sheets touching at one "
            f"point); {len(pinched)} such vertex(es); separate the sheets or remove the pinch"
        )


def build_topology(faces: np.ndarray, num_vertices: int) -> Topology:
    """Build the topology of a consistently oriented manifold triangle mesh.

    Raises :class:`MeshError` (message without a file name) for an edge in more
    than two triangles, two triangles that run an edge the same way
    (inconsistent orientation), a flap with p == q and a pinched vertex (its
    triangles form two or more fans).
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    T = len(faces)
    # Half-edges a -> b of triangle t, opposite corner vertex o.
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    o = faces[:, [2, 0, 1]].reshape(-1)
    tri = np.repeat(np.arange(T), 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    order = np.lexsort((tri, hi, lo))
    lo, hi, a, b, o, tri = lo[order], hi[order], a[order], b[order], o[order], tri[order]
    new = np.ones(len(lo), dtype=bool)
    new[1:] = (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])
    first = np.flatnonzero(new)
    count = np.diff(np.append(first, len(lo)))

    if np.any(count > 2):
        e = first[np.argmax(count > 2)]
        n = int(count.max())
        raise MeshError(
            f"non-manifold edge ({lo[e]}, {hi[e]}) is shared by {n} triangles "
            f"(at most 2 allowed); {int(np.sum(count > 2))} such edge(s)"
        )
    interior = count == 2
    second = first + 1
    same_way = interior & (a[np.minimum(second, len(a) - 1)] == a[first])
    if np.any(same_way):
        e = first[np.argmax(same_way)]
        raise MeshError(
            f"inconsistent orientation: triangles {tri[e]} and {tri[e + 1]} both run edge "
            f"{a[e]} -> {b[e]}; {int(same_way.sum())} such edge(s) (orient all faces the same way)"
        )

    E = len(first)
    edges = np.stack([a[first], b[first]], axis=1)
    edge_triangles = np.full((E, 2), -1, dtype=np.int64)
    flaps = np.full((E, 2), -1, dtype=np.int64)
    edge_triangles[:, 0] = tri[first]
    flaps[:, 0] = o[first]
    idx = np.flatnonzero(interior)
    edge_triangles[idx, 1] = tri[first[idx] + 1]
    flaps[idx, 1] = o[first[idx] + 1]
    flaps[~interior, 0] = -1
    folded = interior & (flaps[:, 0] == flaps[:, 1])
    if np.any(folded):
        e = int(np.argmax(folded))
        raise MeshError(
            f"flap with p == q: triangles {edge_triangles[e, 0]} and {edge_triangles[e, 1]} "
            f"are folded onto each other across edge ({edges[e, 0]}, {edges[e, 1]})"
        )

    _check_fans(faces, edges[idx], edge_triangles[idx], num_vertices)

    eid = np.arange(E)
    vertex_edge_start, vertex_edges = _csr(
        edges.reshape(-1), (2 * eid[:, None] + np.arange(2)).reshape(-1), num_vertices
    )
    flap_owner = flaps[idx].reshape(-1)
    flap_code = (2 * idx[:, None] + np.arange(2)).reshape(-1)
    vertex_flap_start, vertex_flaps = _csr(flap_owner, flap_code, num_vertices)
    vertex_triangle_start, vertex_triangles = _csr(faces.reshape(-1), np.arange(3 * T), num_vertices)

    boundary_vertex = np.zeros(num_vertices, dtype=bool)
    boundary_vertex[edges[~interior].reshape(-1)] = True

    i32 = lambda x: np.ascontiguousarray(x, dtype=np.int32)  # noqa: E731
    return Topology(
        num_vertices=int(num_vertices),
        faces=i32(faces),
        edges=i32(edges),
        edge_triangles=i32(edge_triangles),
        flaps=i32(flaps),
        vertex_edge_start=vertex_edge_start,
        vertex_edges=vertex_edges,
        vertex_flap_start=vertex_flap_start,
        vertex_flaps=vertex_flaps,
        vertex_triangle_start=vertex_triangle_start,
        vertex_triangles=vertex_triangles,
        boundary_vertex=boundary_vertex,
    )
