"""Independent float64 NumPy checkers for the constraint rules (the contract in docs/model.md, "Constraints").

The tests run these checkers on every frame of constrained runs. They share no
code with the simulator and use NumPy only.

Skull and tissue rules
----------------------
``mask_violations`` maps each point to voxel index space with the inverse of
the image's 4x4 affine (voxel index -> world) and rounds each index
component with ``floor(i + 0.5)`` (halves round up, so a point exactly
half-way between two voxel centres belongs to the voxel of larger index). A
point violates the rule when that voxel is non-zero or lies outside the image.
Non-finite points always violate it.

``outside_closed_surface`` uses the generalized winding number: the sum over
the triangles of the signed solid angle they subtend at the point (van
Oosterom and Strackee's formula), divided by 4 pi. It is +-1 inside a closed,
consistently oriented surface (the sign follows the orientation) and 0
outside; a point is outside when ``|winding| < 0.5``. Points on the surface
itself are undefined.

Self-intersection rule
----------------------
Two closed triangles A and B (non-zero area) are tested with orientation
predicates, each a 3x3 determinant evaluated in float64:
``orient3d(a, b, c, d) = det[b - a, c - a, d - a]`` (its sign says on which
side of the plane abc the point d lies, 0 on the plane).

1. Let the signs of B's vertices against A's plane, and of A's vertices
   against B's plane, be computed once. If all three vertices of one
   triangle lie strictly on one side of the other's plane, the pair is
   disjoint.
2. If all three vertices of one triangle lie on the other's plane (the pair is
   coplanar), both are projected onto the coordinate plane that drops the
   largest component of that plane's normal (an injective affine map on the
   plane, so it keeps incidence) and tested in 2-D: they meet iff some edge of
   one meets some edge of the other (closed segments), or a vertex of one lies
   in the other (closed triangles).
3. Otherwise the planes differ, and the two triangles meet iff some edge of
   one meets the other closed triangle: the intersection of A with the common
   line of the two planes is a segment whose ends lie on A's edges, likewise
   for B, and when the two segments overlap an end of the overlap is an end
   of one of them. An edge pq meets triangle abc iff p and q are not strictly
   on one side of abc's plane and either
   - both lie on the plane: the 2-D segment-triangle test of step 2, or
   - the line pq crosses the plane inside or on the boundary of abc: the
     three signs of ``orient3d(p, q, a, b)``, ``orient3d(p, q, b, c)`` and
     ``orient3d(p, q, c, a)`` are all >= 0 or all <= 0.

Touching (a shared point on boundaries) counts as intersecting. Answers are
exact whenever no determinant is within float64 rounding of zero in a way
that changes its sign; configurations that are exact in float64 (integer
coordinates, axis-aligned planes) are decided exactly. Zero-area triangles
are rejected with ValueError.

``intersecting_pairs`` tests every pair of triangles that share no vertex, on
small meshes all pairs, otherwise the candidates of a uniform grid on the
triangles' bounding boxes (any two boxes that overlap or touch in every axis
share at least one grid cell, so no pair is missed).

Clearance
---------
``triangle_distances`` is the distance between two closed triangles: 0 if
they intersect (the test above), else the least of the six distances from a
corner of one to the other triangle (the foot of the perpendicular on the
plane if it lies inside, else the nearest point of an edge) and the nine
distances between an edge of one and an edge of the other (closest points of
two segments, clamped to their ends), the closest points of two disjoint
triangles being a corner and a face point or two edge points.
``pairs_closer_than`` lists the pairs that share no vertex and lie closer
than a distance, with the grid on the boxes grown by that distance.

Units: lengths in the mesh's (or the image affine's world) units.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ellipsoid_inside",
    "ellipsoid_outside",
    "intersecting_pairs",
    "pairs_closer_than",
    "triangle_distances",
    "mask_violations",
    "outside_closed_surface",
    "triangle_pair_intersects",
]

DEFAULT_MAX_PAIRS = 50_000
"""Meshes with at most this many triangle pairs are tested all-against-all."""

_CHUNK_PAIRS = 100_000
_CHUNK_POINT_TRIANGLES = 100_000


# --------------------------------------------------------------------------- skull and tissue


def mask_violations(points, forbidden, affine) -> np.ndarray:
    """(N,) bool: the voxel nearest to each point is forbidden, or lies outside the image.

    points: (N, 3) world positions. forbidden: (I, J, K) voxel image, non-zero
    voxels forbidden. affine: (4, 4) voxel index -> world, ``x = A i + t``
    with A = affine[:3, :3], t = affine[:3, 3]. The nearest voxel has index
    ``floor(A^-1 (x - t) + 0.5)`` per component (halves round up).
    Non-finite points are violations.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    forbidden = np.asarray(forbidden)
    affine = np.asarray(affine, dtype=np.float64)
    if forbidden.ndim != 3:
        raise ValueError(f"forbidden must be a 3-D voxel image, got shape {forbidden.shape}")
    if affine.shape != (4, 4) or not np.array_equal(affine[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError("affine must be a 4x4 matrix with last row [0, 0, 0, 1]")
    index = np.linalg.solve(affine[:3, :3], (points - affine[:3, 3]).T).T
    finite = np.all(np.isfinite(index), axis=1)
    voxel = np.floor(np.where(finite[:, None], index, 0.0) + 0.5)
    shape = np.array(forbidden.shape)
    inside = finite & np.all((voxel >= 0) & (voxel < shape), axis=1)
    result = np.ones(len(points), dtype=bool)
    i, j, k = voxel[inside].astype(np.int64).T
    result[inside] = forbidden[i, j, k] != 0
    return result


def _ellipsoid_value(points, center, radii) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    center = np.asarray(center, dtype=np.float64).reshape(3)
    radii = np.asarray(radii, dtype=np.float64).reshape(3)
    if not np.all(radii > 0):
        raise ValueError(f"ellipsoid radii must be > 0, got {radii.tolist()}")
    return np.sum(((points - center) / radii) ** 2, axis=1)


def ellipsoid_outside(points, center, radii) -> np.ndarray:
    """(N,) bool: ``sum(((x - c) / r)^2) > 1``; points (N, 3), center (3,), radii (3,) > 0, lengths."""
    return _ellipsoid_value(points, center, radii) > 1.0


def ellipsoid_inside(points, center, radii) -> np.ndarray:
    """(N,) bool: ``sum(((x - c) / r)^2) < 1``; points (N, 3), center (3,), radii (3,) > 0, lengths."""
    return _ellipsoid_value(points, center, radii) < 1.0


def outside_closed_surface(points, vertices, faces) -> np.ndarray:
    """(N,) bool, True outside a closed, consistently oriented surface.

    points: (N, 3); vertices: (V, 3); faces: (T, 3) vertex indices. The
    generalized winding number (sum of the signed solid angles of the
    triangles seen from the point, / 4 pi) is compared as ``|w| < 0.5``, so
    either orientation works. Points on the surface are undefined.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    vertices = np.asarray(vertices, dtype=np.float64)
    i, j, k = np.asarray(faces, dtype=np.int64).reshape(-1, 3).T
    chunk = max(1, _CHUNK_POINT_TRIANGLES // max(1, len(i)))
    winding = np.empty(len(points))
    for start in range(0, len(points), chunk):
        r = vertices[None, :, :] - points[start:start + chunk, None, :]  # (n, V, 3) corners seen from the points
        length = np.sqrt(np.einsum("nvc,nvc->nv", r, r))
        x, y, z = r[..., 0], r[..., 1], r[..., 2]
        x1, y1, z1, l1 = x[:, i], y[:, i], z[:, i], length[:, i]
        x2, y2, z2, l2 = x[:, j], y[:, j], z[:, j], length[:, j]
        x3, y3, z3, l3 = x[:, k], y[:, k], z[:, k], length[:, k]
        triple = x1 * (y2 * z3 - z2 * y3) - y1 * (x2 * z3 - z2 * x3) + z1 * (x2 * y3 - y2 * x3)
        denominator = (l1 * l2 * l3 + (x1 * x2 + y1 * y2 + z1 * z2) * l3
                       + (x1 * x3 + y1 * y3 + z1 * z3) * l2 + (x2 * x3 + y2 * y3 + z2 * z3) * l1)
        # Solid angle of each triangle: 2 atan2(triple, denominator); winding = sum / (4 pi).
        winding[start:start + chunk] = np.sum(np.arctan2(triple, denominator), axis=1) / (2.0 * np.pi)
    return np.abs(winding) < 0.5


# --------------------------------------------------------------------------- predicates


def _orient3d(a, b, c, d) -> np.ndarray:
    """det[b - a, c - a, d - a] over the leading axes; arrays (..., 3)."""
    u, v, w = b - a, c - a, d - a
    return (u[..., 0] * (v[..., 1] * w[..., 2] - v[..., 2] * w[..., 1])
            - u[..., 1] * (v[..., 0] * w[..., 2] - v[..., 2] * w[..., 0])
            + u[..., 2] * (v[..., 0] * w[..., 1] - v[..., 1] * w[..., 0]))


def _orient2d(a, b, c) -> np.ndarray:
    """(b - a) x (c - a) over the leading axes; arrays (..., 2)."""
    return ((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1])
            - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]))


def _same_sign_or_zero(s1, s2, s3) -> np.ndarray:
    return ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))


def _project(points, normal) -> np.ndarray:
    """Drop, per row, the coordinate of the normal's largest component: points (P, k, 3) -> (P, k, 2)."""
    drop = np.argmax(np.abs(normal), axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[drop]  # (P, 2)
    return np.take_along_axis(points, keep[:, None, :], axis=2)


def _segments_meet_2d(p1, p2, q1, q2) -> np.ndarray:
    """Closed 2-D segments p1p2 and q1q2 (non-degenerate) share a point; arrays (P, 2)."""
    o1 = np.sign(_orient2d(p1, p2, q1))
    o2 = np.sign(_orient2d(p1, p2, q2))
    o3 = np.sign(_orient2d(q1, q2, p1))
    o4 = np.sign(_orient2d(q1, q2, p2))
    collinear = ((o1 == 0) & (o2 == 0)) | ((o3 == 0) & (o4 == 0))
    # Collinear segments meet iff their bounding boxes meet.
    boxes = np.all((np.maximum(p1, p2) >= np.minimum(q1, q2)) & (np.maximum(q1, q2) >= np.minimum(p1, p2)), axis=1)
    crossing = (o1 * o2 <= 0) & (o3 * o4 <= 0)
    return np.where(collinear, boxes, crossing)


def _point_in_triangle_2d(p, tri) -> np.ndarray:
    """Point p (P, 2) lies in the closed 2-D triangle tri (P, 3, 2)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    return _same_sign_or_zero(_orient2d(a, b, p), _orient2d(b, c, p), _orient2d(c, a, p))


def _segment_triangle_2d(p, q, tri) -> np.ndarray:
    """Closed 2-D segment pq (P, 2) meets the closed triangle tri (P, 3, 2)."""
    meet = _point_in_triangle_2d(p, tri)
    for i in range(3):
        meet |= _segments_meet_2d(p, q, tri[:, i], tri[:, (i + 1) % 3])
    return meet


def _triangles_2d(a, b) -> np.ndarray:
    """Closed 2-D triangles a, b (P, 3, 2) share a point."""
    meet = _point_in_triangle_2d(a[:, 0], b) | _point_in_triangle_2d(b[:, 0], a)
    for i in range(3):
        for j in range(3):
            meet |= _segments_meet_2d(a[:, i], a[:, (i + 1) % 3], b[:, j], b[:, (j + 1) % 3])
    return meet


def _edges_meet_triangle(a, side_a, b, normal_b) -> np.ndarray:
    """Some edge of triangle a (P, 3, 3) meets the closed triangle b (P, 3, 3).

    side_a: (P, 3) orient3d of a's vertices against b's plane; normal_b: (P, 3).
    """
    meet = np.zeros(len(a), dtype=bool)
    for i in range(3):
        j = (i + 1) % 3
        p, q, sp, sq = a[:, i], a[:, j], side_a[:, i], side_a[:, j]
        reaches = ~(((sp > 0) & (sq > 0)) | ((sp < 0) & (sq < 0)))
        in_plane = (sp == 0) & (sq == 0)
        crossing = reaches & ~in_plane
        if np.any(crossing):
            pc, qc, bc = p[crossing], q[crossing], b[crossing]
            meet[crossing] |= _same_sign_or_zero(_orient3d(pc, qc, bc[:, 0], bc[:, 1]),
                                                 _orient3d(pc, qc, bc[:, 1], bc[:, 2]),
                                                 _orient3d(pc, qc, bc[:, 2], bc[:, 0]))
        if np.any(in_plane):
            seg = _project(np.stack([p[in_plane], q[in_plane]], axis=1), normal_b[in_plane])
            meet[in_plane] |= _segment_triangle_2d(seg[:, 0], seg[:, 1], _project(b[in_plane], normal_b[in_plane]))
    return meet


def _triangles_intersect(a, b) -> np.ndarray:
    """(P,) bool: closed triangles a[k] and b[k] (each (P, 3, 3), non-zero area) share a point."""
    normal_a = np.cross(a[:, 1] - a[:, 0], a[:, 2] - a[:, 0])
    normal_b = np.cross(b[:, 1] - b[:, 0], b[:, 2] - b[:, 0])
    side_b = np.stack([_orient3d(a[:, 0], a[:, 1], a[:, 2], b[:, k]) for k in range(3)], axis=1)  # B vs plane A
    side_a = np.stack([_orient3d(b[:, 0], b[:, 1], b[:, 2], a[:, k]) for k in range(3)], axis=1)  # A vs plane B
    separated = (np.all(side_b > 0, axis=1) | np.all(side_b < 0, axis=1)
                 | np.all(side_a > 0, axis=1) | np.all(side_a < 0, axis=1))
    b_in_plane_a = np.all(side_b == 0, axis=1)
    coplanar = ~separated & (b_in_plane_a | np.all(side_a == 0, axis=1))
    general = ~separated & ~coplanar
    result = np.zeros(len(a), dtype=bool)
    if np.any(coplanar):
        normal = np.where(b_in_plane_a[coplanar, None], normal_a[coplanar], normal_b[coplanar])
        result[coplanar] = _triangles_2d(_project(a[coplanar], normal), _project(b[coplanar], normal))
    if np.any(general):
        g = general
        result[g] = (_edges_meet_triangle(a[g], side_a[g], b[g], normal_b[g])
                     | _edges_meet_triangle(b[g], side_b[g], a[g], normal_a[g]))
    return result


def _check_triangles(corners) -> None:
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    degenerate = np.flatnonzero(np.all(normal == 0, axis=1) | ~np.all(np.isfinite(corners), axis=(1, 2)))
    if len(degenerate):
        raise ValueError(f"{len(degenerate)} triangle(s) have zero area or non-finite corners "
                         f"(first: {degenerate[:5].tolist()}); the intersection test needs proper triangles")


def triangle_pair_intersects(a, b) -> bool:
    """The closed triangles a and b, each (3, 3) corner positions, share a point (touching counts)."""
    pair = np.stack([np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)])
    if pair.shape != (2, 3, 3):
        raise ValueError(f"triangles must be (3, 3) arrays, got {np.shape(a)} and {np.shape(b)}")
    _check_triangles(pair)
    return bool(_triangles_intersect(pair[:1], pair[1:])[0])


# --------------------------------------------------------------------------- mesh


def _all_pairs(num_faces: int) -> np.ndarray:
    t, u = np.triu_indices(num_faces, k=1)
    return np.stack([t, u], axis=1).astype(np.int64)


def _grid_pairs(lower, upper, cell: float) -> np.ndarray:
    """(P, 2) sorted unique pairs of boxes sharing a grid cell; lower, upper (T, 3) box corners."""
    origin = lower.min(axis=0)
    while True:
        first = np.floor((lower - origin) / cell).astype(np.int64)
        last = np.floor((upper - origin) / cell).astype(np.int64)
        span = last - first + 1
        counts = np.prod(span, axis=1)
        if counts.sum() <= 64 * len(lower):
            break
        cell *= 2.0  # very large boxes: coarser cells keep the entries few (still exact)
    # One entry per (box, covered cell).
    box = np.repeat(np.arange(len(lower)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    sy, sz = np.repeat(span[:, 1], counts), np.repeat(span[:, 2], counts)
    offset = np.stack([local // (sy * sz), (local // sz) % sy, local % sz], axis=1)
    cells = np.repeat(first, counts, axis=0) + offset
    extent = cells.max(axis=0) + 1
    key = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
    order = np.lexsort((box, key))
    key, box = key[order], box[order]
    # Within each run of equal keys, pair every entry with the later ones.
    run_end = np.searchsorted(key, key, side="right")
    later = run_end - np.arange(len(key)) - 1
    left = np.repeat(np.arange(len(key)), later)
    right = np.arange(later.sum()) - np.repeat(np.cumsum(later) - later, later) + left + 1
    t, u = box[left], box[right]
    codes = np.unique(np.minimum(t, u) * len(lower) + np.maximum(t, u))
    return np.stack([codes // len(lower), codes % len(lower)], axis=1)


def _segment_distances(p1, q1, p2, q2) -> np.ndarray:
    """(P,) distances between the closed segments p1q1 and p2q2 (each (P, 3))."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e = np.sum(d1 * d1, axis=1), np.sum(d2 * d2, axis=1)
    b, c, f = np.sum(d1 * d2, axis=1), np.sum(d1 * r, axis=1), np.sum(d2 * r, axis=1)
    denominator = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):  # a, e > 0: proper segments (p1 = q1 is a point)
        s = np.where(denominator > 0, np.clip((b * f - c * e) / denominator, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0, np.where(a > 0, np.clip(-c / a, 0.0, 1.0), 0.0),
                     np.where(t > 1, np.where(a > 0, np.clip((b - c) / a, 0.0, 1.0), 0.0), s))
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(p1 + d1 * s[:, None] - p2 - d2 * t[:, None], axis=1)


def _point_triangle_distances(p, tri) -> np.ndarray:
    """(P,) distances from points p (P, 3) to closed triangles tri (P, 3, 3)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(b - a, c - a)
    unit = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    height = np.sum((p - a) * unit, axis=1)
    foot = p - height[:, None] * unit
    inside = np.stack([np.sum(np.cross(v - u, foot - u) * normal, axis=1) for u, v in ((a, b), (b, c), (c, a))], axis=1)
    inside = np.all(inside >= 0, axis=1)
    edges = np.min([_segment_distances(p, p, u, v) for u, v in ((a, b), (b, c), (c, a))], axis=0)
    return np.where(inside, np.abs(height), edges)


def triangle_distances(a, b) -> np.ndarray:
    """(P,) float64 distances between the closed triangles a[k] and b[k] (each (P, 3, 3)); 0 where they intersect."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    _check_triangles(a)
    _check_triangles(b)
    d = [_point_triangle_distances(a[:, k], b) for k in range(3)] + [_point_triangle_distances(b[:, k], a) for k in range(3)]
    d += [_segment_distances(a[:, i], a[:, (i + 1) % 3], b[:, j], b[:, (j + 1) % 3]) for i in range(3) for j in range(3)]
    return np.where(_triangles_intersect(a, b), 0.0, np.min(d, axis=0))


def pairs_closer_than(vertices, faces, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2) int64 sorted pairs (t, u), t < u, of triangles that share no vertex and lie closer
    than ``distance`` (intersecting ones included), and their (P,) distances."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    corners = vertices[faces]
    lower, upper = corners.min(axis=1) - distance / 2, corners.max(axis=1) + distance / 2
    cell = float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2)))
    candidates = _grid_pairs(lower, upper, cell)
    t, u = candidates.T
    candidates = candidates[np.all((upper[t] >= lower[u]) & (upper[u] >= lower[t]), axis=1)]
    shared = np.any(faces[candidates[:, 0], :, None] == faces[candidates[:, 1], None, :], axis=(1, 2))
    candidates = candidates[~shared]
    gaps = np.concatenate([np.zeros(0)] + [
        triangle_distances(corners[chunk[:, 0]], corners[chunk[:, 1]])
        for chunk in (candidates[k:k + _CHUNK_PAIRS] for k in range(0, len(candidates), _CHUNK_PAIRS))
    ])
    near = gaps < distance
    return candidates[near].astype(np.int64).reshape(-1, 2), gaps[near]


