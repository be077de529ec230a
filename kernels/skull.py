"""The skull and tissue constraint: keep every vertex out of the forbidden region.

Three kinds of forbidden region, each with its own kernel:

- a voxel mask (:func:`project_mask`): a vertex is forbidden iff the voxel
  nearest to it (rounded index) is forbidden or lies outside the image. The
  projection follows a signed distance field phi [mm] (positive in free space),
  sampled trilinearly on a grid padded by one forbidden voxel all round;
- a closed surface, forbidden outside (:func:`project_surface`): the sign and
  the closest point come from Warp's mesh BVH query;
- ellipsoids (:func:`project_ellipsoids`): an outer one, forbidden outside, and
  an inner one, forbidden inside (either may be absent).

Each kernel takes the positions after the integrator's step, and for a vertex
that is forbidden, or closer to the region than the margin, moves it back to
the free side along the region's normal n (the gradient of phi, the direction
to the closest surface point, the ellipsoid's normal) and removes the
velocity component into the wall, v <- v - min(v . n, 0) n. If the moved
position still breaks the rule (a projection can fail at a concave corner of
a mask), the vertex goes back to its position at the start of the step, which
was valid, with zero velocity. For a mask, a vertex that moved further than
half a voxel in the step is also marched along its path from the previous
position: if the path meets a forbidden voxel, the vertex stops at the last
free sample before it, at rest, so that a forbidden layer one voxel thick
cannot be crossed in one step. Every moved or held vertex is flagged in
``constrained``.

Positions are device positions (relative to the model's origin); the host
transforms the region into those coordinates.
"""

import warp as wp

PROJECTION_TRIES = 8
"""Projection attempts of a mask vertex before it is held at its previous position."""
ROUNDING_GUARD = 1.0e-3
"""Voxels [1]: a mask vertex is corrected if it lies this close to the boundary of a forbidden
voxel's nearest-voxel region, so float32 rounding cannot leave it inside in exact arithmetic."""
MAX_PATH_SAMPLES = 64
"""Samples at most along a vertex's path in one step; a vertex that moved further is held."""


# --------------------------------------------------------------------------- voxel masks


@wp.func
def voxel_forbidden(
    forbidden: wp.array3d(dtype=wp.uint8), to_index: wp.mat33, index_offset: wp.vec3, x: wp.vec3
):
    """The spec's rule: the nearest voxel (index rounded half up) is forbidden or outside the image."""
    q = to_index * x + index_offset
    i = int(wp.floor(q[0] + 0.5))
    j = int(wp.floor(q[1] + 0.5))
    k = int(wp.floor(q[2] + 0.5))
    if i < 0 or j < 0 or k < 0:
        return True
    if i >= forbidden.shape[0] or j >= forbidden.shape[1] or k >= forbidden.shape[2]:
        return True
    return forbidden[i, j, k] != wp.uint8(0)


@wp.func
def voxel_forbidden_near(
    forbidden: wp.array3d(dtype=wp.uint8), to_index: wp.mat33, index_offset: wp.vec3, x: wp.vec3
):
    """The rule, made safe against rounding: also forbidden if a forbidden voxel would be the
    nearest after moving x by ROUNDING_GUARD of a voxel along any axis (so that a position this
    kernel accepts is free in exact arithmetic too)."""
    q = to_index * x + index_offset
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
                if i >= forbidden.shape[0] or j >= forbidden.shape[1] or k >= forbidden.shape[2]:
                    return True
                if forbidden[i, j, k] != wp.uint8(0):
                    return True
    return False


@wp.func
def sample_distance(phi: wp.array3d(dtype=wp.float32), q: wp.vec3):
    """Trilinear phi and its index-space gradient at padded index coordinates q (clamped to the grid)."""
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


