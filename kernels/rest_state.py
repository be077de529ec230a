"""The per-edge rest-state update (docs/model.md, *Growth and plasticity*): growth of the edge's
triangles and rest lengths (``growth.py``), then plastic relaxation of its rest lengths
(``plasticity.py``), at the positions after the step."""

import functools

import warp as wp

from . import worlds as W
from .growth import grow_edge_triangles, grown_length_scale
from .plasticity import relax
from .worlds import ModelArrays, params_arg, world_has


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
