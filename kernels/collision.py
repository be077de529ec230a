"""Self-intersection: no two triangles that share no vertex may intersect.

One step's correction, after the integrator and the skull (see
``cortexwarp/constraints.py`` for the loop), works from a list of the pairs
of triangles that share no vertex and lie within a distance delta of each
other (a Verlet list). One correction serves B worlds at once (a batch's;
a scene alone is one world): their triangles are concatenated, a pair is
only ever formed of two triangles of one world (each world is a group of the
one BVH, and every query starts at its world's root), and each world keeps
its own delta, anchors, rebuild decision, rooms in the buffers, pass budget,
fallback and counts (:class:`Worlds`, :class:`PairList`, :class:`Correction`):

1. :func:`start_correction` (the kernel :func:`list_motion`, or the
   explicit step's vertex kernel, which calls it) flags a rebuild of a
   world's list when one of its vertices is LIST_SLACK * delta or more from
   where it was when the list was built, at the step's new position or at
   its start. While none is, two triangles that were further apart than
   delta cannot have met, so the list holds every pair that can intersect.
2. To rebuild the stale lists, :func:`step_motion` measures each stale
   world's motion and sets its anchors, :func:`set_list_distance` picks its
   delta (the larger of the reach, half the mean edge length, and four times
   the step's largest motion, so that the list also holds for the positions
   a correction puts vertices back to), :func:`keep_listed` keeps the pairs
   of the other worlds, :func:`triangle_bounds` writes each triangle's
   bounding box, the BVH is refitted (``wp.Bvh.refit``),
   :func:`find_candidates`, one thread per triangle of a stale world, lists
   the pairs whose boxes are within delta (its BVH query with the box grown
   by delta), :func:`keep_near_pairs`, a flat loop over those, keeps the
   pairs that lie within delta or intersect, and :func:`index_pairs` makes
   the new list the list and enters each new pair in the rows of both its
   triangles.
3. :func:`correction_pass`, the step's first test, tests the listed pairs of
   every world whose list holds (a stale world's first test follows the
   build, in the loop's first pass): a float32 test rejects pairs whose
   boxes are further apart than the clearance, a separating-axis bound
   (:func:`separation`) those clearly further apart than it, the exact test
   :func:`triangles_meet` (orientation predicates in float64, no tolerance)
   finds those that intersect, and a float32 distance those closer than the
   clearance (:func:`contact_stage`). Each pair that intersects, or lies
   closer than the clearance with a vertex the step moved, is appended to the
   step's hits and its six vertices flagged to go back to their position at
   the start of the step (valid: the previous step ended without an
   intersection); the triangles of those that move are stamped.
4. The next :func:`correction_pass` writes the flagged vertices back (at
   rest, flagged for the rest-state refresh) and, in the same launch, tests
   the pairs of the stamped triangles (from the triangles' rows,
   :func:`index_pairs`), reading every vertex through the flags
   (:func:`seen`), so that the result does not depend on the order of its
   threads.

4 repeats, for every world at once, until no world has a pair left (three
passes an iteration of the correction loop); a world whose last test found
nothing makes a pass a no-op for it. A test that finds pairs of a world when
its pass budget is spent, or more than its room for hits, flags that world's
fallback in the pass's ring slot, and the world's next pass puts every moved
vertex of the world back instead, which is the valid state of the start of
the step, and tests nothing. Every decision a pass takes (a world's part,
its test number, its fallback) it reads from the slot of the pass before,
which no thread of its launch writes.

The results do not depend on which valid list a world has, nor on the order
of the list or of the hits: a test's hits are the pairs in contact among
those with a stamped triangle (every pair, in the first test), and any
valid list holds every such pair (the pairs it holds beyond them are found
apart); the positions a test sees are fixed by the flags, whatever the order
of its threads; the hits are a set, stored in any order. So a world's
frames are those it gives alone, in a batch as by itself, and the same with
the list's rows as with the whole list or the BVH.

Each pass that finds a pair puts back at least one vertex that had moved (a
pair whose six vertices are all back intersected at the start of the step,
which cannot be, and a pair closer than the clearance is a hit only with a
moved vertex), so the loop always ends. That argument needs a predicate
that calls a pair intersecting only when it (nearly exactly) touches: a
false positive at a distance, on a pair the list did not hold when its state
was accepted, would be found again at the start-of-step positions once the
list holds it, and every later step would fall back (Moller's test, with
its tolerance, is not such a predicate: see docs/constraints.md).

The flat kernels (the passes, the build's second half) are grid-stride loops
over a fixed number of threads, about one full GPU, so that their cost
follows the work (pairs listed, pairs hit) and not the size of the mesh.

:func:`find_intersections` searches a BVH directly at the current
positions, for the measures and the check of an initial mesh. A world whose
build overflowed its room searches its group of the BVH as it was at the
build (:func:`correction_pass`), and its next step builds again.
"""

import warp as wp


@wp.kernel(enable_backward=False, module="unique")
def triangle_bounds(
    # Model:
    faces: wp.array(dtype=wp.vec3i),
    # State in:
    x: wp.array(dtype=wp.vec3),
    # Out:
    lowers: wp.array(dtype=wp.vec3),
    uppers: wp.array(dtype=wp.vec3),
):
    """Axis-aligned bounding box of each triangle [mm]."""
    t = wp.tid()
    f = faces[t]
    a = x[f[0]]
    b = x[f[1]]
    c = x[f[2]]
    lowers[t] = wp.min(wp.min(a, b), c)
    uppers[t] = wp.max(wp.max(a, b), c)


@wp.func
def share_vertex(f: wp.vec3i, g: wp.vec3i):
    for r in range(3):
        for s in range(3):
            if f[r] == g[s]:
                return True
    return False


@wp.func
def boxes_apart(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3, q: wp.vec3, r: wp.vec3, gap: float):
    """True if the bounding boxes of (a, b, c) and (p, q, r) are more than ``gap`` apart along an
    axis [mm]: exact in float32 for gap 0 (a difference of floats is positive iff they are
    ordered so), else up to the rounding of the small difference of two coordinates."""
    lo = wp.min(wp.min(a, b), c)
    hi = wp.max(wp.max(a, b), c)
    lo2 = wp.min(wp.min(p, q), r)
    hi2 = wp.max(wp.max(p, q), r)
    for k in range(3):
        if lo[k] - hi2[k] > gap or lo2[k] - hi[k] > gap:
            return True
    return False


# --------------------------------------------------------------------------- the exact narrow phase
# Orientation predicates in float64 on the float32 positions, relative to a corner of the pair's
# box: the differences of the float32 coordinates are exact in float64, and no tolerance enters,
# so a verdict depends neither on the length unit nor on the resolution. Touching counts as
# intersecting.


@wp.func
def relative_double(p: wp.vec3, origin: wp.vec3):
    """p - origin in float64 (exact for float32 coordinates of similar magnitude)."""
    return wp.vec3d(
        wp.float64(p[0]) - wp.float64(origin[0]),
        wp.float64(p[1]) - wp.float64(origin[1]),
        wp.float64(p[2]) - wp.float64(origin[2]),
    )


@wp.func
def orient3d(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, d: wp.vec3d):
    """det[b - a, c - a, d - a]: > 0, < 0 or 0 as d lies on one side of the plane abc, the other, or on it."""
    return wp.dot(wp.cross(b - a, c - a), d - a)


@wp.func
def orient2d(a: wp.vec2d, b: wp.vec2d, c: wp.vec2d):
    """(b - a) x (c - a) in the plane."""
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


@wp.func
def sign_of(value: wp.float64):
    if value > wp.float64(0.0):
        return 1
    if value < wp.float64(0.0):
        return -1
    return 0


@wp.func
def same_sign_or_zero(s1: wp.float64, s2: wp.float64, s3: wp.float64):
    zero = wp.float64(0.0)
    return (s1 >= zero and s2 >= zero and s3 >= zero) or (s1 <= zero and s2 <= zero and s3 <= zero)


@wp.func
def strictly_apart(s1: wp.float64, s2: wp.float64, s3: wp.float64):
    """Three signed distances to a plane that put a triangle strictly on one side of it."""
    zero = wp.float64(0.0)
    return (s1 > zero and s2 > zero and s3 > zero) or (s1 < zero and s2 < zero and s3 < zero)


@wp.func
def largest_axis(n: wp.vec3d):
    """The axis of n's largest component (the one a projection of its plane drops)."""
    axis = int(0)
    if wp.abs(n[1]) > wp.abs(n[axis]):
        axis = 1
    if wp.abs(n[2]) > wp.abs(n[axis]):
        axis = 2
    return axis


