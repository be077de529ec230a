"""The per-edge rest-state update (docs/model.md, *Growth and plasticity*): growth of the edge's
triangles and rest lengths (``growth.py``), then plastic relaxation of its rest lengths
(``plasticity.py``), at the lengths after the step.

:func:`update_func` is that update as one ``wp.func``, compiled for a step's terms. The
explicit step's edge kernel (``explicit.py``) calls it with the lengths its springs were
evaluated at; :func:`refresh_kernel` calls it at the final positions, for every edge (steps
whose positions change after the springs were evaluated: implicit steps, constrained steps)
or, to redo the plasticity around vertices a constraint moved after the update, for the
springs and flaps of those vertices only; the explicit vertex kernel calls it there too for
the vertices the skull moved, and the differentiable step (``adjoint.py``) for every edge.
"""

import functools

import warp as wp

from . import worlds as W
from .growth import grow_edge_triangles, grown_length_scale
from .plasticity import relax
from .worlds import ModelArrays, WorldParams, params_arg, world_has


@functools.cache
def update_func(terms, *, refresh: bool = False, whole: bool = False):
    """The rest-state update of one edge for ``terms`` (the step's
    :class:`~cortexwarp.kernels.explicit.StepTerms`), as a ``wp.func``::

        update(e, edge_triangles, edge_owns, growth_rate, carrying_capacity, p,
               spring, length, rest, flap, bending_length, bending_rest,
               rest_area, rest_length_out, bending_rest_length_out, rest_area_out)

    Growth first: the edge's triangles grow (each new rest area written by the edge that owns
    it) and give the length scale s_e; then each rest length that changes, of the spring
    (``spring``: the edge's spring is updated; ``rest``: its rest length L_e, ``length``: its
    length after the step) and of the flap (``flap``, ``bending_rest``, ``bending_length``),
    is scaled by s_e and relaxed toward its length. ``p``: the world's
    :class:`~cortexwarp.kernels.worlds.WorldParams` (dt, the decays, which terms it has).
    A term the step does not have is not compiled; in a batch a world without a term skips it.
    A length is read only where its rest length relaxes.

    ``refresh``: redo, after an update of this step, only the plastic relaxation (the rest
    areas are grown already and s_e is read back from them; a rest length that does not relax
    is left as the update wrote it). ``whole``: write every output entry, a term that is off
    copying its input (``spring`` and ``flap`` are then the edge's own: every edge has a
    spring, an interior edge a flap), so that each state of a differentiated run is whole.
    """
    GROWTH = terms.growth
    EL_PLASTIC = terms.elastic_plasticity
    BEND_PLASTIC = terms.bending_plasticity
    L_CHANGES = terms.rest_length_changes and (EL_PLASTIC or not refresh)
    B_CHANGES = terms.bending_rest_length_changes and (BEND_PLASTIC or not refresh)
    MIXED = terms.mixed
    REFRESH = refresh
    WHOLE = whole

    @wp.func
    def update_rest_state(
        e: int,
        # Model:
        edge_triangles: wp.array(dtype=wp.vec2i),
        edge_owns: wp.array(dtype=wp.int32),
        growth_rate: wp.array(dtype=wp.float32),
        carrying_capacity: wp.array(dtype=wp.float32),
        p: WorldParams,
        # The edge's spring and flap after the step:
        spring: bool,
        length: float,
        rest: float,
        flap: bool,
        bending_length: float,
        bending_rest: float,
        # State in:
        rest_area: wp.array(dtype=wp.float32),
        # State out:
        rest_length_out: wp.array(dtype=wp.float32),
        bending_rest_length_out: wp.array(dtype=wp.float32),
        rest_area_out: wp.array(dtype=wp.float32),
    ):
        scale = float(1.0)
        if wp.static(GROWTH):
            if world_has(p, wp.static(W.GROWTH), wp.static(MIXED)):
                if wp.static(REFRESH):
                    scale = grown_length_scale(e, edge_triangles, rest_area, rest_area_out)
                else:
                    scale = grow_edge_triangles(
                        e, edge_triangles, edge_owns, growth_rate, carrying_capacity, rest_area, rest_area_out, p.dt
                    )
        elif wp.static(WHOLE):
            copy_rest_areas(e, edge_triangles, edge_owns, rest_area, rest_area_out)
        new_rest = rest
        if wp.static(L_CHANGES):
            if spring and world_has(p, wp.static(W.REST_LENGTH_CHANGES), wp.static(MIXED)):
                new_rest = scale * rest
                relaxes = False
                if wp.static(EL_PLASTIC):
                    relaxes = world_has(p, wp.static(W.ELASTIC_PLASTICITY), wp.static(MIXED))
                    if relaxes:
                        new_rest = relax(new_rest, length, p.elastic_decay)
                if wp.static(not WHOLE):
                    if relaxes or not wp.static(REFRESH):
                        rest_length_out[e] = new_rest
        if wp.static(WHOLE):
            rest_length_out[e] = new_rest
        new_bend = bending_rest
        if wp.static(B_CHANGES):
            if flap and world_has(p, wp.static(W.BENDING_REST_LENGTH_CHANGES), wp.static(MIXED)):
                new_bend = scale * bending_rest
                relaxes = False
                if wp.static(BEND_PLASTIC):
                    relaxes = world_has(p, wp.static(W.BENDING_PLASTICITY), wp.static(MIXED))
                    if relaxes:
                        new_bend = relax(new_bend, bending_length, p.bending_decay)
                if wp.static(not WHOLE):
                    if relaxes or not wp.static(REFRESH):
                        bending_rest_length_out[e] = new_bend
        if wp.static(WHOLE):
            bending_rest_length_out[e] = new_bend

    return update_rest_state


