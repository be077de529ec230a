"""The per-edge rest-state update (docs/model.md, *Growth and plasticity*): growth of the edge's
triangles and rest lengths (``growth.py``), then plastic relaxation of its rest lengths
(``plasticity.py``), at the positions after the step."""

import functools

import warp as wp

from .growth import grow_edge_triangles, grown_length_scale
from .plasticity import relax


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