@wp.func
def drop_axis(p: wp.vec3d, axis: int):
    """p projected onto the coordinate plane without ``axis`` (injective on a plane whose normal's
    largest component is along that axis, so it keeps incidences)."""
    if axis == 0:
        return wp.vec2d(p[1], p[2])
    if axis == 1:
        return wp.vec2d(p[0], p[2])
    return wp.vec2d(p[0], p[1])


@wp.func
def segments_meet_2d(p1: wp.vec2d, p2: wp.vec2d, q1: wp.vec2d, q2: wp.vec2d):
    """The closed segments p1p2 and q1q2 share a point."""
    o1 = sign_of(orient2d(p1, p2, q1))
    o2 = sign_of(orient2d(p1, p2, q2))
    o3 = sign_of(orient2d(q1, q2, p1))
    o4 = sign_of(orient2d(q1, q2, p2))
    if (o1 == 0 and o2 == 0) or (o3 == 0 and o4 == 0):  # on one line: they meet if their boxes do
        for k in range(2):
            if wp.max(p1[k], p2[k]) < wp.min(q1[k], q2[k]) or wp.max(q1[k], q2[k]) < wp.min(p1[k], p2[k]):
                return False
        return True
    return o1 * o2 <= 0 and o3 * o4 <= 0


@wp.func
def point_in_triangle_2d(p: wp.vec2d, a: wp.vec2d, b: wp.vec2d, c: wp.vec2d):
    """p lies in the closed triangle abc."""
    return same_sign_or_zero(orient2d(a, b, p), orient2d(b, c, p), orient2d(c, a, p))


@wp.func
def segment_meets_triangle_2d(p: wp.vec2d, q: wp.vec2d, a: wp.vec2d, b: wp.vec2d, c: wp.vec2d):
    """The closed segment pq meets the closed triangle abc."""
    if point_in_triangle_2d(p, a, b, c):
        return True
    return segments_meet_2d(p, q, a, b) or segments_meet_2d(p, q, b, c) or segments_meet_2d(p, q, c, a)


@wp.func
def triangles_meet_2d(a: wp.vec2d, b: wp.vec2d, c: wp.vec2d, p: wp.vec2d, q: wp.vec2d, r: wp.vec2d):
    """The closed triangles abc and pqr share a point: a corner of one lies in the other, or an
    edge of one meets the other."""
    if point_in_triangle_2d(a, p, q, r) or point_in_triangle_2d(p, a, b, c):
        return True
    return (
        segment_meets_triangle_2d(a, b, p, q, r)
        or segment_meets_triangle_2d(b, c, p, q, r)
        or segment_meets_triangle_2d(c, a, p, q, r)
    )


@wp.func
def edge_meets_triangle(
    p: wp.vec3d, q: wp.vec3d, sp: wp.float64, sq: wp.float64, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, axis: int
):
    """The edge pq meets the closed triangle abc; sp, sq: orient3d of p and q against abc, axis:
    the projection axis of abc's plane."""
    zero = wp.float64(0.0)
    if (sp > zero and sq > zero) or (sp < zero and sq < zero):
        return False
    if sp == zero and sq == zero:
        return segment_meets_triangle_2d(
            drop_axis(p, axis), drop_axis(q, axis), drop_axis(a, axis), drop_axis(b, axis), drop_axis(c, axis)
        )
    # pq reaches the plane: it meets the triangle iff its line passes inside or on abc's boundary
    return same_sign_or_zero(orient3d(p, q, a, b), orient3d(p, q, b, c), orient3d(p, q, c, a))


@wp.func
def triangles_meet(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, p: wp.vec3d, q: wp.vec3d, r: wp.vec3d):
    """The closed triangles abc and pqr (float64) share a point.

    Disjoint if one lies strictly on one side of the other's plane; if one lies in the other's
    plane, a 2-D test in that plane; otherwise they meet iff an edge of one meets the other
    (both meet the planes' common line in segments, and where these overlap an end of the
    overlap is an end of one of them, on an edge of its triangle).
    """
    n_abc = wp.cross(b - a, c - a)  # orient3d(a, b, c, d) = n_abc . (d - a)
    sp = wp.dot(n_abc, p - a)
    sq = wp.dot(n_abc, q - a)
    sr = wp.dot(n_abc, r - a)
    if strictly_apart(sp, sq, sr):
        return False
    n_pqr = wp.cross(q - p, r - p)
    sa = wp.dot(n_pqr, a - p)
    sb = wp.dot(n_pqr, b - p)
    sc = wp.dot(n_pqr, c - p)
    if strictly_apart(sa, sb, sc):
        return False
    zero = wp.float64(0.0)
    axis_abc = largest_axis(n_abc)
    axis_pqr = largest_axis(n_pqr)
    coplanar_axis = int(-1)  # the projection axis of the common plane, if one lies in the other's
    if sp == zero and sq == zero and sr == zero:
        coplanar_axis = axis_abc
    elif sa == zero and sb == zero and sc == zero:
        coplanar_axis = axis_pqr
    if coplanar_axis >= 0:
        k = coplanar_axis
        return triangles_meet_2d(
            drop_axis(a, k), drop_axis(b, k), drop_axis(c, k), drop_axis(p, k), drop_axis(q, k), drop_axis(r, k)
        )
    return (
        edge_meets_triangle(a, b, sa, sb, p, q, r, axis_pqr)
        or edge_meets_triangle(b, c, sb, sc, p, q, r, axis_pqr)
        or edge_meets_triangle(c, a, sc, sa, p, q, r, axis_pqr)
        or edge_meets_triangle(p, q, sp, sq, a, b, c, axis_abc)
        or edge_meets_triangle(q, r, sq, sr, a, b, c, axis_abc)
        or edge_meets_triangle(r, p, sr, sp, a, b, c, axis_abc)
    )


@wp.func
def axis_gap(m: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3, q: wp.vec3, r: wp.vec3):
    """The gap between the projections of the triangles (a, b, c) and (p, q, r) on the axis m
    (unit, or 0) [mm]; negative where they overlap."""
    s0 = wp.dot(m, a)
    s1 = wp.dot(m, b)
    s2 = wp.dot(m, c)
    t0 = wp.dot(m, p)
    t1 = wp.dot(m, q)
    t2 = wp.dot(m, r)
    low = wp.min(wp.min(s0, s1), s2)
    high = wp.max(wp.max(s0, s1), s2)
    low2 = wp.min(wp.min(t0, t1), t2)
    high2 = wp.max(wp.max(t0, t1), t2)
    return wp.max(low2 - high, low - high2)


@wp.func
def face_axes_gap(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3, q: wp.vec3, r: wp.vec3):
    """The largest gap of the two triangles' projections on the normal of (a, b, c) and on the
    three normals of its edges in its plane [mm]."""
    n = wp.normalize(wp.cross(b - a, c - a))
    gap = axis_gap(n, a, b, c, p, q, r)
    gap = wp.max(gap, axis_gap(wp.normalize(wp.cross(b - a, n)), a, b, c, p, q, r))
    gap = wp.max(gap, axis_gap(wp.normalize(wp.cross(c - b, n)), a, b, c, p, q, r))
    return wp.max(gap, axis_gap(wp.normalize(wp.cross(a - c, n)), a, b, c, p, q, r))


@wp.func
def separation(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3, q: wp.vec3, r: wp.vec3):
    """A lower bound of the distance between the triangles (a, b, c) and (p, q, r) [mm], up to
    float32 rounding: the largest gap of their projections on eight axes (each triangle's
    normal and the normals of its edges in its plane; a gap along a unit axis is a distance).
    It separates pairs that lie face to face (the normals) and neighbours of one sheet (the
    edges' normals), for a fraction of :func:`triangle_distance`'s cost; 0 or less where none
    of the axes separates them."""
    return wp.max(face_axes_gap(a, b, c, p, q, r), face_axes_gap(p, q, r, a, b, c))


SEPARATED_MARGIN = 1.0 / 2048.0
"""A pair whose :func:`separation` is at least the clearance plus this fraction of its box's
extent is apart without the exact test and the distance (:func:`contact_stage`): the
separation's float32 error and :func:`triangle_distance`'s lie far below it (a few hundred
rounding units of the extent at most, for triangles of :func:`well_shaped`)."""


@wp.func
def well_shaped(a: wp.vec3, b: wp.vec3, c: wp.vec3, extent: float):
    """Twice the triangle's area is at least extent² / 16: its barycentric coordinates (in
    :func:`closest_point_on_triangle`) are then computed to a few hundred rounding units."""
    n = wp.cross(b - a, c - a)
    return 256.0 * wp.dot(n, n) >= extent * extent * extent * extent