@wp.kernel(enable_backward=False, module="unique")
def project_mask(
    # Model:
    forbidden: wp.array3d(dtype=wp.uint8),
    phi: wp.array3d(dtype=wp.float32),
    to_index: wp.mat33,
    index_offset: wp.vec3,
    gradient_to_world: wp.mat33,
    margin: float,
    step_out: float,
    sample_spacing: float,
    # State in:
    x_prev: wp.array(dtype=wp.vec3),
    # State in and out:
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    # Out:
    constrained: wp.array(dtype=wp.int32),
):
    """Mask projection; ``step_out`` [mm] is the extra distance past the margin a moved vertex is
    put at; ``sample_spacing`` [mm] (under half the smallest voxel side) the step of the march
    along a corrected vertex's path that keeps it from crossing a thin forbidden layer."""
    i = wp.tid()
    p = x[i]
    start = x_prev[i]
    pad = wp.vec3(1.0, 1.0, 1.0)
    value, grad = sample_distance(phi, to_index * p + index_offset + pad)
    project = value < margin or voxel_forbidden_near(forbidden, to_index, index_offset, p)
    if not project and wp.length(p - start) < sample_spacing:
        return
    n = wp.vec3(0.0)
    if project:
        constrained[i] = 1
        target = margin + step_out
        for attempt in range(PROJECTION_TRIES):
            g = gradient_to_world * grad
            length = wp.length(g)
            if length > 0.0:
                n = g / length
                p = p + n * ((target - value) / length)
            value, grad = sample_distance(phi, to_index * p + index_offset + pad)
            if value >= margin and not voxel_forbidden_near(forbidden, to_index, index_offset, p):
                break
            target = target + step_out
        if voxel_forbidden_near(forbidden, to_index, index_offset, p):
            x[i] = start
            v[i] = wp.vec3(0.0)
            return
    # A thin forbidden layer must not be crossed: march from the previous position to the new
    # one in steps under half a voxel, and stop at the last free sample before a forbidden one.
    path = p - start
    samples = int(wp.length(path) / sample_spacing)
    if samples > MAX_PATH_SAMPLES:
        constrained[i] = 1
        x[i] = start
        v[i] = wp.vec3(0.0)
        return
    for s in range(1, samples + 1):
        q = start + path * (float(s) / float(samples + 1))
        if voxel_forbidden_near(forbidden, to_index, index_offset, q):
            constrained[i] = 1
            x[i] = start + path * (float(s - 1) / float(samples + 1))
            v[i] = wp.vec3(0.0)
            return
    if project:
        x[i] = p
        vi = v[i]
        vn = wp.dot(vi, n)
        if vn < 0.0:
            v[i] = vi - n * vn


@wp.kernel(enable_backward=False, module="unique")
def flag_mask_violations(
    # Model:
    forbidden: wp.array3d(dtype=wp.uint8),
    to_index: wp.mat33,
    index_offset: wp.vec3,
    # State in:
    x: wp.array(dtype=wp.vec3),
    # Out:
    forbidden_out: wp.array(dtype=wp.int32),
):
    """``forbidden_out[i] = 1`` for vertices in forbidden voxels or outside the image (others left as they are)."""
    i = wp.tid()
    if voxel_forbidden(forbidden, to_index, index_offset, x[i]):
        forbidden_out[i] = 1


# --------------------------------------------------------------------------- closed surfaces


@wp.func
def surface_outside(mesh: wp.uint64, x: wp.vec3, max_distance: float):
    """True outside the closed surface (no face within ``max_distance`` counts as outside)."""
    query = wp.mesh_query_point_sign_winding_number(mesh, x, max_distance)
    if not query.result:
        return True
    return query.sign > 0.0


@wp.kernel(enable_backward=False, module="unique")
def project_surface(
    # Model:
    mesh: wp.uint64,
    max_distance: float,
    margin: float,
    step_out: float,
    # State in:
    x_prev: wp.array(dtype=wp.vec3),
    # State in and out:
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    # Out:
    constrained: wp.array(dtype=wp.int32),
):
    """Closed-surface projection: a vertex outside, or inside but nearer than the margin (plus
    ``step_out / 2``, a guard against rounding), goes to ``margin + step_out`` inside along the
    direction to its closest surface point."""
    i = wp.tid()
    p = x[i]
    query = wp.mesh_query_point_sign_winding_number(mesh, p, max_distance)
    if not query.result:
        constrained[i] = 1
        x[i] = x_prev[i]
        v[i] = wp.vec3(0.0)
        return
    closest = wp.mesh_eval_position(mesh, query.face, query.u, query.v)
    offset = p - closest
    distance = wp.length(offset)
    if query.sign < 0.0 and distance >= margin + 0.5 * step_out:
        return
    constrained[i] = 1
    # Inward unit normal: from the point toward the closest point when outside, away from it when inside.
    n = wp.mesh_eval_face_normal(mesh, query.face) * -1.0
    if distance > 0.0:
        n = offset / distance
        if query.sign > 0.0:
            n = -n
    p = closest + n * (margin + step_out)
    if surface_outside(mesh, p, max_distance):
        x[i] = x_prev[i]
        v[i] = wp.vec3(0.0)
        return
    x[i] = p
    vi = v[i]
    vn = wp.dot(vi, n)
    if vn < 0.0:
        v[i] = vi - n * vn


