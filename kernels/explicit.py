"""The explicit Newmark step (beta = 0) as two fused kernels.

One step from state n to n+1 is

1. :func:`edge_kernel`, one thread per edge: predicts x_{n+1} of the edge's
   two vertices and of its flap (x_{n+1} = x~ when beta = 0), evaluates the
   elastic and bending springs there, and, with the lengths it has just
   measured, updates the rest state (logistic growth of the edge's
   triangles, rest-length growth, plasticity: ``kernels/rest_state.py``)
   into the output state.
2. :func:`vertex_kernel`, one thread per vertex: sums the forces of the term
   list's ``explicit_force`` roles (the springs gather theirs from their edges
   and flaps, the pressure sums its triangles), each in a fixed order (no
   atomics, so a run repeats bit for bit), takes its mass from the rest areas
   of its triangles, applies the ``explicit_acceleration`` roles (damping),
   finishes the Newmark update of x, v and a, and raises the monitor flag if the vertex
   moved further than the displacement limit in this step.

Rest-state updates are fused into the edge kernel because the lengths
after the step are the lengths the springs were evaluated at. The vertex
kernel then runs the rules the scene's constraints hand it
(``kernels/stage.py``; the skull's, ``kernels/skull.py``, and the start of
the self-intersection correction, ``kernels/collision.py``), and where
nothing moves vertices after it, a vertex a rule moved or held redoes the
plastic rest-length update of its edges and flaps at the final positions:
with beta = 0 a vertex's new position depends only on its own state, and a
rule's correction only on the vertex's start and new positions, so the
thread computes the final position of each neighbour with the same
functions the neighbour's own thread uses (a spring both of whose ends
moved is redone by its lower-numbered end alone, so each is written by one
thread). A skull thus costs no extra pass,
and extra work only around the vertices it moves. Where a constraint moves
vertices after the kernel, the kernel marks the vertices its rules moved in
the stage's ``moved`` array, as the later constraints do, and the solver
refreshes the rest state around them once they are done.

The terms are :data:`TERMS` (``kernels/terms.py``, ``EXPLICIT``), each a
compile-time switch: a term switched off, or a constraint a scene does not
have, is not in the generated code at all.

Both kernels also step a batch of worlds (``batched``, ``kernels/worlds.py``):
each thread reads its world's :class:`~cortexwarp.kernels.worlds.WorldParams`,
a term any world has is compiled, and a world without it skips it at run time.
"""

import functools

import warp as wp

from . import masses
from . import terms as T
from .newmark import corrected_velocity, predict_position, predict_velocity
from .rest_state import copy_rest_state, update_func
from .springs import gather, pair_force
from .stage import FusedStage, fused_stage
from . import worlds as W
from .terms import StepTerms
from .worlds import ModelArrays, PairForces, params_arg, world_has

EMPTY_STAGE = fused_stage()
"""The constraint stage of a step without constraints: nothing fused, no marks."""

