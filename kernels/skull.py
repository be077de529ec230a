"""The skull and tissue constraint: keep every vertex out of the forbidden region.

Three kinds of forbidden region:

- a voxel mask (:func:`mask_constrain`): a vertex is forbidden iff the voxel
  nearest to it (rounded index) is forbidden or lies outside the image. The
  projection follows a signed distance field phi [mm] (positive in free space),
  sampled trilinearly on a grid padded by one forbidden voxel all round;
- a closed surface, forbidden outside (:func:`surface_constrain`): the sign and
  the closest point come from Warp's mesh BVH query;
- ellipsoids (:func:`ellipsoids_constrain`): an outer one, forbidden outside, and
  an inner one, forbidden inside (either may be absent).

A skull is one of the three, the ellipsoids possibly with a mask or a surface;
:func:`skull_rule` compiles the functions and kernels of exactly the sources a
scene has, all reading one :class:`SkullQuery`.

Each rule takes a vertex's position after the integrator's step, and if it is
forbidden, or closer to the region than the margin, moves it back to the free
side along the region's normal n (the gradient of phi, the direction to the
closest surface point, the ellipsoid's normal) and removes the velocity
component into the wall, v <- v - min(v . n, 0) n. If the moved position still
breaks the rule (a projection can fail at a concave corner of a mask), the
vertex goes back to its position at the start of the step, which was valid,
with zero velocity. For a mask, a vertex that moved further than half a voxel
in the step is also marched along its path from the previous position: if the
path meets a forbidden voxel, the vertex stops at the last free sample before
it, at rest, so that a forbidden layer one voxel thick cannot be crossed in one
step. Every moved or held vertex is flagged.

The corrected position depends only on the vertex's own start and predicted
positions, never on its velocity; the explicit step relies on this to compute
the final positions of an edge's vertices in its edge kernel
(``kernels/explicit.py``).

Positions are device positions (relative to the model's origin); the host
transforms the region into those coordinates.
"""

import functools
from typing import NamedTuple

import warp as wp

from .stage import VertexRule

MASK = 1
"""Source bit of :attr:`SkullQuery.sources`: a voxel mask."""
SURFACE = 2
"""Source bit: a closed surface."""
ELLIPSOIDS = 4
"""Source bit: an outer and/or an inner ellipsoid."""

PROJECTION_TRIES = 8
"""Projection attempts of a mask vertex before it is held at its previous position."""
ROUNDING_GUARD = 1.0e-3
"""Voxels [1]: a mask vertex is corrected if it lies this close to the boundary of a forbidden
voxel's nearest-voxel region, so float32 rounding cannot leave it inside in exact arithmetic."""
MAX_PATH_SAMPLES = 64
"""Samples at most along a vertex's path in one step; a vertex that moved further is held."""


@wp.struct
class SkullQuery:
    """What the skull's rules read on the device; the fields of the sources a skull lacks stay unset."""

    margin: float
    """Distance from the forbidden region a corrected vertex is put at [mm]."""
    # Voxel mask:
    forbidden: wp.array3d(dtype=wp.uint8)
    """(I, J, K) forbidden voxels."""
    phi: wp.array3d(dtype=wp.float32)
    """(I + 2, J + 2, K + 2) signed distance to the forbidden region at voxel centres [mm], padded
    by one forbidden voxel; positive in free space."""
    to_index: wp.mat33
    """Device position -> voxel index, linear part [1 / mm]."""
    index_offset: wp.vec3
    """... and offset [1]."""
    gradient_to_world: wp.mat33
    """Index-space gradient of phi -> world gradient [1 / mm]."""
    mask_step_out: float
    """Extra distance past the margin a moved vertex is put at [mm]."""
    sample_spacing: float
    """Step of the march along a vertex's path [mm], under half the smallest voxel side."""
    clear_distance: float
    """Twice the sum of a voxel's sides (at least two diagonals) [mm]: where the sampled phi exceeds the margin by this, the nearest
    voxel is free without looking (phi is 1-Lipschitz, and trilinear sampling is within one
    diagonal of it)."""
    # Closed surface:
    mesh: wp.uint64
    """The surface's ``wp.Mesh`` id."""
    max_distance: float
    """Query range [mm]; a point with no face within it counts as outside."""
    surface_step_out: float
    """Extra distance past the margin a moved vertex is put at [mm]."""
    # Ellipsoids (radii 0: absent):
    outer_center: wp.vec3
    outer_radii: wp.vec3
    inner_center: wp.vec3
    inner_radii: wp.vec3
    # In a batch:
    sources: wp.int32
    """Bit set of the skull's sources (:data:`MASK`, :data:`SURFACE`, :data:`ELLIPSOIDS`); 0: the
    world has no skull. Read only by a batch's rule (:func:`worlds_skull_rule`)."""