@wp.func
def copy_rest_areas(
    e: int,
    edge_triangles: wp.array(dtype=wp.vec2i),
    edge_owns: wp.array(dtype=wp.int32),
    rest_area: wp.array(dtype=wp.float32),
    rest_area_out: wp.array(dtype=wp.float32),
):
    """The rest areas of the triangles edge e owns, copied unchanged to the output state."""
    tri = edge_triangles[e]
    owns = edge_owns[e]
    if (owns & 1) != 0:
        rest_area_out[tri[0]] = rest_area[tri[0]]
    if (owns & 2) != 0:
        rest_area_out[tri[1]] = rest_area[tri[1]]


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
        copy_rest_areas(e, edge_triangles, edge_owns, rest_area, rest_area_out)
    if lengths:
        rest_length_out[e] = rest_length[e]
    if bending_lengths:
        bending_rest_length_out[e] = bending_rest_length[e]


@functools.cache
def refresh_kernel(terms, *, moved: bool = False, batched: bool = False) -> wp.Kernel:
    """The rest-state update (:func:`update_func`) at the final positions ``x``, one thread per edge.

    Without ``moved``, of every edge: for steps whose positions after the step are not the ones
    the springs were evaluated at (implicit steps, and steps whose constraints act after the
    explicit vertex kernel); the plain explicit step calls the update from its edge kernel.

    With ``moved``, only the plastic relaxation of the springs and flaps with a vertex flagged
    in ``moved`` (the constraint stage's marks of the step): for a step whose rest state was
    updated before its constraints moved vertices (the explicit step, followed by a constraint
    that moves vertices after its vertex kernel). Only those lengths have changed; growth does
    not depend on positions, and ``rest_area_out`` holds this step's grown areas.

    ``terms``: the step's :class:`~cortexwarp.kernels.explicit.StepTerms`. ``batched``:
    ``params`` is one :class:`~cortexwarp.kernels.worlds.WorldParams` per world, found through
    ``edge_world``, and a stopped world copies its rest state; alone it is the scene's.
    """
    MOVED = moved
    BATCHED = batched
    ParamsArg = params_arg(batched)
    GROWTH = terms.growth
    L_CHANGES = terms.rest_length_changes
    B_CHANGES = terms.bending_rest_length_changes
    EL_PLASTIC = L_CHANGES and terms.elastic_plasticity
    BEND_PLASTIC = B_CHANGES and terms.bending_plasticity
    SPRINGS = EL_PLASTIC if moved else L_CHANGES
    FLAPS = BEND_PLASTIC if moved else B_CHANGES
    MIXED = terms.mixed
    update = update_func(terms, refresh=moved)

    @wp.func
    def flagged(flags: wp.array(dtype=wp.int32), ij: wp.vec2i):
        return flags[ij[0]] != 0 or flags[ij[1]] != 0

    @wp.kernel(enable_backward=False, module="unique")
    def rest_refresh(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
        # State in:
        x: wp.array(dtype=wp.vec3),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        rest_area: wp.array(dtype=wp.float32),
        # Vertices moved since the update (read with ``moved``):
        moved_flags: wp.array(dtype=wp.int32),
        # State out (``rest_area_out`` read with ``moved``):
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
        spring = False
        flap = False
        if wp.static(SPRINGS):
            ij = model.edges[e]
            spring = True
            if wp.static(MOVED):
                spring = flagged(moved_flags, ij)
        if wp.static(FLAPS):
            pq = model.flaps[e]
            if pq[0] >= 0:
                flap = True
                if wp.static(MOVED):
                    flap = flagged(moved_flags, pq)
        if wp.static(MOVED):
            if not spring and not flap:
                return
        length = float(0.0)
        rest = float(0.0)
        bending_length = float(0.0)
        bending_rest = float(0.0)
        if wp.static(SPRINGS):
            if spring:
                rest = rest_length[e]
                if wp.static(EL_PLASTIC):
                    if world_has(p, wp.static(W.ELASTIC_PLASTICITY), wp.static(MIXED)):
                        length = wp.length(x[ij[0]] - x[ij[1]])
        if wp.static(FLAPS):
            if flap:
                bending_rest = bending_rest_length[e]
                if wp.static(BEND_PLASTIC):
                    if world_has(p, wp.static(W.BENDING_PLASTICITY), wp.static(MIXED)):
                        bending_length = wp.length(x[pq[0]] - x[pq[1]])
        wp.static(update)(
            e, model.edge_triangles, model.edge_owns, model.growth_rate, model.carrying_capacity, p,
            spring, length, rest, flap, bending_length, bending_rest,
            rest_area, rest_length_out, bending_rest_length_out, rest_area_out,
        )

    return rest_refresh
