"""Topology against a brute-force construction, and the phantom's properties."""

import numpy as np
import pytest
import trimesh

import cortexwarp as cw
from cortexwarp.errors import MeshError
from cortexwarp.topology import build_topology


def brute_force(faces):
    """Edges and flaps by plain loops over the triangles."""
    directed = {}
    for t, f in enumerate(faces):
        for c in range(3):
            directed[(int(f[c]), int(f[(c + 1) % 3]))] = (t, int(f[(c + 2) % 3]))
    edges = {}
    for (i, j), (t, p) in directed.items():
        key = (min(i, j), max(i, j))
        other = directed.get((j, i))
        edges[key] = (t, p, other)
    return edges


@pytest.mark.parametrize("mesh", [trimesh.creation.icosphere(2), trimesh.creation.annulus(1.0, 2.0, height=1.0, sections=9)])
def test_edges_and_flaps_match_brute_force(mesh):
    faces = np.asarray(mesh.faces)
    topo = build_topology(faces, len(mesh.vertices))
    expected = brute_force(faces)
    assert topo.num_edges == len(expected)
    for e, (i, j) in enumerate(topo.edges):
        t0, t1 = topo.edge_triangles[e]
        p, q = topo.flaps[e]
        # (i, j) runs i -> j in t0 with p opposite; t1 runs j -> i with q opposite.
        assert expected[(min(i, j), max(i, j))] is not None
        f0 = list(faces[t0])
        assert (f0.index(i) + 1) % 3 == f0.index(j)
        if t1 >= 0:
            f1 = list(faces[t1])
            assert (f1.index(j) + 1) % 3 == f1.index(i)
            assert p == next(v for v in f0 if v not in (i, j))
            assert q == next(v for v in f1 if v not in (i, j))
        else:
            assert p == q == -1
            assert topo.boundary_vertex[i] and topo.boundary_vertex[j]


def test_incidence_lists_cover_every_edge_flap_and_corner_once():
    mesh = trimesh.creation.icosphere(2)
    faces = np.asarray(mesh.faces)
    topo = build_topology(faces, len(mesh.vertices))
    V = len(mesh.vertices)
    for i in range(V):
        edge_codes = topo.vertex_edges[topo.vertex_edge_start[i] : topo.vertex_edge_start[i + 1]]
        assert all(topo.edges[c >> 1, c & 1] == i for c in edge_codes)
        flap_codes = topo.vertex_flaps[topo.vertex_flap_start[i] : topo.vertex_flap_start[i + 1]]
        assert all(topo.flaps[c >> 1, c & 1] == i for c in flap_codes)
        tri_codes = topo.vertex_triangles[topo.vertex_triangle_start[i] : topo.vertex_triangle_start[i + 1]]
        assert all(faces[c // 3, c % 3] == i for c in tri_codes)
    assert sorted(topo.vertex_edges) == list(range(2 * topo.num_edges))
    assert sorted(topo.vertex_triangles) == list(range(3 * len(faces)))
    assert topo.euler_characteristic == 2 and topo.is_closed


def test_folded_flap_is_rejected():
    # Two triangles on the same three vertices with opposite winding: a flap with p == q.
    with pytest.raises(MeshError, match="p == q"):
        build_topology(np.array([[0, 1, 2], [1, 0, 2]]), 3)


@pytest.mark.parametrize("subdivisions", [1, 3, 5])
def test_phantom_is_closed_outward_and_sized_in_mm(subdivisions):
    mesh = cw.make_phantom(subdivisions=subdivisions)
    assert mesh.num_triangles == 20 * 4**subdivisions
    assert mesh.topology.is_closed and mesh.topology.euler_characteristic == 2
    v, f = mesh.vertices, mesh.faces
    signed_volume = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0
    assert signed_volume > 0
    extent = v.max(axis=0) - v.min(axis=0)
    assert np.all(extent > 2 * np.array([34.0, 27.0, 23.0]) * 0.85)
    assert np.all(extent < 2 * np.array([34.0, 27.0, 23.0]) * 1.15)


def test_phantom_is_deterministic_per_seed_and_smooth():
    a = cw.make_phantom(subdivisions=3, seed=7)
    b = cw.make_phantom(subdivisions=3, seed=7)
    c = cw.make_phantom(subdivisions=3, seed=8)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert not np.allclose(a.vertices, c.vertices)
    plain = cw.make_phantom(subdivisions=3, shape="ellipsoid", amplitude=0.0)
    r = np.linalg.norm(plain.vertices / np.array([34.0, 27.0, 23.0]), axis=1)
    assert np.allclose(r, 1.0)