TERMS = T.EXPLICIT
"""The step's term list (``kernels/terms.py``, ``EXPLICIT``)."""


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
def vertex_kernel(terms: StepTerms, *, stage: FusedStage = EMPTY_STAGE, batched: bool = False) -> wp.Kernel:
    """Fixed-order force gather and the Newmark update, one thread per vertex, then the
    constraints' fused rules (``stage``, :mod:`~cortexwarp.kernels.stage`) at the new position.

    With rules that correct positions (``stage.constrain``), a vertex they moved or held is
    flagged in ``constraints.constrained``, and with ``stage.redo_rest`` the plastic rest
    lengths of its springs and flaps, which the edge kernel relaxed to the unconstrained
    lengths, are relaxed to the final ones (the rest state is written by the edge kernel before
    this kernel reads it). With ``stage.marks`` every vertex writes its flag (0 or 1) to
    ``constraints.moved``, for the constraints that follow and the rest-state refresh after
    them. ``stage.start`` runs last, at the final position.

    ``batched``: ``params`` is one :class:`WorldParams` per world, found through
    ``vertex_world``, and ``moved_too_far`` has one flag per world; alone ``vertex_world`` is
    not read."""
    BATCHED = batched
    ParamsArg = params_arg(batched)
    MIXED = terms.mixed
    StageArg = stage.type
    CONSTRAIN = stage.constrain is not None
    constrain = stage.constrain
    START = stage.start is not None
    start = stage.start
    MARKS = stage.marks
    EL_PLASTIC = stage.redo_rest and terms.rest_length_changes and terms.elastic_plasticity
    BEND_PLASTIC = stage.redo_rest and terms.bending_rest_length_changes and terms.bending_plasticity
    RulesArg = stage.type.vars["rules"].type if stage.rules else wp.int32
    refresh = update_func(terms, refresh=True)
    FORCES, FORCE_BITS = T.roles(TERMS, "explicit_force", terms)
    ACCELERATIONS, ACCELERATION_BITS = T.roles(TERMS, "explicit_acceleration", terms)

    @wp.func
    def final_position(
        rules: RulesArg, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.vec3), w: int, j: int, dt: float
    ):
        """(position, flag) of vertex j after this step and the fused corrections, as its own thread computes them."""
        p, unused_v, flag = wp.static(constrain)(rules, w, x[j], predict_position(x[j], v[j], a[j], dt, 0.0), v[j])
        return p, flag

    @wp.kernel(enable_backward=False, module="unique")
    def explicit_vertices(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
        # State in:
        x: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        a: wp.array(dtype=wp.vec3),
        rest_area: wp.array(dtype=wp.float32),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        # Scratch in:
        pairs: PairForces,
        # State out (the rest state, written by the edge kernel, read and rewritten only with stage.redo_rest):
        x_out: wp.array(dtype=wp.vec3),
        v_out: wp.array(dtype=wp.vec3),
        a_out: wp.array(dtype=wp.vec3),
        rest_area_out: wp.array(dtype=wp.float32),
        rest_length_out: wp.array(dtype=wp.float32),
        bending_rest_length_out: wp.array(dtype=wp.float32),
        # Monitor out:
        moved_too_far: wp.array(dtype=wp.int32),
        # Constraints (the fused rules' arguments in, the marks out):
        constraints: StageArg,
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
        for k in range(wp.static(len(FORCES))):
            if world_has(p, wp.static(FORCE_BITS[k]), wp.static(MIXED)):
                force += wp.static(FORCES[k])(model, p, pairs, x, v, a, i)
        mass = masses.mass(p.density, masses.vertex_area(model.vertex_triangle_start, model.vertex_triangles, rest_area, i))

        v_pred = predict_velocity(vi, ai, dt, gamma)
        a_new = force / mass
        for k in range(wp.static(len(ACCELERATIONS))):
            if world_has(p, wp.static(ACCELERATION_BITS[k]), wp.static(MIXED)):
                a_new = wp.static(ACCELERATIONS[k])(p, force, mass, v_pred, a_new)
        x_new = predict_position(xi, vi, ai, dt, 0.0)
        v_new = corrected_velocity(v_pred, a_new, dt, gamma)
        if wp.length(x_new - xi) > p.displacement_limit:
            moved_too_far[w] = 1
        if wp.static(CONSTRAIN):
            x_new, v_new, flag = wp.static(constrain)(constraints.rules, w, xi, x_new, v_new)
            if wp.static(MARKS):
                constraints.moved[i] = flag
            if flag != 0:
                constraints.constrained[i] = 1
                # The edge kernel relaxed these rest lengths to the unconstrained lengths: redo
                # them at the final ones. Where both ends moved, the lower-numbered end alone
                # writes, so no two threads write one spring (their values could differ in the
                # last bit where the compiler contracts the two threads' arithmetic differently).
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
                            j = ij[0] + ij[1] - i
                            other, moved_too = final_position(constraints.rules, x, v, a, w, j, dt)
                            if moved_too == 0 or i < j:  # one writer per spring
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
                            j = pq[0] + pq[1] - i
                            other, moved_too = final_position(constraints.rules, x, v, a, w, j, dt)
                            if moved_too == 0 or i < j:  # one writer per spring
                                wp.static(refresh)(
                                    e, model.edge_triangles, model.edge_owns, model.growth_rate, model.carrying_capacity, p,
                                    False, 0.0, 0.0, True, wp.length(x_new - other), bending_rest_length[e],
                                    rest_area, rest_length_out, bending_rest_length_out, rest_area_out,
                                )
        if wp.static(MARKS and not CONSTRAIN):
            constraints.moved[i] = 0
        if wp.static(START):
            wp.static(start)(constraints.rules, i, w, xi, x_new)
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