APART = wp.constant(0)
"""A :func:`contact` verdict: the triangles are at least the clearance apart."""
NEAR = wp.constant(1)
"""... they do not touch but lie closer than the clearance."""
MEET = wp.constant(2)
"""... they share a point."""
BOXES_APART = wp.constant(0)
"""A :func:`contact_stage`: apart, by the float32 box test alone."""
APART_EXACT = wp.constant(1)
"""... apart by the exact test (no clearance to check)."""
APART_DISTANCE = wp.constant(2)
"""... apart by the exact test and the float32 distance."""
NEAR_DISTANCE = wp.constant(3)
"""... closer than the clearance by the distance (NEAR)."""
MEETS = wp.constant(4)
"""... touching by the exact test (MEET)."""
APART_SEPARATED = wp.constant(5)
"""... apart by :func:`separation`, by more than the clearance (neither the exact test nor the
distance ran)."""


@wp.func
def pair_corners(x: wp.array(dtype=wp.vec3), f: wp.vec3i, g: wp.vec3i):
    """The corners of triangles f and g of ``x``."""
    return x[f[0]], x[f[1]], x[f[2]], x[g[0]], x[g[1]], x[g[2]]


@wp.func
def box_corner(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3, q: wp.vec3, r: wp.vec3):
    """The lower corner of the pair's boxes, the origin of its exact tests."""
    return wp.min(wp.min(wp.min(a, b), wp.min(c, p)), wp.min(q, r))


@wp.func
def corners_meet(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3, q: wp.vec3, r: wp.vec3):
    """:func:`triangles_meet` on the float64 coordinates relative to :func:`box_corner`."""
    o = box_corner(a, b, c, p, q, r)
    return triangles_meet(
        relative_double(a, o), relative_double(b, o), relative_double(c, o),
        relative_double(p, o), relative_double(q, o), relative_double(r, o),
    )


@wp.func
def contact_stage(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3, q: wp.vec3, r: wp.vec3, clearance: float):
    """:func:`contact` of the triangles (a, b, c) and (p, q, r), and how far its tests went:
    BOXES_APART, APART_SEPARATED, APART_EXACT (apart by the exact test, no clearance to check),
    APART_DISTANCE (apart by the distance too), NEAR_DISTANCE or MEETS (the exact test found
    them touching).

    With a clearance, a pair of well-shaped triangles whose :func:`separation` (on the
    coordinates relative to the boxes' corner) is at least the clearance plus SEPARATED_MARGIN
    of the pair's extent is apart without the exact test and the distance: it is further apart
    than the clearance by more than either's rounding, so the exact test would find it apart and
    the float32 distance at least the clearance. The verdict is the same; only its cost changes."""
    if boxes_apart(a, b, c, p, q, r, clearance):
        return BOXES_APART
    if clearance > 0.0:
        o = box_corner(a, b, c, p, q, r)
        ra = wp.vec3(relative_double(a, o))
        rb = wp.vec3(relative_double(b, o))
        rc = wp.vec3(relative_double(c, o))
        rp = wp.vec3(relative_double(p, o))
        rq = wp.vec3(relative_double(q, o))
        rr = wp.vec3(relative_double(r, o))
        top = wp.max(wp.max(wp.max(ra, rb), wp.max(rc, rp)), wp.max(rq, rr))
        extent = wp.max(wp.max(top[0], top[1]), top[2])
        if well_shaped(ra, rb, rc, extent) and well_shaped(rp, rq, rr, extent):
            if separation(ra, rb, rc, rp, rq, rr) >= clearance + SEPARATED_MARGIN * extent:
                return APART_SEPARATED
        if corners_meet(a, b, c, p, q, r):
            return MEETS
        if triangle_distance(ra, rb, rc, rp, rq, rr) < clearance:
            return NEAR_DISTANCE
        return APART_DISTANCE
    if corners_meet(a, b, c, p, q, r):
        return MEETS
    return APART_EXACT


@wp.func
def contact(x: wp.array(dtype=wp.vec3), f: wp.vec3i, g: wp.vec3i, clearance: float):
    """How close triangles f and g of ``x`` are: MEET, NEAR (closer than ``clearance`` [mm]) or
    APART. The float32 box rejection (grown by the clearance), the exact test
    :func:`triangles_meet` on float64 coordinates relative to the boxes' corner, then (clearance
    > 0) :func:`triangle_distance` in float32 on those relative coordinates (a millimetre-sized
    pair's distance to within about 1e-7 mm, whatever the absolute coordinates)."""
    a, b, c, p, q, r = pair_corners(x, f, g)
    stage = contact_stage(a, b, c, p, q, r, clearance)
    if stage == MEETS:
        return MEET
    if stage == NEAR_DISTANCE:
        return NEAR
    return APART


@wp.func
def triangles_intersect(x: wp.array(dtype=wp.vec3), f: wp.vec3i, g: wp.vec3i):
    """Whether triangles f and g of ``x`` share a point: :func:`contact` without a clearance (the
    same verdict, without the distance's code)."""
    a, b, c, p, q, r = pair_corners(x, f, g)
    if boxes_apart(a, b, c, p, q, r, 0.0):
        return False
    return corners_meet(a, b, c, p, q, r)


@wp.kernel(enable_backward=False, module="unique")
def find_intersections(
    # Model:
    bvh: wp.uint64,
    faces: wp.array(dtype=wp.vec3i),
    clearance: float,
    # State in:
    x: wp.array(dtype=wp.vec3),
    lowers: wp.array(dtype=wp.vec3),
    uppers: wp.array(dtype=wp.vec3),
    # Out:
    pair_count: wp.array(dtype=wp.int32),
    pairs: wp.array(dtype=wp.vec2i),
):
    """Count the pairs that intersect or (``clearance`` [mm] > 0) lie closer than the clearance
    into ``pair_count[0]``; the first ``len(pairs)`` pairs found are written to ``pairs`` (in no
    fixed order). ``lowers``, ``uppers``: the boxes of the BVH's build or refit at ``x``."""
    t = wp.tid()
    f = faces[t]
    h = wp.vec3(clearance)
    query = wp.bvh_query_aabb(bvh, lowers[t] - h, uppers[t] + h)
    u = int(0)
    while wp.bvh_query_next(query, u):
        if u <= t:
            continue
        g = faces[u]
        if share_vertex(f, g):
            continue
        if contact(x, f, g, clearance) != APART:
            slot = wp.atomic_add(pair_count, 0, 1)
            if slot < pairs.shape[0]:
                pairs[slot] = wp.vec2i(t, u)


# --------------------------------------------------------------------------- thickness repulsion