@wp.kernel(enable_backward=False, module="unique")
def flag_surface_violations(
    # Model:
    mesh: wp.uint64,
    max_distance: float,
    # State in:
    x: wp.array(dtype=wp.vec3),
    # Out:
    forbidden_out: wp.array(dtype=wp.int32),
):
    """``forbidden_out[i] = 1`` for vertices outside the closed surface (others left as they are)."""
    i = wp.tid()
    if surface_outside(mesh, x[i], max_distance):
        forbidden_out[i] = 1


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
def ellipsoid_forbidden(
    outer_center: wp.vec3, outer_radii: wp.vec3, inner_center: wp.vec3, inner_radii: wp.vec3, x: wp.vec3
):
    """Outside the outer ellipsoid or inside the inner one (an absent one has radii 0 and is skipped)."""
    if outer_radii[0] > 0.0 and ellipsoid_level(outer_center, outer_radii, x) > 1.0:
        return True
    if inner_radii[0] > 0.0 and ellipsoid_level(inner_center, inner_radii, x) < 1.0:
        return True
    return False


@wp.kernel(enable_backward=False, module="unique")
def project_ellipsoids(
    # Model:
    outer_center: wp.vec3,
    outer_radii: wp.vec3,
    inner_center: wp.vec3,
    inner_radii: wp.vec3,
    margin: float,
    # State in:
    x_prev: wp.array(dtype=wp.vec3),
    # State in and out:
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    # Out:
    constrained: wp.array(dtype=wp.int32),
):
    """Ellipsoid projection, radially about each centre onto the ellipsoid with radii r -/+ margin.

    The outer ellipsoid keeps a vertex inside radii ``outer_radii - margin`` (a vertex beyond, or
    within 1e-6 of it in level, a guard against rounding, is scaled toward the centre onto it,
    1e-5 inside); the inner one keeps it outside radii ``inner_radii + margin``. The removed
    velocity component is along that surface's normal.
    """
    i = wp.tid()
    p = x[i]
    shrunk = outer_radii - wp.vec3(margin)
    grown = inner_radii + wp.vec3(margin)
    outer_level = float(0.0)
    inner_level = float(2.0)
    if outer_radii[0] > 0.0:
        outer_level = ellipsoid_level(outer_center, shrunk, p)
    if inner_radii[0] > 0.0:
        inner_level = ellipsoid_level(inner_center, grown, p)
    if outer_level <= 1.0 - 1.0e-6 and inner_level >= 1.0 + 1.0e-6:
        return  # the common case reads nothing but x
    vi = v[i]
    if outer_level > 1.0 - 1.0e-6:
        p = outer_center + (p - outer_center) * ((1.0 - 1.0e-5) / wp.sqrt(outer_level))
        n = ellipsoid_normal(outer_center, shrunk, p)
        vn = wp.dot(vi, n)
        if vn > 0.0:
            vi = vi - n * vn
        if inner_radii[0] > 0.0:
            inner_level = ellipsoid_level(inner_center, grown, p)
    if inner_level < 1.0 + 1.0e-6:
        offset = p - inner_center
        if inner_level > 0.0:
            p = inner_center + offset * ((1.0 + 1.0e-5) / wp.sqrt(inner_level))
        else:
            p = inner_center + wp.vec3(grown[0] * (1.0 + 1.0e-5), 0.0, 0.0)
        n = ellipsoid_normal(inner_center, grown, p)
        vn = wp.dot(vi, n)
        if vn < 0.0:
            vi = vi - n * vn
    constrained[i] = 1
    if ellipsoid_forbidden(outer_center, outer_radii, inner_center, inner_radii, p):
        x[i] = x_prev[i]
        v[i] = wp.vec3(0.0)
        return
    x[i] = p
    v[i] = vi


@wp.kernel(enable_backward=False, module="unique")
def flag_ellipsoid_violations(
    # Model:
    outer_center: wp.vec3,
    outer_radii: wp.vec3,
    inner_center: wp.vec3,
    inner_radii: wp.vec3,
    # State in:
    x: wp.array(dtype=wp.vec3),
    # Out:
    forbidden_out: wp.array(dtype=wp.int32),
):
    """``forbidden_out[i] = 1`` for vertices outside the outer or inside the inner ellipsoid (others left as they are)."""
    i = wp.tid()
    if ellipsoid_forbidden(outer_center, outer_radii, inner_center, inner_radii, x[i]):
        forbidden_out[i] = 1
