"""The rest-state update (docs/model.md, *Growth and plasticity*): logistic growth of the
triangles' rest areas (exact solution per step), growth of the rest lengths, and plasticity."""

import functools

import warp as wp

from .springs import relax


@wp.func
def logistic_area(area: float, growth_rate: float, carrying_capacity: float, dt: float):
    """A <- k / (1 + (k / A - 1) exp(-m dt))  [mm^2]; m [1 / time], k [mm^2]."""
    return carrying_capacity / (1.0 + (carrying_capacity / area - 1.0) * wp.exp(-growth_rate * dt))


@wp.func
def grow_edge_triangles(
    e: int,
    edge_triangles: wp.array(dtype=wp.vec2i),
    edge_owns: wp.array(dtype=wp.int32),
    growth_rate: wp.array(dtype=wp.float32),
    carrying_capacity: wp.array(dtype=wp.float32),
    rest_area: wp.array(dtype=wp.float32),
    rest_area_out: wp.array(dtype=wp.float32),
    dt: float,
):
    """Grow the rest areas of edge e's triangles; return the edge's length scale s_e = sqrt(mean g_t).

    g_t = A_t(new) / A_t(old). The new area of a triangle is written by the one edge that owns it
    (bit s of ``edge_owns[e]`` for ``edge_triangles[e, s]``), so every triangle is written once.
    """
    tri = edge_triangles[e]
    owns = edge_owns[e]
    a0 = rest_area[tri[0]]
    a0_new = logistic_area(a0, growth_rate[tri[0]], carrying_capacity[tri[0]], dt)
    if (owns & 1) != 0:
        rest_area_out[tri[0]] = a0_new
    a1 = float(1.0)
    a1_new = float(1.0)
    if tri[1] >= 0:
        a1 = rest_area[tri[1]]
        a1_new = logistic_area(a1, growth_rate[tri[1]], carrying_capacity[tri[1]], dt)
        if (owns & 2) != 0:
            rest_area_out[tri[1]] = a1_new
    return length_scale(a0, a0_new, a1, a1_new, tri[1] >= 0)


@wp.func
def length_scale(a0: float, a0_new: float, a1: float, a1_new: float, two: bool):
    """s_e = sqrt(mean g_t) of an edge with one or ``two`` triangles, g_t = A_t(new) / A_t(old)."""
    g = a0_new / a0
    if two:
        g = 0.5 * (g + a1_new / a1)
    return wp.sqrt(g)


@wp.func
def grown_length_scale(
    e: int,
    edge_triangles: wp.array(dtype=wp.vec2i),
    rest_area: wp.array(dtype=wp.float32),
    rest_area_out: wp.array(dtype=wp.float32),
):
    """s_e of edge e once :func:`grow_edge_triangles` has written this step's rest areas (the same value it returned)."""
    tri = edge_triangles[e]
    a1 = float(1.0)
    a1_new = float(1.0)
    if tri[1] >= 0:
        a1 = rest_area[tri[1]]
        a1_new = rest_area_out[tri[1]]
    return length_scale(rest_area[tri[0]], rest_area_out[tri[0]], a1, a1_new, tri[1] >= 0)