def intersecting_pairs(vertices, faces, *, max_pairs=None) -> np.ndarray:
    """(P, 2) int64 sorted pairs (t, u), t < u, of triangles that share no vertex and intersect.

    vertices: (V, 3) positions; faces: (T, 3) vertex indices. Triangles are
    closed (touching counts). max_pairs: meshes with at most this many
    triangle pairs, T (T - 1) / 2, are tested all-against-all; larger ones use
    a uniform grid on the triangles' bounding boxes (cells of the mean edge
    length) whose candidates are the pairs of boxes overlapping or touching in
    every axis. None means 50,000; 0 always uses the grid. Rows are sorted by
    t, then u. Zero-area triangles raise ValueError.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    corners = vertices[faces]
    _check_triangles(corners)
    limit = DEFAULT_MAX_PAIRS if max_pairs is None else max_pairs
    num = len(faces)
    if num * (num - 1) // 2 <= limit:
        candidates = _all_pairs(num)
    else:
        lower, upper = corners.min(axis=1), corners.max(axis=1)
        cell = float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2)))
        candidates = _grid_pairs(lower, upper, cell)
        t, u = candidates.T
        overlap = np.all((upper[t] >= lower[u]) & (upper[u] >= lower[t]), axis=1)
        candidates = candidates[overlap]
    shared = np.any(faces[candidates[:, 0], :, None] == faces[candidates[:, 1], None, :], axis=(1, 2))
    candidates = candidates[~shared]
    hits = [np.zeros(0, dtype=bool)]
    for start in range(0, len(candidates), _CHUNK_PAIRS):
        chunk = candidates[start:start + _CHUNK_PAIRS]
        hits.append(_triangles_intersect(corners[chunk[:, 0]], corners[chunk[:, 1]]))
    return candidates[np.concatenate(hits)].astype(np.int64).reshape(-1, 2)
