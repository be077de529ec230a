"""Tests of the constraint checkers in tests/constraint_checks.py (pure NumPy).

The triangle test is checked on hand-made configurations and against an
independent oracle: two triangles A and B intersect iff the origin lies in the
convex hull of the nine points a_i - b_j (their Minkowski difference); the
largest facet offset of that hull at the origin is > 0 outside (a lower bound
on the distance) and < 0 inside (minus the depth), so pairs whose offset is
far from 0 have a known answer.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

import constraint_checks as cc

A = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # in the plane z = 0, hypotenuse x + y = 1


def _variants(a, b):
    """The pair with the triangles swapped and their corners cyclically shifted and reversed."""
    orders = [[0, 1, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0], [0, 2, 1], [1, 0, 2]]
    for oa, ob in itertools.product(orders, orders):
        yield a[oa], b[ob]
        yield b[ob], a[oa]


def _assert_pair(b, expected, a=A):
    b = np.asarray(b, dtype=np.float64)
    for x, y in _variants(a, b):
        assert cc.triangle_pair_intersects(x, y) is expected


# --------------------------------------------------------------------------- hand-made pairs

INTERSECTING = {
    "crossing": [[-1, 0.25, -1], [2, 0.25, -1], [0.25, 0.25, 1]],
    "piercing edge": [[0.2, 0.2, -1], [0.2, 0.2, 1], [3, 3, 3]],
    "vertex on vertex": [[1, 0, 0], [2, 0, 1], [2, 1, 1]],
    "vertex on face": [[0.25, 0.25, 0], [0, 0, 1], [1, 1, 1]],
    "vertex on edge": [[0.5, 0, 0], [0.5, -1, 1], [0.5, 1, 1]],
    "along an edge, partly": [[0.25, 0, 0], [0.75, 0, 0], [0.5, -1, 1]],
    "along the whole edge": [[0, 0, 0], [1, 0, 0], [0.5, -0.5, -1]],
    "edge on edge, crossing at a point": [[0.5, -1, -1], [0.5, 1, 1], [3, 0, 5]],
    "edge lying in the plane across the face": [[0.25, -1, 0], [0.25, 1, 0], [0.25, 0, 1]],
    "edge lying in the plane, touching the vertex": [[1, 0, -1], [1, 0, 1], [3, 0, 0]],
    "crossing line meets the hypotenuse": [[0.5, 0.5, -1], [0.5, 0.5, 1], [3, 3, 0]],
    "coplanar overlapping": [[0.2, 0.2, 0], [2, 0.2, 0], [0.2, 2, 0]],
    "coplanar, inside": [[0.1, 0.1, 0], [0.3, 0.1, 0], [0.1, 0.3, 0]],
    "coplanar, containing": [[-1, -1, 0], [4, -1, 0], [-1, 4, 0]],
    "coplanar, star of David": [[0.5, -0.25, 0], [0.75, 0.75, 0], [-0.25, 0.5, 0]],
    "coplanar touching at a vertex": [[1, 0, 0], [2, 0, 0], [1, 1, 0]],
    "coplanar touching along the edge": [[1, 0, 0], [0, 1, 0], [1, 1, 0]],
    "coplanar touching along part of an edge": [[0.75, 0.25, 0], [0.25, 0.75, 0], [1, 1, 0]],
    "coplanar vertex on edge": [[0.5, 0.5, 0], [1, 1, 0], [0.5, 1, 0]],
}

DISJOINT = {
    "parallel planes": [[0, 0, 1], [1, 0, 1], [0, 1, 1]],
    "parallel planes 1e-9 apart": [[0, 0, 1e-9], [1, 0, 1e-9], [0, 1, 1e-9]],
    "vertex 1e-9 above the face": [[0.25, 0.25, 1e-9], [0, 0, 1], [1, 1, 1]],
    "vertex 1e-9 below the edge": [[0.5, 0, -1e-9], [0.5, -1, -1], [0.5, 1, -1]],
    "edge 1e-9 above, across the face": [[0.5, -1, 1e-9], [0.5, 1, 1e-9], [0.5, 0, 1]],
    "edge in the plane, 1e-9 beyond the vertex": [[1 + 1e-9, 0, -1], [1 + 1e-9, 0, 1], [3, 0, 0]],
    "crossing line 1e-9 beyond the hypotenuse": [[0.5 + 1e-9, 0.5, -1], [0.5 + 1e-9, 0.5, 1], [3, 3, 0]],
    "coplanar disjoint": [[1, 1, 0], [2, 1, 0], [1, 2, 0]],
    "coplanar 1e-9 beyond the hypotenuse": [[0.5 + 1e-9, 0.5, 0], [1.5, 0.5, 0], [0.5 + 1e-9, 1.5, 0]],
    "coplanar 1e-9 beyond the vertex": [[1 + 1e-9, 0, 0], [2, 0, 0], [1 + 1e-9, 1, 0]],
    "piercing the plane outside the triangle": [[0.75, 0.75, -1], [0.75, 0.75, 1], [2, 2, 0.5]],
    "crossing the line of an edge outside it": [[1.5, -1, -1], [1.5, 1, 1], [3, 0, 5]],
    "crossing the plane beside the triangle": [[-1, -0.5, -1], [2, -0.5, -1], [0.5, -0.5, 1]],
}


@pytest.mark.parametrize("name", sorted(INTERSECTING))
def test_hand_made_intersecting_pairs(name):
    _assert_pair(INTERSECTING[name], True)


@pytest.mark.parametrize("name", sorted(DISJOINT))
def test_hand_made_disjoint_pairs(name):
    _assert_pair(DISJOINT[name], False)


def test_hand_made_pairs_in_a_tilted_plane():
    # The plane z = x + y: dyadic coordinates keep every point exactly on it.
    def lift(uv):
        uv = np.asarray(uv, dtype=np.float64)
        return np.column_stack([uv, uv[:, 0] + uv[:, 1]])
    a = lift([[0, 0], [1, 0], [0, 1]])
    _assert_pair(lift([[0.5, 0.5], [1, 1], [0.5, 1]]), True, a)     # vertex on the hypotenuse
    _assert_pair(lift([[0.25, 0.25], [2, 0], [0, 2]]), True, a)     # overlapping
    _assert_pair(lift([[0.5, 0.75], [1, 1], [0.5, 1]]), False, a)   # just beyond the hypotenuse
    _assert_pair(lift([[1, 0], [1, 1], [0, 1]]) + [0, 0, 2.0 ** -30], False, a)  # lifted off the plane


def test_degenerate_triangles_are_rejected():
    with pytest.raises(ValueError, match="zero area"):
        cc.triangle_pair_intersects(A, [[0, 0, 0], [1, 1, 1], [2, 2, 2]])
    with pytest.raises(ValueError, match="zero area"):
        cc.intersecting_pairs([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], [[0, 1, 2], [0, 1, 3]])


# --------------------------------------------------------------------------- random pairs against the oracle


def _minkowski_offset(a, b, dims=3):
    """Largest facet offset, at the origin, of the hull of {a_i - b_j} (in the first dims coordinates)."""
    diff = (a[:, None, :dims] - b[None, :, :dims]).reshape(-1, dims)
    return float(np.max(ConvexHull(diff).equations[:, -1]))


def _cross2(u, v):
    return u[0] * v[1] - u[1] * v[0]


def _check_against_oracle(pairs, dims=3, margin=1e-6):
    counts = {True: 0, False: 0}
    for a, b in pairs:
        offset = _minkowski_offset(a, b, dims)
        if abs(offset) <= margin:
            continue
        expected = offset < 0
        assert cc.triangle_pair_intersects(a, b) is expected, (a, b, offset)
        counts[expected] += 1
    return counts


def test_random_pairs_agree_with_minkowski_oracle():
    rng = np.random.default_rng(1)
    pairs = [(rng.random((3, 3)), rng.random((3, 3))) for _ in range(400)]
    counts = _check_against_oracle(pairs)
    assert counts[True] >= 60 and counts[False] >= 60, counts


def test_random_coplanar_pairs_agree_with_minkowski_oracle():
    rng = np.random.default_rng(2)
    basis = [np.array([[1.0, 0, 0], [0, 1.0, 0]]),          # z = 0
             np.array([[0, 1.0, 0], [0, 0, 1.0]]),          # x = 0
             np.array([[1.0, 0, 1.0], [0, 1.0, 1.0]])]      # z = x + y
    pairs, planar = [], []
    for k in range(300):
        uv = rng.integers(-64, 65, size=(6, 2)) / 32.0           # dyadic: exactly on the plane
        if _cross2(uv[1] - uv[0], uv[2] - uv[0]) == 0 or _cross2(uv[4] - uv[3], uv[5] - uv[3]) == 0:
            continue
        xyz = uv @ basis[k % 3] + rng.integers(-4, 5, size=3)
        pairs.append((xyz[:3], xyz[3:]))
        planar.append((uv[:3], uv[3:]))
    counts = {True: 0, False: 0}
    for (a, b), (pa, pb) in zip(pairs, planar):
        offset = _minkowski_offset(pa, pb, dims=2)
        if abs(offset) <= 1e-6:
            continue
        assert cc.triangle_pair_intersects(a, b) is (offset < 0), (a, b, offset)
        counts[offset < 0] += 1
    assert counts[True] >= 40 and counts[False] >= 40, counts


def test_random_pairs_with_an_edge_in_the_other_plane_agree_with_oracle():
    # A lies in the plane z = 0 and B has an edge in it, its third corner off it: A and B meet
    # iff A and that edge meet, a 2-D question for the oracle (hull of {a_i - e_j} in the plane).
    rng = np.random.default_rng(3)
    counts = {True: 0, False: 0}
    for _ in range(300):
        a = np.column_stack([rng.integers(-16, 17, size=(3, 2)) / 16.0, np.zeros(3)])
        b = np.column_stack([rng.integers(-16, 17, size=(3, 2)) / 16.0, [0.0, 0.0, rng.uniform(-1, 1)]])
        b[2, :2] = rng.uniform(-1, 1, size=2)
        if _cross2(a[1] - a[0], a[2] - a[0]) == 0 or np.all(b[0] == b[1]):
            continue
        offset = _minkowski_offset(a[:, :2], b[:2, :2], dims=2)
        if abs(offset) <= 1e-6:
            continue
        assert cc.triangle_pair_intersects(a, b) is (offset < 0), (a, b, offset)
        counts[offset < 0] += 1
    assert counts[True] >= 40 and counts[False] >= 40, counts


def test_random_pairs_are_symmetric_and_order_free():
    rng = np.random.default_rng(4)
    for _ in range(40):
        a, b = rng.random((3, 3)), rng.random((3, 3))
        answers = {cc.triangle_pair_intersects(x, y) for x, y in _variants(a, b)}
        assert len(answers) == 1


# --------------------------------------------------------------------------- meshes


def _sphere(subdivisions=2, center=(0.0, 0.0, 0.0), radius=1.0):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return s.vertices + np.asarray(center), np.asarray(s.faces)


def _both_phases(vertices, faces):
    everything = cc.intersecting_pairs(vertices, faces, max_pairs=10**9)
    grid = cc.intersecting_pairs(vertices, faces, max_pairs=0)
    np.testing.assert_array_equal(grid, everything)
    return everything


def test_icosphere_has_no_pairs():
    vertices, faces = _sphere(2)
    assert _both_phases(vertices, faces).shape == (0, 2)
    vertices, faces = _sphere(3)
    assert cc.intersecting_pairs(vertices, faces).shape == (0, 2)


def test_vertex_pushed_through_the_sphere():
    vertices, faces = _sphere(2)
    vertices[0] *= -1.3
    pairs = _both_phases(vertices, faces)
    assert len(pairs) > 0
    assert pairs.dtype == np.int64 and np.all(pairs[:, 0] < pairs[:, 1])
    # Every pair holds a triangle of the pushed vertex, the other shares no vertex with it.
    assert np.all(np.any(faces[pairs[:, 0]] == 0, axis=1) | np.any(faces[pairs[:, 1]] == 0, axis=1))
    assert not np.any(faces[pairs[:, 0], :, None] == faces[pairs[:, 1], None, :])
    for t, u in pairs:
        assert cc.triangle_pair_intersects(vertices[faces[t]], vertices[faces[u]])


def test_two_spheres_in_one_mesh():
    v1, f1 = _sphere(2)
    for shift, overlapping in [(1.0, True), (2.5, False)]:
        v2, f2 = _sphere(2, center=(shift, 0.1, 0.0))
        vertices, faces = np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])
        pairs = _both_phases(vertices, faces)
        assert (len(pairs) > 0) is overlapping
        assert np.all(pairs[:, 0] < len(f1)) and np.all(pairs[:, 1] >= len(f1))


def _soup(corners):
    return corners.reshape(-1, 3), np.arange(corners.size // 3).reshape(-1, 3)


def test_grid_matches_all_pairs_on_a_random_soup():
    rng = np.random.default_rng(5)
    corners = rng.random((300, 1, 3)) * 4 + rng.normal(scale=0.25, size=(300, 3, 3))
    pairs = _both_phases(*_soup(corners))
    assert len(pairs) > 20


def test_grid_matches_all_pairs_on_integer_soup_with_touching_boxes():
    rng = np.random.default_rng(6)
    corners = rng.integers(0, 4, size=(600, 3, 3)).astype(np.float64)
    keep = np.any(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]) != 0, axis=1)
    corners = corners[keep][:300]
    pairs = _both_phases(*_soup(corners))
    assert len(pairs) > 1000


def test_grid_matches_all_pairs_with_a_few_large_triangles():
    rng = np.random.default_rng(7)
    small = rng.random((200, 1, 3)) * 10 + rng.normal(scale=0.05, size=(200, 3, 3))
    large = rng.random((4, 3, 3)) * 10
    pairs = _both_phases(*_soup(np.concatenate([small, large])))
    assert np.any(pairs[:, 1] >= 200)


@pytest.mark.parametrize("cell", [1.0, 0.5, 2.0, 3.0, 0.7])
def test_grid_candidates_hold_every_pair_of_touching_boxes(cell):
    # Integer boxes (some flat) on cell boundaries: touching in an axis must still make a candidate.
    rng = np.random.default_rng(11)
    lower = rng.integers(0, 8, size=(150, 3)).astype(np.float64)
    upper = lower + rng.integers(0, 3, size=(150, 3))
    t, u = np.triu_indices(len(lower), k=1)
    touching = np.all((upper[t] >= lower[u]) & (upper[u] >= lower[t]), axis=1)
    expected = {(int(i), int(j)) for i, j in zip(t[touching], u[touching])}
    candidates = {tuple(int(x) for x in p) for p in cc._grid_pairs(lower, upper, cell)}
    assert expected <= candidates
    assert sum(np.all(upper[t] == lower[u], axis=1) & touching) > 0  # corner-to-corner contacts occur


def test_pairs_of_the_split_squares_grid():
    # Triangles of a planar grid of split squares: exactly the pairs whose closed triangles share a point.
    squares = []
    for i, j in itertools.product(range(3), range(3)):
        squares.append([[i, j, 0], [i + 1, j, 0], [i + 1, j + 1, 0]])
        squares.append([[i, j, 0], [i + 1, j + 1, 0], [i, j + 1, 0]])
    corners = np.array(squares, dtype=np.float64)
    expected = []
    for t, u in itertools.combinations(range(len(corners)), 2):
        # A proper triangulation: two closed triangles meet iff they share a corner point.
        shared = {tuple(p) for p in corners[t]} & {tuple(p) for p in corners[u]}
        if shared:
            expected.append((t, u))
    pairs = _both_phases(*_soup(corners))
    assert [tuple(p) for p in pairs] == expected


# --------------------------------------------------------------------------- skull and tissue


def _rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_mask_violations_with_anisotropic_voxels_and_rotated_affine():
    rng = np.random.default_rng(8)
    shape = (5, 6, 7)
    forbidden = rng.random(shape) < 0.4
    spacing = np.array([0.7, 1.3, 2.9])
    affine = np.eye(4)
    affine[:3, :3] = _rotation(rng) @ np.diag(spacing)
    affine[:3, 3] = [10.0, -4.0, 2.5]

    def world(index):
        return np.asarray(index, dtype=np.float64) @ affine[:3, :3].T + affine[:3, 3]

    def expected(voxels):
        voxels = np.asarray(voxels)
        inside = np.all((voxels >= 0) & (voxels < shape), axis=1)
        out = np.ones(len(voxels), dtype=bool)
        out[inside] = forbidden[tuple(voxels[inside].T)]
        return out

    centres = np.array(list(itertools.product(*(range(n) for n in shape))))
    np.testing.assert_array_equal(cc.mask_violations(world(centres), forbidden, affine), expected(centres))
    assert 0 < expected(centres).sum() < len(centres)
    for axis in range(3):
        for offset, step in [(0.49, 0), (-0.49, 0), (0.51, 1), (-0.51, -1)]:
            shift = np.zeros(3)
            shift[axis] = offset
            moved = centres.copy()
            moved[:, axis] += step
            got = cc.mask_violations(world(centres + shift), forbidden, affine)
            np.testing.assert_array_equal(got, expected(moved), err_msg=f"axis {axis}, offset {offset}")
    # Off-grid points: each against its nearest voxel centre in index space.
    index = rng.uniform(-1.5, np.array(shape) + 0.5, size=(2000, 3))
    np.testing.assert_array_equal(cc.mask_violations(world(index), forbidden, affine),
                                  expected(np.floor(index + 0.5).astype(int)))
    # Outside the image, whatever the mask says.
    free = np.zeros(shape, dtype=np.uint8)
    outside = world([[-0.51, 2, 2], [4.51, 2, 2], [2, -0.6, 2], [2, 6.5, 2], [2, 2, -3], [2, 2, 7], [50, 50, 50]])
    assert cc.mask_violations(outside, free, affine).all()
    inside = world([[-0.49, 2, 2], [4.49, 2, 2], [2, 5.49, 6.49], [0, 0, 0]])
    assert not cc.mask_violations(inside, free, affine).any()
    assert cc.mask_violations([[np.nan, 0, 0], [np.inf, 0, 0]], free, affine).all()


def test_mask_violations_rounds_halves_up_and_reads_label_values():
    forbidden = np.zeros((4, 4, 4), dtype=np.int16)
    forbidden[2, 1, 3] = 7
    affine = np.diag([0.5, 1.0, 2.0, 1.0])
    affine[:3, 3] = [1.0, 2.0, 3.0]
    points = np.array([[1.0 + 0.5 * 1.5, 3.0, 9.0],     # index (1.5, 1, 3) -> voxel (2, 1, 3)
                       [1.0 + 0.5 * 2.5, 3.0, 9.0],     # index (2.5, 1, 3) -> voxel (3, 1, 3)
                       [1.0 + 0.5 * 3.5, 3.0, 9.0],     # index (3.5, 1, 3) -> voxel (4, ...): outside
                       [1.0 + 0.5 * -0.5, 3.0, 9.0]])   # index (-0.5, 1, 3) -> voxel (0, 1, 3)
    np.testing.assert_array_equal(cc.mask_violations(points, forbidden, affine), [True, False, True, False])
    with pytest.raises(ValueError, match="3-D"):
        cc.mask_violations(points, forbidden[0], affine)
    with pytest.raises(ValueError, match="last row"):
        cc.mask_violations(points, forbidden, affine[:3])


def test_ellipsoid_helpers():
    center, radii = np.array([1.0, -2.0, 0.5]), np.array([3.0, 2.0, 0.5])
    axes = np.eye(3) * radii
    points = np.vstack([center, center + 0.99 * axes, center - 1.01 * axes, center + axes,
                        center + radii / np.sqrt(3) * 0.999, center + radii / np.sqrt(3) * 1.001])
    inside = cc.ellipsoid_inside(points, center, radii)
    outside = cc.ellipsoid_outside(points, center, radii)
    np.testing.assert_array_equal(inside, [True] * 4 + [False] * 6 + [True, False])
    np.testing.assert_array_equal(outside, [False] * 4 + [True] * 3 + [False] * 3 + [False, True])
    with pytest.raises(ValueError, match="radii"):
        cc.ellipsoid_inside(points, center, [1.0, 0.0, 1.0])


@pytest.mark.parametrize("flip", [False, True])
def test_outside_closed_surface_against_the_analytic_sphere(flip):
    center, radius = np.array([0.3, -0.2, 0.1]), 2.0
    vertices, faces = _sphere(3, center, radius)
    if flip:
        faces = faces[:, ::-1]
    corners = vertices[faces] - center
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    inradius = np.min(np.abs(np.einsum("ij,ij->i", normals, corners[:, 0])))  # convex: holds this ball
    assert 0.99 * radius < inradius < radius
    rng = np.random.default_rng(9)
    points = center + rng.uniform(-1.6 * radius, 1.6 * radius, size=(1500, 3))
    r = np.linalg.norm(points - center, axis=1)
    clear = (r < inradius - 1e-3) | (r > radius + 1e-3)
    got = cc.outside_closed_surface(points[clear], vertices, faces)
    np.testing.assert_array_equal(got, r[clear] > radius)
    assert 200 < np.sum(~got) < len(got) - 200


def test_outside_closed_surface_of_a_box_and_a_torus():
    rng = np.random.default_rng(10)
    box = trimesh.creation.box(extents=[1.0, 2.0, 0.5])
    points = rng.uniform(-1.5, 1.5, size=(1000, 3))
    gap = np.max(np.abs(points) / [0.5, 1.0, 0.25], axis=1)
    clear = np.abs(gap - 1) > 1e-3
    np.testing.assert_array_equal(cc.outside_closed_surface(points[clear], box.vertices, box.faces), gap[clear] > 1)
    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=64, minor_sections=32)
    points = rng.uniform(-1.5, 1.5, size=(800, 3)) * [1, 1, 0.4]
    tube = np.hypot(np.hypot(points[:, 0], points[:, 1]) - 1.0, points[:, 2])
    clear = np.abs(tube - 0.4) > 0.01  # the polygonal tube lies within 0.003 of the analytic one
    got = cc.outside_closed_surface(points[clear], torus.vertices, torus.faces)
    np.testing.assert_array_equal(got, tube[clear] > 0.4)
    assert np.sum(~got) > 100 and np.sum(got[np.hypot(points[clear, 0], points[clear, 1]) < 0.5]) > 20


def _distance_by_optimisation(a, b) -> float:
    """The distance between triangles a and b as the least |sum l_i a_i - sum m_j b_j| over the
    barycentric weights (a convex problem, solved by SciPy's SLSQP)."""
    from scipy.optimize import minimize

    constraints = [{"type": "eq", "fun": lambda z: z[:3].sum() - 1}, {"type": "eq", "fun": lambda z: z[3:].sum() - 1}]
    result = minimize(
        lambda z: np.sum((z[:3] @ a - z[3:] @ b) ** 2), np.full(6, 1 / 3), bounds=[(0, 1)] * 6,
        constraints=constraints, method="SLSQP", options={"ftol": 1e-15, "maxiter": 500},
    )
    return float(np.sqrt(max(result.fun, 0.0)))


def test_triangle_distances_against_an_optimiser_and_hand_made_pairs():
    rng = np.random.default_rng(14)
    a = rng.random((60, 3, 3))
    b = rng.random((60, 3, 3)) + rng.random((60, 1, 3)) * 1.5
    expected = np.array([_distance_by_optimisation(p, q) for p, q in zip(a, b)])
    got = cc.triangle_distances(a, b)
    assert (got > 0).sum() > 40 and (got == 0).sum() > 0
    np.testing.assert_allclose(got, expected, atol=1e-6)
    np.testing.assert_array_equal(got == 0, [cc.triangle_pair_intersects(p, q) for p, q in zip(a, b)])
    flat = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    hovering = np.array([[1.0, 1.0, 0.3], [2.0, 1.0, 1.0], [1.0, 2.0, 1.0]])  # a corner 0.3 above the face
    parallel = flat + [0.5, 0.5, 2.0]  # the plane 2 above
    skew = np.array([[6.0, -1.0, 1.5], [6.0, 1.0, 1.5], [9.0, 0.0, 5.0]])  # an edge 1.5 over a corner's reach
    crossing = np.array([[1.0, -1.0, 0.5], [1.0, 3.0, 0.5], [1.0, 1.0, 3.0]])  # its lowest edge 0.5 over the face
    got = cc.triangle_distances(np.stack([flat] * 4), np.stack([hovering, parallel, skew, crossing]))
    np.testing.assert_allclose(got, [0.3, 2.0, np.hypot(2.0, 1.5), 0.5], rtol=1e-12)


def test_pairs_closer_than_finds_the_same_pairs_as_all_pairs():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    rng = np.random.default_rng(15)
    vertices = sphere.vertices + rng.normal(scale=0.02, size=sphere.vertices.shape)
    faces = np.asarray(sphere.faces)
    pairs, gaps = cc.pairs_closer_than(vertices, faces, 0.3)
    t, u = np.triu_indices(len(faces), k=1)
    apart = ~np.any(faces[t, :, None] == faces[u, None, :], axis=(1, 2))
    t, u = t[apart], u[apart]
    every = cc.triangle_distances(vertices[faces[t]], vertices[faces[u]])
    near = every < 0.3
    assert 20 < near.sum() < len(every) // 10
    np.testing.assert_array_equal(pairs, np.stack([t[near], u[near]], axis=1))
    np.testing.assert_allclose(gaps, every[near])
