"""The rest-state update (docs/model.md, *Growth and plasticity*): logistic growth of the
triangles' rest areas (exact solution per step), growth of the rest lengths, and plasticity."""

import functools

import warp as wp

from . import worlds as W
from .springs import relax
from .worlds import ModelArrays, params_arg, world_has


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


@wp.func
def copy_rest_state(
    e: int,
    edge_triangles: wp.array(dtype=wp.vec2i),
    edge_owns: wp.array(dtype=wp.int32),
    areas: bool,
    lengths: bool,
    bending_lengths: bool,
    rest_length: wp.array(dtype=wp.float32),
    bending_rest_length: wp.array(dtype=wp.float32),
    rest_area: wp.array(dtype=wp.float32),
    rest_length_out: wp.array(dtype=wp.float32),
    bending_rest_length_out: wp.array(dtype=wp.float32),
    rest_area_out: wp.array(dtype=wp.float32),
):
    """Edge e's part of a stopped world's rest state, copied unchanged to the output state
    (the fields the step writes: ``areas``, ``lengths``, ``bending_lengths``)."""
    if areas:
        tri = edge_triangles[e]
        owns = edge_owns[e]
        if (owns & 1) != 0:
            rest_area_out[tri[0]] = rest_area[tri[0]]
        if (owns & 2) != 0:
            rest_area_out[tri[1]] = rest_area[tri[1]]
    if lengths:
        rest_length_out[e] = rest_length[e]
    if bending_lengths:
        bending_rest_length_out[e] = bending_rest_length[e]


@functools.cache
def rest_update_kernel(terms, *, batched: bool = False) -> wp.Kernel:
    """Rest-state update (growth, rest-length growth, plasticity) at the positions after the step.

    ``terms``: the step's :class:`~cortexwarp.kernels.explicit.StepTerms`. Used where the
    positions after the step are not the ones the springs were evaluated at (implicit
    steps, constrained steps); the plain explicit step fuses it into its edge kernel.
    ``batched``: ``params`` is one :class:`~cortexwarp.kernels.worlds.WorldParams` per world,
    found through ``edge_world``; a world without a term the batch has skips it, and a world
    that is not stepped copies its rest state unchanged.
    """
    GROWTH = terms.growth
    EL_PLASTIC = terms.elastic_plasticity
    BEND_PLASTIC = terms.bending_plasticity
    L_CHANGES = terms.rest_length_changes
    B_CHANGES = terms.bending_rest_length_changes
    MIXED = terms.mixed
    BATCHED = batched
    ParamsArg = params_arg(batched)

    @wp.kernel(enable_backward=False, module="unique")
    def rest_update(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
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
        if wp.static(BATCHED):
            p = params[model.edge_world[e]]
            if p.active == 0:
                copy_rest_state(
                    e, model.edge_triangles, model.edge_owns, wp.static(GROWTH), wp.static(L_CHANGES), wp.static(B_CHANGES),
                    rest_length, bending_rest_length, rest_area, rest_length_out, bending_rest_length_out, rest_area_out,
                )
                return
        else:
            p = params
        scale = float(1.0)
        if wp.static(GROWTH):
            if world_has(p, wp.static(W.GROWTH), wp.static(MIXED)):
                scale = grow_edge_triangles(
                    e, model.edge_triangles, model.edge_owns, model.growth_rate, model.carrying_capacity, rest_area, rest_area_out, p.dt
                )
        if wp.static(L_CHANGES):
            if world_has(p, wp.static(W.REST_LENGTH_CHANGES), wp.static(MIXED)):
                ij = model.edges[e]
                rest = scale * rest_length[e]
                if wp.static(EL_PLASTIC):
                    if world_has(p, wp.static(W.ELASTIC_PLASTICITY), wp.static(MIXED)):
                        rest = relax(rest, wp.length(x[ij[0]] - x[ij[1]]), p.elastic_decay)
                rest_length_out[e] = rest
        if wp.static(B_CHANGES):
            if world_has(p, wp.static(W.BENDING_REST_LENGTH_CHANGES), wp.static(MIXED)):
                pq = model.flaps[e]
                if pq[0] >= 0:
                    rest = scale * bending_rest_length[e]
                    if wp.static(BEND_PLASTIC):
                        if world_has(p, wp.static(W.BENDING_PLASTICITY), wp.static(MIXED)):
                            rest = relax(rest, wp.length(x[pq[0]] - x[pq[1]]), p.bending_decay)
                    bending_rest_length_out[e] = rest

    return rest_update


@functools.cache
def rest_refresh_kernel(terms, *, skull: bool = False) -> wp.Kernel:
    """Redo the plastic rest-length update of the edges and flaps with a vertex flagged in
    ``put_back`` (or, with ``skull``, in ``skull_moved``), at the final positions ``x``; one
    thread per edge (its spring and its flap).

    For a step whose rest state was updated before a constraint moved vertices (the
    self-intersection rule after the explicit step, and the skull's rule inside it): only the
    lengths of those vertices' edges and flaps have changed. Growth and the rest areas do not
    depend on positions and are left as they are. ``terms``: the step's
    :class:`~cortexwarp.kernels.explicit.StepTerms`.
    """
    SKULL = skull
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
        put_back: wp.array(dtype=wp.int32),
        skull_moved: wp.array(dtype=wp.int32),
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
            spring = put_back[ij[0]] != 0 or put_back[ij[1]] != 0
            if wp.static(SKULL):
                spring = spring or skull_moved[ij[0]] != 0 or skull_moved[ij[1]] != 0
        if wp.static(BEND_PLASTIC):
            if pq[0] >= 0:
                flap = put_back[pq[0]] != 0 or put_back[pq[1]] != 0
                if wp.static(SKULL):
                    flap = flap or skull_moved[pq[0]] != 0 or skull_moved[pq[1]] != 0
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