# --------------------------------------------------------------------------- voxel masks


@wp.func
def voxel_forbidden(s: SkullQuery, x: wp.vec3):
    """The rule (docs/model.md, *Constraints*): the nearest voxel (index rounded half up) is forbidden or outside the image."""
    q = s.to_index * x + s.index_offset
    i = int(wp.floor(q[0] + 0.5))
    j = int(wp.floor(q[1] + 0.5))
    k = int(wp.floor(q[2] + 0.5))
    if i < 0 or j < 0 or k < 0:
        return True
    if i >= s.forbidden.shape[0] or j >= s.forbidden.shape[1] or k >= s.forbidden.shape[2]:
        return True
    return s.forbidden[i, j, k] != wp.uint8(0)


@wp.func
def voxel_forbidden_near(s: SkullQuery, x: wp.vec3):
    """The rule, made safe against rounding: also forbidden if a forbidden voxel would be the
    nearest after moving x by ROUNDING_GUARD of a voxel along any axis (so that a position this
    accepts is free in exact arithmetic too)."""
    q = s.to_index * x + s.index_offset
    lo = wp.vec3i(
        int(wp.floor(q[0] + 0.5 - ROUNDING_GUARD)), int(wp.floor(q[1] + 0.5 - ROUNDING_GUARD)), int(wp.floor(q[2] + 0.5 - ROUNDING_GUARD))
    )
    hi = wp.vec3i(
        int(wp.floor(q[0] + 0.5 + ROUNDING_GUARD)), int(wp.floor(q[1] + 0.5 + ROUNDING_GUARD)), int(wp.floor(q[2] + 0.5 + ROUNDING_GUARD))
    )
    for i in range(lo[0], hi[0] + 1):
        for j in range(lo[1], hi[1] + 1):
            for k in range(lo[2], hi[2] + 1):
                if i < 0 or j < 0 or k < 0:
                    return True
                if i >= s.forbidden.shape[0] or j >= s.forbidden.shape[1] or k >= s.forbidden.shape[2]:
                    return True
                if s.forbidden[i, j, k] != wp.uint8(0):
                    return True
    return False


@wp.func
def sample_distance(s: SkullQuery, x: wp.vec3):
    """Trilinear phi and its index-space gradient at device position x (clamped to the grid)."""
    phi = s.phi
    q = s.to_index * x + s.index_offset + wp.vec3(1.0, 1.0, 1.0)  # the padding
    n0 = phi.shape[0] - 1
    n1 = phi.shape[1] - 1
    n2 = phi.shape[2] - 1
    c = wp.vec3(
        wp.clamp(q[0], 0.0, float(n0)), wp.clamp(q[1], 0.0, float(n1)), wp.clamp(q[2], 0.0, float(n2))
    )
    i = wp.min(int(wp.floor(c[0])), n0 - 1)
    j = wp.min(int(wp.floor(c[1])), n1 - 1)
    k = wp.min(int(wp.floor(c[2])), n2 - 1)
    fx = c[0] - float(i)
    fy = c[1] - float(j)
    fz = c[2] - float(k)
    p000 = phi[i, j, k]
    p100 = phi[i + 1, j, k]
    p010 = phi[i, j + 1, k]
    p110 = phi[i + 1, j + 1, k]
    p001 = phi[i, j, k + 1]
    p101 = phi[i + 1, j, k + 1]
    p011 = phi[i, j + 1, k + 1]
    p111 = phi[i + 1, j + 1, k + 1]
    # Interpolate along x, then y, then z; the gradient from the same weights.
    a00 = p000 + fx * (p100 - p000)
    a10 = p010 + fx * (p110 - p010)
    a01 = p001 + fx * (p101 - p001)
    a11 = p011 + fx * (p111 - p011)
    b0 = a00 + fy * (a10 - a00)
    b1 = a01 + fy * (a11 - a01)
    value = b0 + fz * (b1 - b0)
    dx0 = (1.0 - fy) * (p100 - p000) + fy * (p110 - p010)
    dx1 = (1.0 - fy) * (p101 - p001) + fy * (p111 - p011)
    grad = wp.vec3(dx0 + fz * (dx1 - dx0), (1.0 - fz) * (a10 - a00) + fz * (a11 - a01), b1 - b0)
    return value, grad