@functools.cache
def rest_update_kernel(terms) -> wp.Kernel:
    """Rest-state update (growth, rest-length growth, plasticity) at the positions after the step.

    ``terms``: the step's :class:`~cortexwarp.kernels.explicit.StepTerms`. Used where the
    positions after the step are not the ones the springs were evaluated at (implicit
    steps, constrained steps); the plain explicit step fuses it into its edge kernel.
    """
    GROWTH = terms.growth
    EL_PLASTIC = terms.elastic_plasticity
    BEND_PLASTIC = terms.bending_plasticity
    L_CHANGES = terms.rest_length_changes
    B_CHANGES = terms.bending_rest_length_changes

    @wp.kernel(enable_backward=False, module="unique")
    def rest_update(
        # Model:
        edges: wp.array(dtype=wp.vec2i),
        flaps: wp.array(dtype=wp.vec2i),
        edge_triangles: wp.array(dtype=wp.vec2i),
        edge_owns: wp.array(dtype=wp.int32),
        growth_rate: wp.array(dtype=wp.float32),
        carrying_capacity: wp.array(dtype=wp.float32),
        elastic_decay: float,
        bending_decay: float,
        dt: float,
        # State in:
        x: wp.array(dtype=wp.vec3),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        rest_area: wp.array(dtype=wp.float32),
        # State out:
        rest_length_out: wp.array(dtype=wp.float32),
        bending_rest_length_out: wp.array(dtype=wp.float32),
        rest_area_out: wp.array(dtype=wp.float32),
    ):
        e = wp.tid()
        scale = float(1.0)
        if wp.static(GROWTH):
            scale = grow_edge_triangles(
                e, edge_triangles, edge_owns, growth_rate, carrying_capacity, rest_area, rest_area_out, dt
            )
        if wp.static(L_CHANGES):
            ij = edges[e]
            rest = scale * rest_length[e]
            if wp.static(EL_PLASTIC):
                rest = relax(rest, wp.length(x[ij[0]] - x[ij[1]]), elastic_decay)
            rest_length_out[e] = rest
        if wp.static(B_CHANGES):
            pq = flaps[e]
            if pq[0] >= 0:
                rest = scale * bending_rest_length[e]
                if wp.static(BEND_PLASTIC):
                    rest = relax(rest, wp.length(x[pq[0]] - x[pq[1]]), bending_decay)
                bending_rest_length_out[e] = rest

    return rest_update


@functools.cache
def rest_refresh_kernel(terms) -> wp.Kernel:
    """Redo the plastic rest-length update of the edges and flaps with a vertex flagged in
    ``moved``, at the final positions ``x``; one thread per edge (its spring and its flap).

    For a step whose rest state was updated before its constraints moved vertices (the explicit
    step, whose edge kernel updates it, followed by a constraint that moves vertices after the
    vertex kernel): only the lengths of those vertices' edges and flaps have changed. Growth and
    the rest areas do not depend on positions and are left as they are. ``terms``: the step's
    :class:`~cortexwarp.kernels.explicit.StepTerms`.
    """
    GROWTH = terms.growth
    EL_PLASTIC = terms.rest_length_changes and terms.elastic_plasticity
    BEND_PLASTIC = terms.bending_rest_length_changes and terms.bending_plasticity

    @wp.kernel(enable_backward=False, module="unique")
    def rest_refresh(
        # Model:
        edges: wp.array(dtype=wp.vec2i),
        flaps: wp.array(dtype=wp.vec2i),
        edge_triangles: wp.array(dtype=wp.vec2i),
        elastic_decay: float,
        bending_decay: float,
        # State in:
        x: wp.array(dtype=wp.vec3),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        rest_area: wp.array(dtype=wp.float32),
        rest_area_out: wp.array(dtype=wp.float32),
        moved: wp.array(dtype=wp.int32),
        # State out:
        rest_length_out: wp.array(dtype=wp.float32),
        bending_rest_length_out: wp.array(dtype=wp.float32),
    ):
        e = wp.tid()
        ij = edges[e]
        pq = flaps[e]
        spring = False
        flap = False
        if wp.static(EL_PLASTIC):
            spring = moved[ij[0]] != 0 or moved[ij[1]] != 0
        if wp.static(BEND_PLASTIC):
            if pq[0] >= 0:
                flap = moved[pq[0]] != 0 or moved[pq[1]] != 0
        if not spring and not flap:
            return
        scale = float(1.0)
        if wp.static(GROWTH):
            scale = grown_length_scale(e, edge_triangles, rest_area, rest_area_out)
        if spring:
            rest_length_out[e] = relax(scale * rest_length[e], wp.length(x[ij[0]] - x[ij[1]]), elastic_decay)
        if flap:
            bending_rest_length_out[e] = relax(scale * bending_rest_length[e], wp.length(x[pq[0]] - x[pq[1]]), bending_decay)

    return rest_refresh
