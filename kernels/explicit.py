"""The explicit Newmark step (beta = 0) as two fused kernels.

One step from state n to n+1 is

1. :func:`edge_kernel`, one thread per edge: predicts x_{n+1} of the edge's
   two vertices and of its flap (x_{n+1} = x~ when beta = 0), evaluates the
   elastic and bending springs there, and, with the lengths it has just
   measured, updates the rest state (logistic growth of the edge's
   triangles, rest-length growth, plasticity) into the output state.
2. :func:`vertex_kernel`, one thread per vertex: gathers the spring forces of
   its edges and flaps in a fixed order (no atomics, so a run repeats bit for
   bit), takes its mass from the rest areas of its triangles, finishes the
   Newmark update of x, v and a, and raises the monitor flag if the vertex
   moved further than the displacement limit in this step.

Rest-state updates are fused into the edge kernel because the lengths
after the step are the lengths the springs were evaluated at. With a skull
(``kernels/skull.py``) the vertex kernel also applies the skull's rule to the
new position, and a vertex the rule moved or held redoes the plastic
rest-length update of its edges and flaps at the final positions: with
beta = 0 a vertex's new position depends only on its own state, and the
skull's correction only on the vertex's start and new positions, so the
thread computes the final position of each neighbour with the same
functions the neighbour's own thread uses. A skull thus costs no extra pass,
and extra work only around the vertices it moves. A step whose constraints
move vertices after this (self-intersection, the thickness repulsion)
updates the rest state again once they are done; the vertex kernel also
starts the self-intersection rule's correction (``kernels/collision.py``).

Every term is a compile-time switch: a term switched off, or a skull a scene
does not have, is not in the generated code at all; without a skull the
``skull`` parameter is an unused int, ``constrained`` may be None and the
rest-state arrays are not read.

Both kernels also step a batch of worlds (``batched``, ``kernels/worlds.py``):
each thread reads its world's :class:`~cortexwarp.kernels.worlds.WorldParams`,
a term any world has is compiled, and a world without it skips it at run time.
"""

import functools
from typing import NamedTuple

import warp as wp

from . import bending, damping, elastic, growth, masses, newmark, plasticity
from .collision import StepStart, start_correction
from .damping import damped_acceleration
from .newmark import corrected_velocity, predict_position, predict_velocity
from .rest_state import copy_rest_state, update_func
from .skull import SkullQuery, SkullRule
from .springs import gather, pair_force
from . import worlds as W
from .worlds import ModelArrays, params_arg, world_has


TERMS = (newmark, masses, elastic, bending, growth, plasticity, damping)
"""The step's term modules, in the order the explicit kernels apply them: the predictor, the
masses, the two springs' forces, then (per edge, at the lengths after the step) growth and
plasticity, and damping in the corrector. Each module holds everything about its term
(docs/architecture.md): its ``switches`` make the step's :class:`StepTerms`
(:meth:`StepTerms.of`), and the stable-dt bound sums the ``stable_rate`` of those that have
one (``cortexwarp/stability.py``)."""


class StepTerms(NamedTuple):
    """Which physics terms the step is compiled with: in a batch, those any world has.

    ``mixed``: bit set (:mod:`~cortexwarp.kernels.worlds` term bits) of the terms the
    batch's worlds differ on; a world without such a term skips it at run time.
    """

    elastic: bool
    bending: bool
    growth: bool
    elastic_plasticity: bool
    bending_plasticity: bool
    damping: bool
    mixed: int = 0

    def names(self) -> tuple[str, ...]:
        """The terms the step runs, in step order."""
        return ("predict",) + tuple(name for name in self._fields[:6] if getattr(self, name))

    def bits(self) -> int:
        """The terms as a :mod:`~cortexwarp.kernels.worlds` bit set."""
        on = (
            (W.ELASTIC, self.elastic),
            (W.BENDING, self.bending),
            (W.GROWTH, self.growth),
            (W.ELASTIC_PLASTICITY, self.elastic_plasticity),
            (W.BENDING_PLASTICITY, self.bending_plasticity),
            (W.DAMPING, self.damping),
            (W.REST_LENGTH_CHANGES, self.rest_length_changes),
            (W.BENDING_REST_LENGTH_CHANGES, self.bending_rest_length_changes),
        )
        return sum(bit for bit, flag in on if flag)

    @staticmethod
    def of(model) -> "StepTerms":
        """The terms one world's model runs: those whose constants do not make them vanish, as
        each module of :data:`TERMS` says (its ``switches``)."""
        on = {}
        for term in TERMS:
            on.update(term.switches(model))
        return StepTerms(**on)

    @staticmethod
    def union(worlds: "list[StepTerms]") -> "StepTerms":
        """The terms of a batch: each one any world has, and ``mixed`` where they differ."""
        bits = [t.bits() for t in worlds]
        anyof = functools.reduce(lambda x, y: x | y, bits, 0)
        allof = functools.reduce(lambda x, y: x & y, bits, anyof)
        return StepTerms(*(any(getattr(t, name) for t in worlds) for name in StepTerms._fields[:6]), mixed=anyof & ~allof)

    @property
    def rest_length_changes(self) -> bool:
        return self.elastic and (self.growth or self.elastic_plasticity)

    @property
    def bending_rest_length_changes(self) -> bool:
        return self.bending and (self.growth or self.bending_plasticity)