@wp.func
def mask_constrain(s: SkullQuery, start: wp.vec3, end: wp.vec3, v: wp.vec3):
    """(position, velocity, 1 if moved or held else 0) of a vertex that moved from ``start`` to ``end``."""
    p = end
    value, grad = sample_distance(s, p)
    short = wp.length(p - start) < s.sample_spacing
    if value >= s.margin + s.clear_distance and short:
        return p, v, 0  # the common case: far from the region (no voxel lookup needed)
    project = value < s.margin or voxel_forbidden_near(s, p)
    if not project and short:
        return p, v, 0
    n = wp.vec3(0.0)
    if project:
        target = s.margin + s.mask_step_out
        for attempt in range(PROJECTION_TRIES):
            g = s.gradient_to_world * grad
            length = wp.length(g)
            if length > 0.0:
                n = g / length
                p = p + n * ((target - value) / length)
            value, grad = sample_distance(s, p)
            if value >= s.margin and not voxel_forbidden_near(s, p):
                break
            target = target + s.mask_step_out
        if voxel_forbidden_near(s, p):
            return start, wp.vec3(0.0), 1
    # A thin forbidden layer must not be crossed: march from the previous position to the new
    # one in steps under half a voxel, and stop at the last free sample before a forbidden one.
    path = p - start
    samples = int(wp.length(path) / s.sample_spacing)
    if samples > MAX_PATH_SAMPLES:
        return start, wp.vec3(0.0), 1
    for k in range(1, samples + 1):
        q = start + path * (float(k) / float(samples + 1))
        if voxel_forbidden_near(s, q):
            return start + path * (float(k - 1) / float(samples + 1)), wp.vec3(0.0), 1
    if not project:
        return p, v, 0
    vn = wp.dot(v, n)
    if vn < 0.0:
        return p, v - n * vn, 1
    return p, v, 1


# --------------------------------------------------------------------------- closed surfaces


@wp.func
def surface_outside(s: SkullQuery, x: wp.vec3):
    """True outside the closed surface (no face within ``max_distance`` counts as outside)."""
    query = wp.mesh_query_point_sign_winding_number(s.mesh, x, s.max_distance)
    if not query.result:
        return True
    return query.sign > 0.0


@wp.func
def surface_constrain(s: SkullQuery, start: wp.vec3, p: wp.vec3, v: wp.vec3):
    """A vertex outside, or inside but nearer than the margin (plus ``surface_step_out / 2``, a
    guard against rounding), goes to ``margin + surface_step_out`` inside along the direction to
    its closest surface point. Returns (position, velocity, 1 if moved or held else 0)."""
    query = wp.mesh_query_point_sign_winding_number(s.mesh, p, s.max_distance)
    if not query.result:
        return start, wp.vec3(0.0), 1
    closest = wp.mesh_eval_position(s.mesh, query.face, query.u, query.v)
    offset = p - closest
    distance = wp.length(offset)
    if query.sign < 0.0 and distance >= s.margin + 0.5 * s.surface_step_out:
        return p, v, 0
    # Inward unit normal: from the point toward the closest point when outside, away from it when inside.
    n = wp.mesh_eval_face_normal(s.mesh, query.face) * -1.0
    if distance > 0.0:
        n = offset / distance
        if query.sign > 0.0:
            n = -n
    q = closest + n * (s.margin + s.surface_step_out)
    if surface_outside(s, q):
        return start, wp.vec3(0.0), 1
    vn = wp.dot(v, n)
    if vn < 0.0:
        return q, v - n * vn, 1
    return q, v, 1


# --------------------------------------------------------------------------- ellipsoids


@wp.func
def ellipsoid_level(center: wp.vec3, radii: wp.vec3, x: wp.vec3):
    """sum(((x - c) / r)^2): < 1 inside, > 1 outside."""
    q = wp.cw_div(x - center, radii)
    return wp.dot(q, q)


@wp.func
def ellipsoid_normal(center: wp.vec3, radii: wp.vec3, x: wp.vec3):
    """Outward unit normal of the level surface through x."""
    g = wp.cw_div(x - center, wp.cw_mul(radii, radii))
    return wp.normalize(g)