@wp.kernel(enable_backward=False, module="unique")
def vertex_normals(
    # Model:
    faces: wp.array(dtype=wp.vec3i),
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    # State in:
    x: wp.array(dtype=wp.vec3),
    # Out:
    normals: wp.array(dtype=wp.vec3),
):
    """Area-weighted unit vertex normals (fixed summation order)."""
    i = wp.tid()
    n = wp.vec3(0.0)
    for k in range(vertex_triangle_start[i], vertex_triangle_start[i + 1]):
        f = faces[vertex_triangles[k] // 3]
        n += wp.cross(x[f[1]] - x[f[0]], x[f[2]] - x[f[0]])
    normals[i] = wp.normalize(n)


@wp.func
def closest_point_on_triangle(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """The point of the closed triangle (a, b, c) nearest to p (by its Voronoi regions)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return a
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        return a + ab * (d1 / (d1 - d3))
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        return a + ac * (d2 / (d2 - d6))
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)))
    denominator = 1.0 / (va + vb + vc)
    return a + ab * (vb * denominator) + ac * (vc * denominator)


@wp.kernel(enable_backward=False, module="unique")
def repel(
    # Model:
    bvh: wp.uint64,
    faces: wp.array(dtype=wp.vec3i),
    thickness: float,
    # State in:
    x_in: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    # State out:
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    constrained: wp.array(dtype=wp.int32),
    moved: wp.array(dtype=wp.int32),
):
    """Push each vertex off facing surface parts nearer than ``thickness`` (flagged in
    ``constrained`` and ``moved``).

    For vertex i, every triangle u not containing i whose box overlaps i's box of half-width
    ``thickness`` and that faces i (the vertex normal and the triangle normal opposed), at a
    distance d < thickness from i, asks for a move of (thickness - d) / 2 away from u's
    closest point (the other side asks for the other half); the largest request is applied,
    and the velocity component toward u is removed. Reads ``x_in`` (a copy of the
    positions), writes ``x``.
    """
    i = wp.tid()
    p = x_in[i]
    ni = normals[i]
    h = wp.vec3(thickness)
    query = wp.bvh_query_aabb(bvh, p - h, p + h)
    u = int(0)
    best = float(0.0)
    direction = wp.vec3(0.0)
    while wp.bvh_query_next(query, u):
        g = faces[u]
        if g[0] == i or g[1] == i or g[2] == i:
            continue
        a = x_in[g[0]]
        b = x_in[g[1]]
        c = x_in[g[2]]
        if wp.dot(wp.cross(b - a, c - a), ni) >= 0.0:
            continue
        offset = p - closest_point_on_triangle(p, a, b, c)
        distance = wp.length(offset)
        if distance >= thickness or distance == 0.0:
            continue
        push = 0.5 * (thickness - distance)
        if push > best:
            best = push
            direction = offset / distance
    if best == 0.0:
        return
    x[i] = p + direction * best
    vi = v[i]
    vn = wp.dot(vi, direction)
    if vn < 0.0:
        v[i] = vi - direction * vn
    constrained[i] = 1
    moved[i] = 1


# --------------------------------------------------------------------------- the pair list


@wp.func
def triangle_distance(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3, q: wp.vec3, r: wp.vec3):
    """Distance between two disjoint closed triangles [mm]: the least of the six vertex-triangle
    and nine edge-edge distances (0 is never reported for intersecting ones, which are not asked)."""
    d = wp.length(p - closest_point_on_triangle(p, a, b, c))
    d = wp.min(d, wp.length(q - closest_point_on_triangle(q, a, b, c)))
    d = wp.min(d, wp.length(r - closest_point_on_triangle(r, a, b, c)))
    d = wp.min(d, wp.length(a - closest_point_on_triangle(a, p, q, r)))
    d = wp.min(d, wp.length(b - closest_point_on_triangle(b, p, q, r)))
    d = wp.min(d, wp.length(c - closest_point_on_triangle(c, p, q, r)))
    for s in range(3):
        e0 = a
        e1 = b
        if s == 1:
            e0 = b
            e1 = c
        elif s == 2:
            e0 = c
            e1 = a
        d = wp.min(d, wp.closest_point_edge_edge(e0, e1, p, q, 0.0)[2])
        d = wp.min(d, wp.closest_point_edge_edge(e0, e1, q, r, 0.0)[2])
        d = wp.min(d, wp.closest_point_edge_edge(e0, e1, r, p, 0.0)[2])
    return d


# --------------------------------------------------------------------------- the worlds


@wp.struct
class Worlds:
    """The worlds a correction serves, as its kernels read them: B worlds' triangles concatenated
    (every index global, as in a batch's model), the world of each triangle and vertex, and each
    world's rule. A pair is only ever formed of two triangles of one world; a scene alone is one
    world."""

    faces: wp.array(dtype=wp.vec3i)
    """(T,) vec3i the triangles (global vertex indices)."""
    triangle_world: wp.array(dtype=wp.int32)
    """(T,) int32 the world of each triangle (its group in the BVH)."""
    vertex_world: wp.array(dtype=wp.int32)
    """(V,) int32 the world of each vertex."""
    vertex_triangle_start: wp.array(dtype=wp.int32)
    """(V + 1,) offsets into vertex_triangles."""
    vertex_triangles: wp.array(dtype=wp.int32)
    """(3T,) 3 t + corner: the vertex is faces[t, corner]."""
    has: wp.array(dtype=wp.int32)
    """(B,) int32 1 where the world has the rule (a world without it is never listed or tested)."""
    rules: int
    """The worlds with the rule."""
    clearance: wp.array(dtype=wp.float32)
    """(B,) float32 each world's clearance [mm]."""
    max_passes: wp.array(dtype=wp.int32)
    """(B,) int32 each world's budget of tests a step."""
    reach: wp.array(dtype=wp.float32)
    """(B,) float32 each world's least list distance [mm] (half its mean initial edge)."""
    root: wp.array(dtype=wp.int32)
    """(B,) int32 the root of each world's group in the BVH (:func:`group_roots`), where its queries start."""
    hit_room: wp.array(dtype=wp.int32)
    pair_room: wp.array(dtype=wp.int32)
    candidate_room: wp.array(dtype=wp.int32)
    """(B,) int32 each world's share of the hits, the list and a build's candidates: what it
    would have alone, so that its overflows are those it has alone."""


@wp.kernel(enable_backward=False, module="unique")
def group_roots(bvh: wp.uint64, roots: wp.array(dtype=wp.int32)):
    """The root node of each world's group in the BVH (a refit keeps them)."""
    w = wp.tid()
    roots[w] = wp.bvh_get_group_root(bvh, w)


@wp.kernel(enable_backward=False, module="unique")
def step_motion(
    # Model:
    worlds: Worlds,
    rebuild: wp.array(dtype=wp.int32),
    # State in:
    x_prev: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    # Out:
    motion: wp.array(dtype=wp.float32),
    anchor: wp.array(dtype=wp.vec3),
):
    """The start of a build, for each vertex of a world whose list is rebuilt: ``motion[w]``, the
    largest distance a vertex of world w moved in this step [mm] (a max: order-independent), and
    the vertex's anchor, its position at the build.

    Only a thread whose distance beats the value it reads does the atomic, so the threads do not
    all queue on one address.
    """
    i = wp.tid()
    w = worlds.vertex_world[i]
    if rebuild[w] == 0:
        return
    d = wp.length(x[i] - x_prev[i])
    if d > motion[w]:
        wp.atomic_max(motion, w, d)
    anchor[i] = x[i]


LIST_SLACK = 0.45
"""A vertex may move this fraction of the list distance from its position at the list's build
before the list is rebuilt; under 1/2, so that 10 % of the distance is left for rounding."""


@wp.func
def raise_flag(flags: wp.array(dtype=wp.int32), w: int, raised: wp.array(dtype=wp.int32)):
    """Set ``flags[w]`` to 1, counting in ``raised[0]`` the worlds whose flag this raised."""
    if flags[w] == 0:
        if wp.atomic_exch(flags, w, 1) == 0:
            wp.atomic_add(raised, 0, 1)


@wp.struct
class StepStart:
    """What the start of a step's correction reads and resets: one argument, so that the explicit
    step's vertex kernel can start the correction itself (:func:`start_correction`)."""

    has: wp.array(dtype=wp.int32)
    """(B,) int32 1 where the world has the rule."""
    vertex_start: wp.array(dtype=wp.int32)
    """(B + 1,) int32 world w owns the vertices ``vertex_start[w]:vertex_start[w + 1]``."""
    anchor: wp.array(dtype=wp.vec3)
    """(V,) vec3 positions at the list's build [mm]."""
    delta: wp.array(dtype=wp.float32)
    """(B,) float32 each world's list distance [mm]."""
    overflow: wp.array(dtype=wp.int32)
    """(B,) int32, 1 if the world's last build overflowed."""
    rebuild: wp.array(dtype=wp.int32)
    """(B,) int32 out, set to 1 if the world's list must be rebuilt."""
    stale: wp.array(dtype=wp.int32)
    """(1,) int32 the worlds whose ``rebuild`` is set (the build's condition)."""
    tests: wp.array(dtype=wp.int32)
    """(B,) int32 the statistic of tests run, one more."""
    passes: wp.array(dtype=wp.int32)
    """(B,) int32 the step's tests so far, reset to 1."""
    put_back: wp.array(dtype=wp.int32)
    """(V,) int32 the flags of the last step's put-backs, cleared."""


@wp.func
def start_correction(s: StepStart, i: int, w: int, x_prev_i: wp.vec3, x_i: wp.vec3):
    """Start a step's correction, for vertex i of world w at ``x_prev_i`` before the step and
    ``x_i`` after it: ``rebuild[w] = 1`` if either is LIST_SLACK * delta or further from its anchor
    (its position at the list's build; ``x_prev_i`` counts, as a correction may put the vertex back
    there), or the world's last build overflowed (others leave it as it is); clear the vertex's
    flag of the last step's put-backs. The list so holds at whatever positions the step starts
    from, however they were reached (a user's own state included). The world's first vertex
    resets its counters (one test to come, counted in the statistic ``tests``)."""
    if s.has[w] == 0:
        return
    if i == s.vertex_start[w]:
        s.tests[w] = s.tests[w] + 1
        s.passes[w] = 1
        if s.overflow[w] != 0:
            raise_flag(s.rebuild, w, s.stale)
    s.put_back[i] = 0
    slack = LIST_SLACK * s.delta[w]
    anchor = s.anchor[i]
    if wp.length(x_i - anchor) >= slack or wp.length(x_prev_i - anchor) >= slack:
        raise_flag(s.rebuild, w, s.stale)


@wp.kernel(enable_backward=False, module="unique")
def list_motion(
    # Model:
    vertex_world: wp.array(dtype=wp.int32),
    # In and out:
    start: StepStart,
    # State in:
    x_prev: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
):
    """:func:`start_correction` for every vertex (a step whose last kernel before the
    correction does not call it)."""
    i = wp.tid()
    start_correction(start, i, vertex_world[i], x_prev[i], x[i])


@wp.struct
class PairList:
    """The pair list as the passes and the build read it: every world's pairs in one list, in no
    fixed order, and each world's state."""

    bvh: wp.uint64
    """The BVH over the triangles' boxes at the last build, one group per world."""
    pairs: wp.array(dtype=wp.vec2i)
    """(P,) vec2i the listed pairs (t, u), t < u, of every world; the first ``listed[0]`` are valid."""
    next: wp.array(dtype=wp.vec2i)
    """(P,) vec2i a build's new list (the pairs of the worlds it keeps, then the new ones)."""
    listed: wp.array(dtype=wp.int32)
    """(2,) int32 pairs in ``pairs`` and in ``next``."""
    pair_total: wp.array(dtype=wp.int32)
    """(B,) int32 pairs found by each world's last build (those beyond its room are not listed)."""
    candidates: wp.array(dtype=wp.vec2i)
    """(C,) vec2i a build's scratch: the pairs whose boxes are within delta."""
    candidate_total: wp.array(dtype=wp.int32)
    """(1,) int32 candidates stored."""
    candidate_count: wp.array(dtype=wp.int32)
    """(B,) int32 candidates each world's build found (beyond its room: an overflow)."""
    row: wp.array2d(dtype=wp.int32)
    """(T, R) int32 a build's scratch: row t, the first partners found of triangle t."""
    overflow: wp.array(dtype=wp.int32)
    """(B,) int32, 1 if the world's last build did not fit (its passes search the BVH instead)."""
    overflowed: wp.array(dtype=wp.int32)
    """(1,) int32 the worlds whose ``overflow`` is set."""
    delta: wp.array(dtype=wp.float32)
    """(B,) float32 each world's list distance [mm]."""
    motion: wp.array(dtype=wp.float32)
    """(B,) float32 scratch: each world's largest motion in the step of its build [mm]."""
    rows: wp.array2d(dtype=wp.int32)
    """(T, R) int32 row t: the partners u of triangle t in the listed pairs, either side."""
    row_count: wp.array(dtype=wp.int32)
    """(T,) int32 partners of each triangle (those beyond R are not in its row)."""
    row_overflow: wp.array(dtype=wp.int32)
    """(B,) int32, 1 if a row of the world did not hold its partners (its later passes scan the list)."""
    row_overflowed: wp.array(dtype=wp.int32)
    """(1,) int32 the worlds whose ``row_overflow`` is set."""
    rebuild: wp.array(dtype=wp.int32)
    """(B,) int32, 1 if the world's list must be rebuilt before its first test."""
    stale: wp.array(dtype=wp.int32)
    """(1,) int32 the worlds whose ``rebuild`` is set (the build's condition)."""
    builds: wp.array(dtype=wp.int32)
    """(B,) int32 builds of each world's list (a statistic)."""


@wp.kernel(enable_backward=False, module="unique")
def set_list_distance(
    # Model:
    worlds: Worlds,
    # In and out:
    pair_list: PairList,
):
    """Start a build, one thread per world: for each world whose list is rebuilt, delta = max(reach,
    4 x the step's largest motion) [mm], and its motion, counts and overflows reset; thread 0
    empties the new list and the candidates.

    A correction may put a vertex back to its start-of-step position, up to the step's motion
    from where the list is built; four times the motion keeps that under LIST_SLACK * delta.
    """
    w = wp.tid()
    if w == 0:
        pair_list.listed[1] = 0
        pair_list.candidate_total[0] = 0
    if pair_list.rebuild[w] == 0:
        return
    pair_list.delta[w] = wp.max(worlds.reach[w], 4.0 * pair_list.motion[w])
    pair_list.motion[w] = 0.0
    pair_list.candidate_count[w] = 0
    pair_list.pair_total[w] = 0
    if pair_list.overflow[w] != 0:
        pair_list.overflow[w] = 0
        wp.atomic_sub(pair_list.overflowed, 0, 1)
    if pair_list.row_overflow[w] != 0:
        pair_list.row_overflow[w] = 0
        wp.atomic_sub(pair_list.row_overflowed, 0, 1)


@wp.kernel(enable_backward=False, module="unique")
def keep_listed(threads: int, worlds: Worlds, pair_list: PairList):
    """A grid-stride loop over the list: the pairs of the worlds whose list is not rebuilt go to the new list."""
    k = wp.tid()
    for slot in range(k, pair_list.listed[0], threads):
        tu = pair_list.pairs[slot]
        if pair_list.rebuild[worlds.triangle_world[tu[0]]] == 0:
            pair_list.next[wp.atomic_add(pair_list.listed, 1, 1)] = tu


@wp.func
def append_candidates(t: int, w: int, n: int, worlds: Worlds, pair_list: PairList):
    """Move the first n partners of triangle t's row to ``candidates`` as pairs (t, u), with one
    reservation for all of them; an overflow of world w if they do not all fit its room."""
    mine = wp.atomic_add(pair_list.candidate_count, w, n)
    if mine + n > worlds.candidate_room[w]:
        raise_flag(pair_list.overflow, w, pair_list.overflowed)
        return False
    slot = wp.atomic_add(pair_list.candidate_total, 0, n)
    for j in range(n):
        if slot + j < pair_list.candidates.shape[0]:
            pair_list.candidates[slot + j] = wp.vec2i(t, pair_list.row[t, j])
    return True


@wp.kernel(enable_backward=False, module="unique")
def find_candidates(
    # Model:
    worlds: Worlds,
    # State in:
    lowers: wp.array(dtype=wp.vec3),
    uppers: wp.array(dtype=wp.vec3),
    # In and out:
    pair_list: PairList,
):
    """The first part of a build, one thread per triangle t of a world whose list is rebuilt
    (the others return): every pair (t, u), t < u, sharing no vertex, whose boxes are within
    delta along each axis (the BVH query of t's world, with t's box grown by delta), appended to
    ``candidates``; an overflow of the world if they do not all fit its room. Its row's count is
    reset for the pairs to come.

    A thread gathers its first partners in its own row of ``row`` and appends them with one
    atomic reservation (an atomic per pair on the one counter queues the threads on its
    address: 9.7M of them cost 2.5 ms of a 1.3M-triangle build in contact on an H100); those
    beyond its row it appends one at a time. It stops at its first pair that does not fit, so
    a world's count ends below its room plus (row length + 1) per triangle, however large delta
    is (a count of every pair could pass the int32 range and wrap to a negative slot)."""
    t = wp.tid()
    w = worlds.triangle_world[t]
    if pair_list.rebuild[w] == 0:
        return
    pair_list.row_count[t] = 0
    f = worlds.faces[t]
    h = wp.vec3(pair_list.delta[w])
    room = pair_list.row.shape[1]
    query = wp.bvh_query_aabb(pair_list.bvh, lowers[t] - h, uppers[t] + h, worlds.root[w])
    u = int(0)
    n = int(0)
    while wp.bvh_query_next(query, u):
        if u <= t:
            continue
        if share_vertex(f, worlds.faces[u]):
            continue
        if n < room:
            pair_list.row[t, n] = u
            n += 1
            continue
        if n == room:  # the row is full: append it, then the rest one at a time
            if not append_candidates(t, w, n, worlds, pair_list):
                return
            n += 1
        if wp.atomic_add(pair_list.candidate_count, w, 1) >= worlds.candidate_room[w]:
            raise_flag(pair_list.overflow, w, pair_list.overflowed)
            return
        slot = wp.atomic_add(pair_list.candidate_total, 0, 1)
        if slot < pair_list.candidates.shape[0]:
            pair_list.candidates[slot] = wp.vec2i(t, u)
    if 0 < n and n <= room:
        append_candidates(t, w, n, worlds, pair_list)


@wp.kernel(enable_backward=False, module="unique")
def keep_near_pairs(
    threads: int,
    # Model:
    worlds: Worlds,
    # State in:
    x: wp.array(dtype=wp.vec3),
    # In and out:
    pair_list: PairList,
):
    """The second part, a grid-stride loop over the candidates: keep those that intersect or lie
    closer than their world's delta (the least vertex-triangle and edge-edge distance) in the new
    list, after dropping those that :func:`separation` puts further apart than delta (most
    candidates, at a fraction of the distance's cost; up to its float32 rounding, far within the
    list's slack); an overflow of the world if they do not all fit its room. Boxes further apart
    than delta hold triangles further apart than delta, so no pair closer than delta is missed."""
    k = wp.tid()
    for slot in range(k, wp.min(pair_list.candidate_total[0], pair_list.candidates.shape[0]), threads):
        tu = pair_list.candidates[slot]
        f = worlds.faces[tu[0]]
        g = worlds.faces[tu[1]]
        w = worlds.triangle_world[tu[0]]
        reach = pair_list.delta[w]
        a, b, c, p, q, r = pair_corners(x, f, g)
        if separation(a, b, c, p, q, r) > reach:  # apart by more than delta: a cheap bound first
            continue
        near = triangles_intersect(x, f, g)
        if not near:
            near = triangle_distance(a, b, c, p, q, r) < reach
        if near:
            if wp.atomic_add(pair_list.pair_total, w, 1) < worlds.pair_room[w]:
                kept = wp.atomic_add(pair_list.listed, 1, 1)
                if kept < pair_list.next.shape[0]:
                    pair_list.next[kept] = tu
            else:
                raise_flag(pair_list.overflow, w, pair_list.overflowed)


@wp.func
def add_to_row(t: int, u: int, w: int, pair_list: PairList):
    """Append partner u to triangle t's row, or flag world w's row overflow."""
    slot = wp.atomic_add(pair_list.row_count, t, 1)
    if slot < pair_list.rows.shape[1]:
        pair_list.rows[t, slot] = u
    else:
        raise_flag(pair_list.row_overflow, w, pair_list.row_overflowed)


@wp.kernel(enable_backward=False, module="unique")
def index_pairs(threads: int, worlds: Worlds, pair_list: PairList):
    """The last part of a build, a grid-stride loop over the new list: it becomes the list, and
    each new pair (t, u) enters the rows of both its triangles, so that a correction pass finds
    the pairs of the triangles it stamped without reading the whole list."""
    k = wp.tid()
    total = wp.min(pair_list.listed[1], pair_list.next.shape[0])
    if k == 0:
        pair_list.listed[0] = total
    for slot in range(k, total, threads):
        tu = pair_list.next[slot]
        pair_list.pairs[slot] = tu
        w = worlds.triangle_world[tu[0]]
        if pair_list.rebuild[w] != 0:
            add_to_row(tu[0], tu[1], w, pair_list)
            add_to_row(tu[1], tu[0], w, pair_list)


@wp.kernel(enable_backward=False, module="unique")
def count_build(pair_list: PairList):
    """The end of a build, one thread per world: one more build of each rebuilt list (a
    statistic); the lists hold."""
    w = wp.tid()
    if w == 0:
        pair_list.stale[0] = 0
    if pair_list.rebuild[w] != 0:
        pair_list.builds[w] = pair_list.builds[w] + 1
        pair_list.rebuild[w] = 0


@wp.func
def put_vertex_back(
    i: int,
    x_prev: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    constrained: wp.array(dtype=wp.int32),
    put_back_flags: wp.array(dtype=wp.int32),
):
    """Vertex i back to its position at the start of the step, at rest, flagged."""
    x[i] = x_prev[i]
    v[i] = wp.vec3(0.0)
    constrained[i] = 1
    put_back_flags[i] = 1


@wp.func
def differs(p: wp.vec3, q: wp.vec3):
    """Whether p and q differ (bit for bit)."""
    return p[0] != q[0] or p[1] != q[1] or p[2] != q[2]


@wp.func
def has_moved(i: int, x_prev: wp.array(dtype=wp.vec3), x: wp.array(dtype=wp.vec3)):
    """Whether vertex i is anywhere but at its position at the start of the step (bit for bit)."""
    return differs(x[i], x_prev[i])


# --------------------------------------------------------------------------- the correction passes

COUNTS = 32
"""Length of :attr:`Hits.counts` when the passes count their work (:data:`COUNT_NAMES`)."""
COUNT_NAMES = (
    "passes", "pairs_scanned", "pairs_tested", "exact_tests", "distances", "hits", "vertices_written_back",
    "idle_passes", "fallback_passes", "separated",
)
"""What ``counts[k]`` counts, k = 0, 1, ..., over every world: the worlds' tests; listed pairs
read (or BVH partners in the direct search); those past the stamp filter; those whose boxes lie
within the clearance (the exact test ran); those that needed the float32 distance; pairs in
contact; vertex write-backs (a hit's corners); pass launches with nothing to do (the loop's last
ones); worlds' passes that ran the fallback; pairs found apart by :func:`separation` alone (no
exact test, no distance). ``counts[COUNT_HITS_BY_PASS + p - 1]`` and ``counts[COUNT_TESTED_BY_PASS
+ p - 1]``: the hits and the pairs tested by the step's p-th test (p > 8 in the last slot)."""
COUNT_HITS_BY_PASS = wp.constant(16)
COUNT_TESTED_BY_PASS = wp.constant(24)

IDLE = wp.constant(0)
"""A world's part in a pass (:func:`world_mode`): nothing (its last test found no pair)."""
PENDING = wp.constant(1)
"""... its step's first test (its list was stale at the step's first test, and the loop built it)."""
FALLBACK = wp.constant(2)
"""... the fallback (its last test found pairs with its pass budget spent, or its hits overflowed)."""
CORRECTING = wp.constant(3)
"""... a correction: put back its last test's hits and test the pairs they moved."""


@wp.struct
class Hits:
    """What a test of a pair writes when it finds the pair in contact (:func:`test_pair`), per
    ring slot of the pass that tests (for the whole batch, ``pass_*``, and per world, ``world_*``)."""

    hits: wp.array(dtype=wp.vec2i)
    """(H,) vec2i the pairs (t, u) in contact found by the step's tests, pass after pass, every
    world's (each world stores up to its own room, ``Worlds.hit_room``)."""
    pass_found: wp.array(dtype=wp.int32)
    """(3,) int32 per ring slot: 1 if its pass found a pair in any world, or left a world's first
    test to the loop; slot 0 is the correction loop's condition."""
    pass_stored: wp.array(dtype=wp.int32)
    """(3,) int32 per ring slot: the hits its pass stored in ``hits``."""
    pass_fallback: wp.array(dtype=wp.int32)
    """(3,) int32 per ring slot: 1 if a world falls back after its pass."""
    world_found: wp.array2d(dtype=wp.int32)
    """(3, B) int32 per ring slot and world: the pairs in contact its pass found (stored or not);
    1 with ``Correction.world_number`` 0 for a world whose first test waits for the build."""
    world_fallback: wp.array2d(dtype=wp.int32)
    """(3, B) int32 per ring slot and world: 1 if the world falls back after that pass."""
    touched: wp.array2d(dtype=wp.int32)
    """(3, T) int32 per ring slot and triangle: the stamp of the last pass of that slot that put
    back one of its vertices (a pass stamps in its own slot's row and reads the row of the pass
    before it, which no thread of its launch writes)."""
    put_back: wp.array(dtype=wp.int32)
    """(V,) int32 per vertex: 0, or the stamp of the pass that put it back (cleared by
    :func:`start_correction`)."""
    counts: wp.array(dtype=wp.int64)
    """(COUNTS,) int64 the passes' work (:data:`COUNT_NAMES`), or (0,): not counted."""


@wp.struct
class Correction:
    """What a step's correction passes (:func:`correction_pass`) read and write.

    The passes hand their results on through a ring of three slots: a pass reads the slot of the
    pass before it, writes its own and clears the third (the next pass's), so that no thread
    reads what another thread of its launch writes. A slot holds the pass's results for the
    whole batch (``pass_*``) and for each world (``world_*``)."""

    h: Hits
    """What the tests write."""
    pass_first: wp.array(dtype=wp.int32)
    """(3,) int32 per ring slot: where its pass's hits begin in ``hits``."""
    pass_stamp: wp.array(dtype=wp.int32)
    """(3,) int32 per ring slot: its pass's stamp (from ``clock``, which only grows, so a stamp
    left from an earlier step is below every stamp of this one)."""
    pass_pending: wp.array(dtype=wp.int32)
    """(3,) int32 per ring slot: 1 if a world's first test follows its pass (the build's)."""
    world_first: wp.array2d(dtype=wp.int32)
    """(3, B) int32 per ring slot and world: the world's hits found by the step before that pass."""
    world_number: wp.array2d(dtype=wp.int32)
    """(3, B) int32 per ring slot and world: that pass's test number within the world's step (1: the first)."""
    clock: wp.array(dtype=wp.int32)
    """(1,) int32 the stamp of the latest pass that found pairs or followed one (the step's first
    test stamps one more: a first test that finds nothing writes no stamp, and one that does is
    followed by a pass, so every stamp of a step lies above those of the steps before)."""
    passes: wp.array(dtype=wp.int32)
    """(B,) int32 tests run by each world's step."""
    tests: wp.array(dtype=wp.int32)
    fallbacks: wp.array(dtype=wp.int32)
    """(B,) int32 each, the statistics of tests run and steps fallen back, per world."""
    frame_counts: wp.array2d(dtype=wp.int32)
    """(B, 2) int32 each world's correction passes and fallback steps since the frame's reset."""


@wp.func
def count(h: Hits, what: int, amount: int):
    """Add ``amount`` to ``h.counts[what]`` if the passes count their work."""
    if h.counts.shape[0] > 0:
        wp.atomic_add(h.counts, what, wp.int64(amount))


@wp.func
def world_mode(n: Correction, slot: int, w: int):
    """World w's part in the pass that reads ring slot ``slot``: IDLE, PENDING, FALLBACK or CORRECTING."""
    if n.h.world_found[slot, w] == 0:
        return IDLE
    if n.world_number[slot, w] == 0:
        return PENDING
    if n.h.world_fallback[slot, w] != 0:
        return FALLBACK
    return CORRECTING


@wp.func
def seen(i: int, before: int, x_prev: wp.array(dtype=wp.vec3), x: wp.array(dtype=wp.vec3), put_back: wp.array(dtype=wp.int32)):
    """Vertex i's position for a test after the pass of stamp ``before``: its start-of-step
    position if a pass up to that one put it back, else ``x[i]`` (which a pass rewrites only for
    the vertices of the hits before it, so the value does not depend on the order of threads)."""
    flag = put_back[i]
    if flag != 0 and flag <= before:
        return x_prev[i]
    return x[i]


@wp.func
def flag_put_back(
    i: int,
    stamp: int,
    slot_out: int,
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    x_prev: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    h: Hits,
):
    """Vertex i of a hit of the pass of ``stamp`` (ring slot ``slot_out``): put back from the next test on (its
    ``put_back`` flag, unless an earlier pass flagged it); if that moves it, its triangles are
    stamped for the next test, which tests only the pairs of stamped triangles. Threads that flag
    the same vertex write the same values."""
    flag = h.put_back[i]
    if flag != 0 and flag != stamp:
        return
    h.put_back[i] = stamp
    if has_moved(i, x_prev, x):  # x[i] is untouched: no pass has put vertex i back
        for k in range(vertex_triangle_start[i], vertex_triangle_start[i + 1]):
            h.touched[slot_out, vertex_triangles[k] // 3] = stamp


@wp.struct
class PassTest:
    """What a pass's test of world w's pairs needs besides the pair: where it stands in the step,
    and the world's rule."""

    w: int
    """The pairs' world."""
    number: int
    """The test's number within the world's step (1: its first test, which reads ``x`` as it is)."""
    first_hit: int
    """The world's hits found by the step's tests before this one."""
    store_base: int
    """Where the pass's stored hits begin in ``hits``."""
    before: int
    """The stamp of the pass before (the positions the test sees are those after it)."""
    slot_out: int
    """The pass's ring slot."""
    clearance: float
    max_passes: int
    hit_room: int
    """The world's clearance [mm], pass budget and room for hits."""


@wp.func
def test_pair(
    t: int,
    u: int,
    f: wp.vec3i,
    g: wp.vec3i,
    p: PassTest,
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    x_prev: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    h: Hits,
):
    """Test the pair (t, u) of world ``p.w`` at the positions after the pass of stamp ``p.before``:
    in contact if it intersects, or lies closer than the world's clearance [mm] with a vertex away
    from its start-of-step position (a pair the step has not moved keeps the distance it started
    with, accepted then). A pair in contact is appended to the hits (up to the world's room), asks
    for another pass (a correction while fewer than the world's ``max_passes`` tests have run and
    its hits fit, else the world's fallback), and its six vertices are flagged
    (:func:`flag_put_back`)."""
    stamp = p.before + 1
    a, b, c, q0, q1, q2 = pair_corners(x, f, g)
    if p.number > 1:  # the step's first test runs before any put-back: x is what it sees
        a = seen(f[0], p.before, x_prev, x, h.put_back)
        b = seen(f[1], p.before, x_prev, x, h.put_back)
        c = seen(f[2], p.before, x_prev, x, h.put_back)
        q0 = seen(g[0], p.before, x_prev, x, h.put_back)
        q1 = seen(g[1], p.before, x_prev, x, h.put_back)
        q2 = seen(g[2], p.before, x_prev, x, h.put_back)
    stage = contact_stage(a, b, c, q0, q1, q2, p.clearance)
    if h.counts.shape[0] > 0:
        count(h, 2, 1)
        count(h, COUNT_TESTED_BY_PASS + wp.min(p.number, 8) - 1, 1)
        if stage != BOXES_APART and stage != APART_SEPARATED:
            count(h, 3, 1)
        if stage == APART_SEPARATED:
            count(h, 9, 1)
        if stage == APART_DISTANCE or stage == NEAR_DISTANCE:
            count(h, 4, 1)
    hit = stage == MEETS
    if stage == NEAR_DISTANCE:
        hit = (
            differs(a, x_prev[f[0]]) or differs(b, x_prev[f[1]]) or differs(c, x_prev[f[2]])
            or differs(q0, x_prev[g[0]]) or differs(q1, x_prev[g[1]]) or differs(q2, x_prev[g[2]])
        )
    if not hit:
        return
    count(h, 5, 1)
    count(h, COUNT_HITS_BY_PASS + wp.min(p.number, 8) - 1, 1)
    h.pass_found[p.slot_out] = 1
    mine = p.first_hit + wp.atomic_add(h.world_found, p.slot_out, p.w, 1)
    if mine < p.hit_room:
        slot = p.store_base + wp.atomic_add(h.pass_stored, p.slot_out, 1)
        if slot < h.hits.shape[0]:
            h.hits[slot] = wp.vec2i(t, u)
    if p.number >= p.max_passes or mine >= p.hit_room:
        h.world_fallback[p.slot_out, p.w] = 1
        h.pass_fallback[p.slot_out] = 1
    for corner in range(3):
        flag_put_back(f[corner], stamp, p.slot_out, vertex_triangle_start, vertex_triangles, x_prev, x, h)
        flag_put_back(g[corner], stamp, p.slot_out, vertex_triangle_start, vertex_triangles, x_prev, x, h)


@wp.func
def pass_test(worlds: Worlds, n: Correction, slot_in: int, w: int, mode: int, before: int, store_base: int, slot_out: int):
    """The :class:`PassTest` of world w in the pass that reads ``slot_in``, in ``mode``."""
    p = PassTest()
    p.w = w
    p.number = 1
    p.first_hit = 0
    if mode == CORRECTING:
        p.number = n.world_number[slot_in, w] + 1
        p.first_hit = n.world_first[slot_in, w] + n.h.world_found[slot_in, w]
    p.store_base = store_base
    p.before = before
    p.slot_out = slot_out
    p.clearance = worlds.clearance[w]
    p.max_passes = worlds.max_passes[w]
    p.hit_room = worlds.hit_room[w]
    return p


@wp.kernel(enable_backward=False, module="unique")
def correction_pass(
    threads: int,
    ring: wp.vec4i,
    # Model:
    worlds: Worlds,
    # State in:
    x_prev: wp.array(dtype=wp.vec3),
    pair_list: PairList,
    # State in and out:
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    constrained: wp.array(dtype=wp.int32),
    moved: wp.array(dtype=wp.int32),
    n: Correction,
):
    """One pass of the step's correction of every world, a grid-stride loop over ``threads``
    threads: for each world, put back the vertices of its last test's hits, then test (the
    put-back fused into the next test).

    ``ring`` = (first, slot_in, slot_out, slot_free). The step's first test (first = 1) tests
    every listed pair at ``x`` of each world whose list holds; a world whose list must be rebuilt
    only asks the loop (the loop's condition, slot 0) to build its list and test it (one
    conditional node a step). A later pass reads each world's part from ring slot ``slot_in``
    (:func:`world_mode`): a world whose last test found nothing does nothing; a world whose first
    test followed the build tests its listed pairs; a world in correction writes its last test's
    hits' six vertices back to the start of the step at rest (``x``, ``v``, ``constrained``; they
    are flagged already) and tests its listed pairs with a triangle that those hits moved
    (stamped with the last pass's stamp in its ring slot's row of ``touched``): every other pair
    has the positions at which the last test found it apart. Hits go to slot ``slot_out``; the
    pass clears ``slot_free``, the next pass's. The test reads each vertex through :func:`seen`,
    the positions after the last pass whatever order the threads run in: a pass changes ``x``
    only for vertices that every test of it reads at their start-of-step position, its flags lie
    above everything it reads, its stamps go to a row of ``touched`` that it does not read, and
    every decision (a world's part, its test number, its fallback) comes from slot ``slot_in``,
    which no thread of the launch writes. So the passes find exactly the pairs that a put-back
    kernel followed by a test would, pass by pass, world by world, whatever the order of the list.

    A world whose last test found pairs with its pass budget spent, or more hits than its room,
    runs the fallback instead: every vertex of the world that moved in the step goes back (the
    valid state of the start of the step), the last test's flags of vertices it did not move are
    cleared, and it tests nothing, so its loop ends.

    The first test reads the list in a grid-stride loop; a later one reads the stamps of the
    triangles in a grid-stride loop and the rows of the stamped ones (:func:`index_pairs`), so
    that it reads the stamp of every triangle once, in order, and only the pairs it tests (the
    list instead, for a world with a row that overflowed). A world whose last build overflowed
    searches the BVH, which still holds the boxes of the build, for the partners of each of its
    triangles instead: since then no vertex has moved LIST_SLACK * delta or more (else the list
    would have been rebuilt), so the triangle's box grown by that much, plus the clearance, meets
    the build-time box of every triangle whose box lies within the clearance of its own now.
    """
    k = wp.tid()
    slot_in = ring[1]
    slot_out = ring[2]
    slot_free = ring[3]
    B = worlds.has.shape[0]
    if k == 0:
        n.h.pass_found[slot_free] = 0
        n.h.pass_stored[slot_free] = 0
        n.h.pass_fallback[slot_free] = 0
        n.pass_pending[slot_free] = 0
    for w in range(k, B, threads):
        n.h.world_found[slot_free, w] = 0
        n.h.world_fallback[slot_free, w] = 0
    first = ring[0] != 0
    before = int(0)
    store_base = int(0)
    if first:
        before = n.clock[0]
        if k == 0:
            n.pass_first[slot_out] = 0
            n.pass_stamp[slot_out] = before + 1
        for w in range(k, B, threads):
            if worlds.has[w] == 0:
                continue
            if pair_list.rebuild[w] != 0:  # the list is stale: the loop builds it, then tests
                n.h.world_found[slot_out, w] = 1
                n.world_number[slot_out, w] = 0
                n.h.pass_found[slot_out] = 1
                n.pass_pending[slot_out] = 1
            else:
                n.world_number[slot_out, w] = 1
                n.world_first[slot_out, w] = 0
                count(n.h, 0, 1)
        if pair_list.stale[0] == worlds.rules:  # every list is stale: nothing to test yet
            return
    else:
        if n.h.pass_found[slot_in] == 0:
            if k == 0:
                count(n.h, 7, 1)
            return
        before = n.pass_stamp[slot_in]
        store_base = n.pass_first[slot_in] + n.h.pass_stored[slot_in]
        if k == 0:
            n.pass_first[slot_out] = store_base
            n.pass_stamp[slot_out] = before + 1
            n.clock[0] = before + 1
        for w in range(k, B, threads):
            mode = world_mode(n, slot_in, w)
            if mode == PENDING:
                n.world_number[slot_out, w] = 1
                n.world_first[slot_out, w] = 0
                count(n.h, 0, 1)
            elif mode == FALLBACK:
                n.fallbacks[w] = n.fallbacks[w] + 1
                n.frame_counts[w, 1] = n.frame_counts[w, 1] + 1
                count(n.h, 8, 1)
            elif mode == CORRECTING:
                number = n.world_number[slot_in, w] + 1
                n.passes[w] = number
                n.tests[w] = n.tests[w] + 1
                n.frame_counts[w, 0] = n.frame_counts[w, 0] + 1
                n.world_number[slot_out, w] = number
                n.world_first[slot_out, w] = n.world_first[slot_in, w] + n.h.world_found[slot_in, w]
                count(n.h, 0, 1)
        if n.h.pass_fallback[slot_in] != 0:
            for i in range(k, x.shape[0], threads):
                if world_mode(n, slot_in, worlds.vertex_world[i]) != FALLBACK:
                    continue
                if has_moved(i, x_prev, x):  # the vertices of earlier passes are back already
                    put_vertex_back(i, x_prev, x, v, constrained, n.h.put_back)
                    moved[i] = 1
                elif n.h.put_back[i] == before:  # flagged by the last test, whose hits stay
                    n.h.put_back[i] = 0
        begin = n.pass_first[slot_in]
        for j in range(k, 6 * n.h.pass_stored[slot_in], threads):
            tu = n.h.hits[begin + j // 6]
            if world_mode(n, slot_in, worlds.triangle_world[tu[0]]) != CORRECTING:
                continue
            corner = j % 6
            i = worlds.faces[tu[0]][corner % 3]
            if corner >= 3:
                i = worlds.faces[tu[1]][corner - 3]
            x[i] = x_prev[i]
            v[i] = wp.vec3(0.0)
            constrained[i] = 1
            moved[i] = 1
            count(n.h, 6, 1)
    if first or n.pass_pending[slot_in] != 0 or pair_list.row_overflowed[0] != 0:
        # the list: every pair of a world whose first test this is (in the step's first test, of
        # each world whose list holds), the pairs of the stamped triangles of a world with a row
        # that overflowed
        p = PassTest()
        p.w = -1
        for slot in range(k, pair_list.listed[0], threads):
            tu = pair_list.pairs[slot]
            w = worlds.triangle_world[tu[0]]
            count(n.h, 1, 1)
            mode = PENDING
            if first:
                if pair_list.rebuild[w] != 0:
                    continue
            else:
                if pair_list.overflow[w] != 0:
                    continue
                mode = world_mode(n, slot_in, w)
                if mode == CORRECTING:
                    if pair_list.row_overflow[w] == 0:
                        continue
                    if n.h.touched[slot_in, tu[0]] != before and n.h.touched[slot_in, tu[1]] != before:
                        continue
                elif mode != PENDING:
                    continue
            if w != p.w:  # a world's part is the same for all its pairs in a pass
                p = pass_test(worlds, n, slot_in, w, mode, before, store_base, slot_out)
            test_pair(
                tu[0], tu[1], worlds.faces[tu[0]], worlds.faces[tu[1]], p,
                worlds.vertex_triangle_start, worlds.vertex_triangles, x_prev, x, n.h,
            )
    if first:
        return
    # the pairs of the stamped triangles, from the triangles' rows: each pair once, from the
    # row of its smaller triangle unless only the larger is stamped (t < u kept in each test)
    for t in range(k, worlds.faces.shape[0], threads):
        if n.h.touched[slot_in, t] != before:
            continue
        w = worlds.triangle_world[t]
        if pair_list.overflow[w] != 0 or pair_list.row_overflow[w] != 0:
            continue
        if world_mode(n, slot_in, w) != CORRECTING:
            continue
        p = pass_test(worlds, n, slot_in, w, CORRECTING, before, store_base, slot_out)
        for j in range(wp.min(pair_list.row_count[t], pair_list.rows.shape[1])):
            u = pair_list.rows[t, j]
            count(n.h, 1, 1)
            if u < t and n.h.touched[slot_in, u] == before:
                continue
            low = wp.min(t, u)
            high = wp.max(t, u)
            test_pair(low, high, worlds.faces[low], worlds.faces[high], p, worlds.vertex_triangle_start, worlds.vertex_triangles, x_prev, x, n.h)
    if pair_list.overflowed[0] == 0:
        return
    # the worlds whose build overflowed: each triangle's partners from its world's BVH
    for t in range(k, worlds.faces.shape[0], threads):
        w = worlds.triangle_world[t]
        if pair_list.overflow[w] == 0:
            continue
        mode = world_mode(n, slot_in, w)
        if mode != PENDING and mode != CORRECTING:
            continue
        p = pass_test(worlds, n, slot_in, w, mode, before, store_base, slot_out)
        f = worlds.faces[t]
        a = seen(f[0], before, x_prev, x, n.h.put_back)
        b = seen(f[1], before, x_prev, x, n.h.put_back)
        c = seen(f[2], before, x_prev, x, n.h.put_back)
        h = wp.vec3(LIST_SLACK * pair_list.delta[w] + worlds.clearance[w])
        query = wp.bvh_query_aabb(pair_list.bvh, wp.min(wp.min(a, b), c) - h, wp.max(wp.max(a, b), c) + h, worlds.root[w])
        u = int(0)
        while wp.bvh_query_next(query, u):
            if u <= t:
                continue
            count(n.h, 1, 1)
            if mode == CORRECTING:
                if n.h.touched[slot_in, t] != before and n.h.touched[slot_in, u] != before:
                    continue
            g = worlds.faces[u]
            if share_vertex(f, g):
                continue
            test_pair(t, u, f, g, p, worlds.vertex_triangle_start, worlds.vertex_triangles, x_prev, x, n.h)