@functools.cache
def edge_kernel(terms: StepTerms, *, rest_update: bool = True, batched: bool = False) -> wp.Kernel:
    """Spring forces at x_{n+1} and, with ``rest_update``, the rest-state update at those
    positions (``kernels/rest_state.py``, :func:`~cortexwarp.kernels.rest_state.update_func`,
    with the lengths the springs were evaluated at), one thread per edge.

    A step whose constraints act after its vertex kernel (all but the skull) updates the rest
    state after them (:func:`~cortexwarp.kernels.rest_state.refresh_kernel`), so it compiles this
    without it. ``batched``: ``params`` is one :class:`WorldParams` per world, found through
    ``edge_world``; alone it is the scene's, and ``edge_world`` is not read.
    """
    ELASTIC = terms.elastic
    BENDING = terms.bending
    REST_UPDATE = rest_update
    GROWTH = terms.growth and rest_update
    L_CHANGES = terms.rest_length_changes and rest_update
    B_CHANGES = terms.bending_rest_length_changes and rest_update
    MIXED = terms.mixed
    BATCHED = batched
    ParamsArg = params_arg(batched)
    update = update_func(terms)

    @wp.kernel(enable_backward=False, module="unique")
    def explicit_edges(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
        # State in:
        x: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        a: wp.array(dtype=wp.vec3),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        rest_area: wp.array(dtype=wp.float32),
        # State out:
        rest_length_out: wp.array(dtype=wp.float32),
        bending_rest_length_out: wp.array(dtype=wp.float32),
        rest_area_out: wp.array(dtype=wp.float32),
        # Scratch out:
        elastic_force: wp.array(dtype=wp.vec3),
        bending_force: wp.array(dtype=wp.vec3),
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
        dt = p.dt
        spring = False
        length = float(0.0)
        rest = float(0.0)
        flap = False
        bending_length = float(0.0)
        bending_rest = float(0.0)

        if wp.static(ELASTIC):
            if world_has(p, wp.static(W.ELASTIC), wp.static(MIXED)):
                ij = model.edges[e]
                xi = predict_position(x[ij[0]], v[ij[0]], a[ij[0]], dt, 0.0)
                xj = predict_position(x[ij[1]], v[ij[1]], a[ij[1]], dt, 0.0)
                rest = rest_length[e]
                force, length = pair_force(xi, xj, rest, p.elastic_stiffness)
                elastic_force[e] = force
                spring = True

        if wp.static(BENDING):
            if world_has(p, wp.static(W.BENDING), wp.static(MIXED)):
                pq = model.flaps[e]
                if pq[0] >= 0:
                    xp = predict_position(x[pq[0]], v[pq[0]], a[pq[0]], dt, 0.0)
                    xq = predict_position(x[pq[1]], v[pq[1]], a[pq[1]], dt, 0.0)
                    bending_rest = bending_rest_length[e]
                    force, bending_length = pair_force(xp, xq, bending_rest, p.bending_stiffness)
                    bending_force[e] = force
                    flap = True

        if wp.static(REST_UPDATE):
            wp.static(update)(
                e, model.edge_triangles, model.edge_owns, model.growth_rate, model.carrying_capacity, p,
                spring, length, rest, flap, bending_length, bending_rest,
                rest_area, rest_length_out, bending_rest_length_out, rest_area_out,
            )

    return explicit_edges


@functools.cache
def vertex_kernel(
    terms: StepTerms,
    *,
    skull: SkullRule | None = None,
    refreshed: bool = False,
    starts_correction: bool = False,
    batched: bool = False,
) -> wp.Kernel:
    """Fixed-order force gather and the Newmark update, one thread per vertex; with ``skull``,
    its rule applied to the new position and velocity (moved or held vertices flagged in
    ``constrained``), and the plastic rest lengths around a moved vertex relaxed to the final
    lengths (after the edge kernel has written the step's rest state).

    ``refreshed``: a later kernel of the step redoes those rest lengths (the self-intersection
    rule's refresh, ``kernels/rest_state.py``), so this one only flags the vertices the skull moved
    or held in ``skull_moved`` (1, else 0: every entry is written), and a warp of threads does
    not wait on the few of them that would redo their springs and flaps.

    ``starts_correction``: the self-intersection rule follows, and each thread starts its
    correction at the vertex's final position (``kernels/collision.py``,
    :func:`~cortexwarp.kernels.collision.start_correction`), which saves the rule a launch over
    the vertices that would read the positions again.

    ``batched``: ``params`` is one :class:`WorldParams` per world, found through
    ``vertex_world``, ``moved_too_far`` has one flag per world and ``skull`` (with a skull
    rule, :func:`~cortexwarp.kernels.skull.worlds_skull_rule`) one
    :class:`~cortexwarp.kernels.skull.SkullQuery` per world; alone ``vertex_world`` is not
    read. A batch has no self-intersection."""
    if batched and (refreshed or starts_correction):
        raise ValueError("a batched vertex kernel has no self-intersection")
    BATCHED = batched
    ParamsArg = params_arg(batched)
    MIXED = terms.mixed
    SKULL = skull is not None
    QueryArg = SkullQuery if SKULL else wp.int32
    SkullArg = wp.array(dtype=SkullQuery) if SKULL and BATCHED else QueryArg
    START = starts_correction
    StartArg = StepStart if START else wp.int32
    constrain = skull.constrain if SKULL else None
    ELASTIC = terms.elastic
    BENDING = terms.bending
    DAMPING = terms.damping
    FLAGS = SKULL and refreshed
    EL_PLASTIC = SKULL and not refreshed and terms.rest_length_changes and terms.elastic_plasticity
    BEND_PLASTIC = SKULL and not refreshed and terms.bending_rest_length_changes and terms.bending_plasticity
    refresh = update_func(terms, refresh=True)

    @wp.func
    def final_position(
        skull: QueryArg, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.vec3), j: int, dt: float
    ):
        """Vertex j's position after this step and the skull's rule, as its own thread computes it."""
        p, unused_v, unused_flag = wp.static(constrain)(skull, x[j], predict_position(x[j], v[j], a[j], dt, 0.0), v[j])
        return p

    @wp.kernel(enable_backward=False, module="unique")
    def explicit_vertices(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
        # Constraint, read only with a skull:
        skull: SkullArg,
        # State in:
        x: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        a: wp.array(dtype=wp.vec3),
        rest_area: wp.array(dtype=wp.float32),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        # Scratch in:
        elastic_force: wp.array(dtype=wp.vec3),
        bending_force: wp.array(dtype=wp.vec3),
        # State out (the rest state, written by the edge kernel, read and rewritten only with a skull):
        x_out: wp.array(dtype=wp.vec3),
        v_out: wp.array(dtype=wp.vec3),
        a_out: wp.array(dtype=wp.vec3),
        rest_area_out: wp.array(dtype=wp.float32),
        rest_length_out: wp.array(dtype=wp.float32),
        bending_rest_length_out: wp.array(dtype=wp.float32),
        # Monitor and constraint out:
        moved_too_far: wp.array(dtype=wp.int32),
        constrained: wp.array(dtype=wp.int32),
        skull_moved: wp.array(dtype=wp.int32),
        # Self-intersection in and out, read only with starts_correction:
        step_start: StartArg,
    ):
        i = wp.tid()
        xi = x[i]
        vi = v[i]
        ai = a[i]
        w = int(0)
        if wp.static(BATCHED):
            w = model.vertex_world[i]
            p = params[w]
            if p.active == 0:
                x_out[i] = xi
                v_out[i] = vi
                a_out[i] = ai
                return
        else:
            p = params
        dt = p.dt
        gamma = p.gamma
        force = wp.vec3(0.0)
        if wp.static(ELASTIC):
            if world_has(p, wp.static(W.ELASTIC), wp.static(MIXED)):
                force += gather(model.vertex_edge_start, model.vertex_edges, elastic_force, i)
        if wp.static(BENDING):
            if world_has(p, wp.static(W.BENDING), wp.static(MIXED)):
                force += gather(model.vertex_flap_start, model.vertex_flaps, bending_force, i)
        mass = masses.mass(p.density, masses.vertex_area(model.vertex_triangle_start, model.vertex_triangles, rest_area, i))

        v_pred = predict_velocity(vi, ai, dt, gamma)
        a_new = force / mass
        if wp.static(DAMPING):
            if world_has(p, wp.static(W.DAMPING), wp.static(MIXED)):
                a_new = damped_acceleration(force, mass, v_pred, p.damping, dt, gamma)
        x_new = predict_position(xi, vi, ai, dt, 0.0)
        v_new = corrected_velocity(v_pred, a_new, dt, gamma)
        if wp.length(x_new - xi) > p.displacement_limit:
            moved_too_far[w] = 1
        if wp.static(SKULL):
            if wp.static(BATCHED):
                sq = skull[w]
            else:
                sq = skull
            x_new, v_new, flag = wp.static(constrain)(sq, xi, x_new, v_new)
            if wp.static(FLAGS):
                skull_moved[i] = flag
            if flag != 0:
                constrained[i] = 1
                # The edge kernel relaxed these rest lengths to the unconstrained lengths: redo
                # them at the final ones (a neighbour moved too writes the same value).
                # In a batch, only where the world has the term (world_has).
                relaxes = world_has(p, wp.static(W.REST_LENGTH_CHANGES), wp.static(MIXED)) and world_has(
                    p, wp.static(W.ELASTIC_PLASTICITY), wp.static(MIXED)
                )
                bends = world_has(p, wp.static(W.BENDING_REST_LENGTH_CHANGES), wp.static(MIXED)) and world_has(
                    p, wp.static(W.BENDING_PLASTICITY), wp.static(MIXED)
                )
                if wp.static(EL_PLASTIC):
                    if relaxes:
                        for k in range(model.vertex_edge_start[i], model.vertex_edge_start[i + 1]):
                            e = model.vertex_edges[k] >> 1
                            ij = model.edges[e]
                            other = final_position(sq, x, v, a, ij[0] + ij[1] - i, dt)
                            wp.static(refresh)(
                                e, model.edge_triangles, model.edge_owns, model.growth_rate, model.carrying_capacity, p,
                                True, wp.length(x_new - other), rest_length[e], False, 0.0, 0.0,
                                rest_area, rest_length_out, bending_rest_length_out, rest_area_out,
                            )
                if wp.static(BEND_PLASTIC):
                    if bends:
                        for k in range(model.vertex_flap_start[i], model.vertex_flap_start[i + 1]):
                            e = model.vertex_flaps[k] >> 1
                            pq = model.flaps[e]
                            other = final_position(sq, x, v, a, pq[0] + pq[1] - i, dt)
                            wp.static(refresh)(
                                e, model.edge_triangles, model.edge_owns, model.growth_rate, model.carrying_capacity, p,
                                False, 0.0, 0.0, True, wp.length(x_new - other), bending_rest_length[e],
                                rest_area, rest_length_out, bending_rest_length_out, rest_area_out,
                            )
        if wp.static(START):
            start_correction(step_start, i, xi, x_new)
        x_out[i] = x_new
        v_out[i] = v_new
        a_out[i] = a_new

    return explicit_vertices


@functools.cache
def force_gather_kernel(terms: StepTerms) -> wp.Kernel:
    """Total spring force per vertex from the per-edge forces of :func:`edge_kernel`, for checks and tools."""
    ELASTIC = terms.elastic
    BENDING = terms.bending

    @wp.kernel(enable_backward=False, module="unique")
    def gather_spring_forces(
        # Model:
        vertex_edge_start: wp.array(dtype=wp.int32),
        vertex_edges: wp.array(dtype=wp.int32),
        vertex_flap_start: wp.array(dtype=wp.int32),
        vertex_flaps: wp.array(dtype=wp.int32),
        # Scratch in:
        elastic_force: wp.array(dtype=wp.vec3),
        bending_force: wp.array(dtype=wp.vec3),
        # Out:
        force_out: wp.array(dtype=wp.vec3),
    ):
        i = wp.tid()
        force = wp.vec3(0.0)
        if wp.static(ELASTIC):
            force += gather(vertex_edge_start, vertex_edges, elastic_force, i)
        if wp.static(BENDING):
            force += gather(vertex_flap_start, vertex_flaps, bending_force, i)
        force_out[i] = force

    return gather_spring_forces