@wp.func
def ellipsoids_forbidden(s: SkullQuery, x: wp.vec3):
    """Outside the outer ellipsoid or inside the inner one (an absent one has radii 0 and is skipped)."""
    if s.outer_radii[0] > 0.0 and ellipsoid_level(s.outer_center, s.outer_radii, x) > 1.0:
        return True
    if s.inner_radii[0] > 0.0 and ellipsoid_level(s.inner_center, s.inner_radii, x) < 1.0:
        return True
    return False


@wp.func
def ellipsoids_constrain(s: SkullQuery, start: wp.vec3, end: wp.vec3, velocity: wp.vec3):
    """Radially about each centre onto the ellipsoid with radii r -/+ margin.

    The outer ellipsoid keeps a vertex inside radii ``outer_radii - margin`` (a vertex beyond, or
    within 1e-6 of it in level, a guard against rounding, is scaled toward the centre onto it,
    1e-5 inside); the inner one keeps it outside radii ``inner_radii + margin``. The removed
    velocity component is along that surface's normal. Returns (position, velocity, 1 if moved
    or held else 0).
    """
    p = end
    v = velocity
    shrunk = s.outer_radii - wp.vec3(s.margin)
    grown = s.inner_radii + wp.vec3(s.margin)
    outer_level = float(0.0)
    inner_level = float(2.0)
    if s.outer_radii[0] > 0.0:
        outer_level = ellipsoid_level(s.outer_center, shrunk, p)
    if s.inner_radii[0] > 0.0:
        inner_level = ellipsoid_level(s.inner_center, grown, p)
    if outer_level <= 1.0 - 1.0e-6 and inner_level >= 1.0 + 1.0e-6:
        return p, v, 0
    if outer_level > 1.0 - 1.0e-6:
        p = s.outer_center + (p - s.outer_center) * ((1.0 - 1.0e-5) / wp.sqrt(outer_level))
        n = ellipsoid_normal(s.outer_center, shrunk, p)
        vn = wp.dot(v, n)
        if vn > 0.0:
            v = v - n * vn
        if s.inner_radii[0] > 0.0:
            inner_level = ellipsoid_level(s.inner_center, grown, p)
    if inner_level < 1.0 + 1.0e-6:
        offset = p - s.inner_center
        if inner_level > 0.0:
            p = s.inner_center + offset * ((1.0 + 1.0e-5) / wp.sqrt(inner_level))
        else:
            p = s.inner_center + wp.vec3(grown[0] * (1.0 + 1.0e-5), 0.0, 0.0)
        n = ellipsoid_normal(s.inner_center, grown, p)
        vn = wp.dot(v, n)
        if vn < 0.0:
            v = v - n * vn
    if ellipsoids_forbidden(s, p):
        return start, wp.vec3(0.0), 1
    return p, v, 1


# --------------------------------------------------------------------------- one skull's rule


@wp.func
def has_source(s: SkullQuery, bit: int, per_world: bool):
    """Whether the rule applies the source ``bit``: always alone (the rule is compiled for the
    skull's own sources), per :attr:`SkullQuery.sources` in a batch (``per_world``)."""
    return not per_world or (s.sources & bit) != 0


@functools.cache
def _constrain(mask: bool, surface: bool, ellipsoids: bool, *, per_world: bool) -> wp.Function:
    """``constrain(s, start, p, v) -> (p, v, flag)`` of the sources compiled in; ``per_world``:
    each world applies only those its own skull has."""
    MASK_ON = mask
    SURFACE_ON = surface
    ELLIPSOIDS_ON = ellipsoids
    PER_WORLD = per_world

    @wp.func
    def constrain(s: SkullQuery, start: wp.vec3, end: wp.vec3, velocity: wp.vec3):
        p = end
        v = velocity
        flag = int(0)
        if wp.static(MASK_ON):
            if has_source(s, wp.static(MASK), wp.static(PER_WORLD)):
                p, v, flag = mask_constrain(s, start, p, v)
        if wp.static(SURFACE_ON):
            if has_source(s, wp.static(SURFACE), wp.static(PER_WORLD)):
                p, v, flag = surface_constrain(s, start, p, v)
        if wp.static(ELLIPSOIDS_ON):
            if has_source(s, wp.static(ELLIPSOIDS), wp.static(PER_WORLD)):
                p, v, moved = ellipsoids_constrain(s, start, p, v)
                flag = flag | moved
        return p, v, flag

    return constrain


class SkullRule(NamedTuple):
    """The functions and kernels of one skull's sources (from :func:`skull_rule`).

    ``constrain(s, start, p, v) -> (p, v, flag)`` corrects one vertex (flag 1: moved or held);
    ``vertex`` is the same as the :class:`~cortexwarp.kernels.stage.VertexRule` the explicit
    step's vertex kernel fuses; ``project`` applies it to every vertex, and ``flag_violations``
    flags the vertices that break the rule (without the margin).
    """

    constrain: wp.Function
    vertex: VertexRule
    project: wp.Kernel
    flag_violations: wp.Kernel


QUERIES = wp.array(dtype=SkullQuery)
"""The argument type of a batch's rule: one :class:`SkullQuery` per world."""


@functools.cache
def _vertex_rule(constrain: wp.Function, per_world: bool) -> VertexRule:
    """``constrain`` as a :class:`~cortexwarp.kernels.stage.VertexRule`: of one skull's query, or
    (``per_world``) of the vertex's world's query in a batch."""
    CONSTRAIN = constrain
    if per_world:

        @wp.func
        def constrain_world(s: QUERIES, w: int, start: wp.vec3, end: wp.vec3, v: wp.vec3):
            return wp.static(CONSTRAIN)(s[w], start, end, v)

        return VertexRule(QUERIES, constrain_world)

    @wp.func
    def constrain_vertex(s: SkullQuery, w: int, start: wp.vec3, end: wp.vec3, v: wp.vec3):
        return wp.static(CONSTRAIN)(s, start, end, v)

    return VertexRule(SkullQuery, constrain_vertex)


@functools.cache
def skull_rule(source: str, ellipsoids: bool) -> SkullRule:
    """The rule of a skull with ``source`` (``"mask"``, ``"surface"`` or ``"none"``) and, with
    ``ellipsoids``, an outer and/or inner ellipsoid applied after it. Only those sources' code
    is compiled."""
    MASK = source == "mask"
    SURFACE = source == "surface"
    ELLIPSOIDS = ellipsoids
    constrain = _constrain(MASK, SURFACE, ELLIPSOIDS, per_world=False)

    @wp.func
    def forbidden(s: SkullQuery, x: wp.vec3):
        bad = False
        if wp.static(MASK):
            bad = voxel_forbidden(s, x)
        if wp.static(SURFACE):
            bad = surface_outside(s, x)
        if wp.static(ELLIPSOIDS):
            bad = bad or ellipsoids_forbidden(s, x)
        return bad

    @wp.kernel(enable_backward=False, module="unique")
    def project_skull(
        # Model:
        skull: SkullQuery,
        # State in:
        x_prev: wp.array(dtype=wp.vec3),
        # State in and out:
        x: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        # Out:
        constrained: wp.array(dtype=wp.int32),
        moved: wp.array(dtype=wp.int32),
    ):
        """Correct every vertex of ``x`` that breaks the rule (and its velocity); flag it in
        ``constrained`` and ``moved``."""
        i = wp.tid()
        p, vel, flag = constrain(skull, x_prev[i], x[i], v[i])
        if flag != 0:
            x[i] = p
            v[i] = vel
            constrained[i] = 1
            moved[i] = 1

    @wp.kernel(enable_backward=False, module="unique")
    def flag_skull_violations(
        # Model:
        skull: SkullQuery,
        # State in:
        x: wp.array(dtype=wp.vec3),
        # Out:
        forbidden_out: wp.array(dtype=wp.int32),
    ):
        """``forbidden_out[i] = 1`` for vertices that break the rule (others left as they are)."""
        i = wp.tid()
        if forbidden(skull, x[i]):
            forbidden_out[i] = 1

    return SkullRule(constrain, _vertex_rule(constrain, False), project_skull, flag_skull_violations)


@functools.cache
def worlds_skull_rule(mask: bool, surface: bool, ellipsoids: bool) -> SkullRule:
    """The rule of a batch whose worlds' skulls have these sources between them, for the fused
    explicit step: each world applies the sources of its own skull (:attr:`SkullQuery.sources`),
    in the order and with the arithmetic of :func:`skull_rule`, and a world without a skull none.
    ``project`` and ``flag_violations`` are None: each world checks its forbidden vertices with
    its own skull's rule."""
    constrain = _constrain(mask, surface, ellipsoids, per_world=True)
    return SkullRule(constrain, _vertex_rule(constrain, True), None, None)
