"""Implicit Newmark (beta > 0): Newton iterations on a_{n+1}, each linear solve by matrix-free PCG.

The step solves R(a) = M a - F_s(x~ + beta dt^2 a) + c M (v~ + gamma dt a) = 0 by Newton's
method from a = a_n. Its terms are :data:`TERMS` (``kernels/terms.py``, ``IMPLICIT``): the
residual, preconditioner and tangent kernels sum their roles (``implicit_force``,
``psd_block``, ``implicit_residual``, ``mass_scale``, ``tangent``) in list order. The tangent is

    J = (1 + c gamma dt) M + beta dt^2 K,

with K the spring stiffness, each spring's 3x3 block made positive semi-definite
(``kernels/springs.py``):
for a spring with u = d / l, H = K_s [max(l - L, 0) / l^2 (I - u u^T) + L / l^2 u u^T]
(the transverse eigenvalue (l - L) / l^2 is negative for a compressed spring and is
clamped to 0; the axial one, L / l^2, is always positive). J p is applied without a
matrix: per edge y = H (p_i - p_j), then per vertex a fixed-order gather. The
preconditioner is block Jacobi (the inverse of each vertex's 3x3 diagonal block).

All loop control lives on the device: one thread per world updates that world's
scalars, counters and loop state, and the loop conditions read by ``wp.capture_while``
count the worlds still iterating, so a whole step (and a frame of steps) is one
captured graph without host synchronisation. Dot products use the fixed-order,
allocation-free reduction of :mod:`cortexwarp.kernels.reduce`, one per world
(repeatable bit for bit, and allowed inside conditional graph bodies).

A batch of worlds (``batched``, ``kernels/worlds.py``) steps in the same launches:
each world's Newton and CG iterations stop on its own tolerance, and a world that
has stopped iterating is skipped by every launch of the loop (its update frozen)
while the others go on, so each world takes exactly the iterations, and the
arithmetic, of its scene alone.
"""

import functools
from typing import NamedTuple

import warp as wp

from . import masses
from . import terms as T
from . import worlds as W
from .skull import SkullQuery, SkullRule
from .newmark import predict_position, predict_velocity
from .springs import pair_force, psd_spring_apply
from .terms import StepTerms
from .worlds import ModelArrays, PairForces, params_arg, world_has

TERMS = T.IMPLICIT
"""The step's term list (``kernels/terms.py``, ``IMPLICIT``)."""

# Indices into the (B, NUM_SCALARS) float scalars array of the solver, one row per world.
RZ = wp.constant(0)  # r . z of the current CG iterate
RZ0 = wp.constant(1)  # r . z at the start of the linear solve
BETA_CG = wp.constant(2)  # CG direction coefficient for the next p = z + beta p
ALPHA = wp.constant(3)  # CG step length
RESIDUAL = wp.constant(4)  # relative Newton residual of the current iterate
MAX_RESIDUAL = wp.constant(5)  # largest final relative residual of any step since the last reset
NUM_SCALARS = wp.constant(6)

# Indices into the (B, NUM_COUNTERS) int counters array, one row per world.
NEWTON_ITERATION = wp.constant(0)  # Newton iterations done in this step
CG_ITERATION = wp.constant(1)  # CG iterations done in this linear solve
FAILED_STEPS = wp.constant(2)  # steps whose Newton solve stopped above its tolerance, since the last reset
MAX_NEWTON = wp.constant(3)  # most Newton iterations of any step since the last reset
CG_TOTAL = wp.constant(4)  # CG iterations since the last reset
STEPS = wp.constant(5)  # steps since the last reset
NUM_COUNTERS = wp.constant(6)

# A world's Newton loop state (the solver's newton_state array, one per world).
NEWTON_DONE = wp.constant(0)  # not iterating in this step (converged, or a world not stepped)
NEWTON_ITERATING = wp.constant(1)
NEWTON_FINISHING = wp.constant(2)  # stopped by this iteration's check; applies its last correction


@wp.struct
class NewtonLoop:
    """The implicit step's loop state on the device, one entry or row per world (B = 1 alone)."""

    scalars: wp.array2d(dtype=wp.float32)
    """(B, NUM_SCALARS) each world's CG and Newton scalars (RZ, RZ0, BETA_CG, ALPHA, RESIDUAL, MAX_RESIDUAL)."""
    counters: wp.array2d(dtype=wp.int32)
    """(B, NUM_COUNTERS) each world's iteration counts and statistics."""
    newton_state: wp.array(dtype=wp.int32)
    """(B,) NEWTON_DONE, NEWTON_ITERATING or NEWTON_FINISHING."""
    cg_active: wp.array(dtype=wp.int32)
    """(B,) 1 while the world's linear solve iterates, else 0."""
    correction_above_rounding: wp.array(dtype=wp.int32)
    """(B,) 1 if the world's last Newton correction moved a vertex by more than float32 rounding."""
    newton_loop: wp.array(dtype=wp.int32)
    """(1,) how many worlds are in their Newton iterations: the Newton loop's condition."""
    cg_loop: wp.array(dtype=wp.int32)
    """(1,) how many worlds are in their linear solves: the CG loop's condition."""


@wp.struct
class NewtonParams:
    """One world's implicit-step scalars for one step of size dt (its other scalars are in
    :class:`~cortexwarp.kernels.worlds.WorldParams`)."""

    beta: float
    """Newmark beta [1]."""
    h: float
    """beta dt^2 [time^2]: x = x~ + h a."""
    gamma_dt: float
    """gamma dt [time]: v = v~ + gamma dt a."""
    mass_scale: float
    """1 + c gamma dt with damping, else 1 [1]: the tangent's mass factor."""
    newton_tolerance: float
    """Relative residual at which the Newton solve stops [1]."""
    newton_max_iterations: wp.int32
    """Newton iterations at most per step."""
    cg_tolerance_squared: float
    """Square of the factor by which a linear solve's preconditioned residual must fall [1]."""
    cg_max_iterations: wp.int32
    """CG iterations at most per linear solve."""


def newton_arg(batched: bool):
    """A kernel's :class:`NewtonParams` type: an array of one per world in a batch, one by value alone."""
    return wp.array(dtype=NewtonParams) if batched else NewtonParams


class ImplicitKernels(NamedTuple):
    """The kernels of an implicit step, in launch order (see :func:`implicit_kernels`)."""

    predict: wp.Kernel
    newton_start: wp.Kernel
    forces: wp.Kernel
    residual: wp.Kernel
    newton_check: wp.Kernel
    direction: wp.Kernel | None
    """Only where a term's tangent reads other vertices' CG directions (``DIRECTIONS``)."""
    hessian: wp.Kernel
    tangent: wp.Kernel
    step_length: wp.Kernel
    cg_update: wp.Kernel
    cg_check: wp.Kernel
    newton_apply: wp.Kernel
    finish: wp.Kernel


ROUNDING_ULPS = wp.constant(4.0)
"""A Newton correction this many float32 units of a vertex's coordinates or less is rounding."""


@functools.cache
def implicit_kernels(terms: StepTerms, *, batched: bool = False, skull: SkullRule | None = None) -> ImplicitKernels:
    """Every kernel of an implicit step, compiled for ``terms``.

    Per world (one thread each: ``newton_start``, ``newton_check``, ``step_length``,
    ``cg_check``) they read and write that world's entries of the :class:`NewtonLoop` ``loop``
    and of the dot products; ``loop.newton_loop`` and ``loop.cg_loop`` count the worlds still
    iterating: the conditions of the Newton and CG loops.

    ``batched``: ``params`` and ``newton`` are one struct per world, a thread finds its world
    through ``vertex_world`` or ``edge_world`` and returns at once where its world does not
    iterate; alone they are the scene's, passed by value, and no world index is read.

    ``skull`` (batched only; :func:`~cortexwarp.kernels.skull.worlds_skull_rule`): ``finish``
    applies each world's skull rule to the vertex's new position and velocity, as the rule's own
    projection does after the step alone (same function, same order), reading one
    :class:`~cortexwarp.kernels.skull.SkullQuery` per world and flagging the vertices it moved
    or held in ``constrained`` and, for every vertex, in ``moved`` (1, else 0: the marks the
    later constraints and the rest-state refresh read); without it ``skull`` is an unused int
    and ``constrained`` and ``moved`` None.
    """
    if skull is not None and not batched:
        raise ValueError("a single scene's implicit step applies its skull after the step, not in it")
    ELASTIC = terms.elastic
    BENDING = terms.bending
    FORCES, FORCE_BITS = T.roles(TERMS, "implicit_force", terms)
    BLOCKS, BLOCK_BITS = T.roles(TERMS, "psd_block", terms)
    INERTIAL, INERTIAL_BITS = T.roles(TERMS, "implicit_residual", terms)
    SCALES, SCALE_BITS = T.roles(TERMS, "mass_scale", terms)
    TANGENTS, TANGENT_BITS = T.roles(TERMS, "tangent", terms)
    DIRECTIONS = any(getattr(term, "DIRECTIONS", False) for term in TERMS if hasattr(term, "tangent") and terms.runs(term))
    MIXED = terms.mixed
    BATCHED = batched
    ParamsArg = params_arg(batched)
    NewtonArg = newton_arg(batched)
    SKULL = skull is not None
    SkullArg = wp.array(dtype=SkullQuery) if SKULL else wp.int32
    constrain = skull.constrain if SKULL else None

    @wp.kernel(enable_backward=False, module="unique")
    def implicit_predict(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
        newton: NewtonArg,
        # Loop state:
        loop: NewtonLoop,
        # State in:
        x: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        a: wp.array(dtype=wp.vec3),
        rest_area: wp.array(dtype=wp.float32),
        # Out:
        x_pred: wp.array(dtype=wp.vec3),
        v_pred: wp.array(dtype=wp.vec3),
        mass: wp.array(dtype=wp.float32),
        a_out: wp.array(dtype=wp.vec3),
    ):
        """Newmark predictor, the vertex masses of this step, and the first Newton guess a = a_n
        (a world not stepped keeps its a); clears the loop counts."""
        i = wp.tid()
        if i == 0:
            loop.newton_loop[0] = 0
            loop.cg_loop[0] = 0
        if wp.static(BATCHED):
            w = model.vertex_world[i]
            p = params[w]
            n = newton[w]
        else:
            p = params
            n = newton
        ai = a[i]
        a_out[i] = ai
        if wp.static(BATCHED):
            if p.active == 0:
                return
        dt = p.dt
        x_pred[i] = predict_position(x[i], v[i], ai, dt, n.beta)
        v_pred[i] = predict_velocity(v[i], ai, dt, p.gamma)
        mass[i] = masses.mass(p.density, masses.vertex_area(model.vertex_triangle_start, model.vertex_triangles, rest_area, i))

    @wp.kernel(enable_backward=False, module="unique")
    def newton_start(
        params: ParamsArg,
        # Loop state:
        loop: NewtonLoop,
    ):
        """Start each stepped world's Newton loop (one thread per world)."""
        w = wp.tid()
        loop.counters[w, NEWTON_ITERATION] = 0
        loop.cg_active[w] = 0
        state = NEWTON_ITERATING
        if wp.static(BATCHED):
            if params[w].active == 0:
                state = NEWTON_DONE
        loop.newton_state[w] = state
        if state == NEWTON_ITERATING:
            wp.atomic_add(loop.newton_loop, 0, 1)

    @wp.kernel(enable_backward=False, module="unique")
    def implicit_forces(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
        newton: NewtonArg,
        # Loop state:
        loop: NewtonLoop,
        # In:
        x_pred: wp.array(dtype=wp.vec3),
        a: wp.array(dtype=wp.vec3),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        # Out:
        elastic_force: wp.array(dtype=wp.vec3),
        bending_force: wp.array(dtype=wp.vec3),
    ):
        """Spring forces at x = x~ + h a, h = beta dt^2."""
        e = wp.tid()
        if wp.static(BATCHED):
            w = model.edge_world[e]
            if loop.newton_state[w] != NEWTON_ITERATING:
                return
            p = params[w]
            h = newton[w].h
        else:
            p = params
            h = newton.h
        if wp.static(ELASTIC):
            if world_has(p, wp.static(W.ELASTIC), wp.static(MIXED)):
                ij = model.edges[e]
                force, length = pair_force(
                    x_pred[ij[0]] + h * a[ij[0]], x_pred[ij[1]] + h * a[ij[1]], rest_length[e], p.elastic_stiffness
                )
                elastic_force[e] = force
        if wp.static(BENDING):
            if world_has(p, wp.static(W.BENDING), wp.static(MIXED)):
                pq = model.flaps[e]
                if pq[0] >= 0:
                    force, length = pair_force(
                        x_pred[pq[0]] + h * a[pq[0]], x_pred[pq[1]] + h * a[pq[1]], bending_rest_length[e], p.bending_stiffness
                    )
                    bending_force[e] = force

    @wp.kernel(enable_backward=False, module="unique")
    def implicit_residual(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
        newton: NewtonArg,
        # Loop state:
        loop: NewtonLoop,
        # In:
        x_pred: wp.array(dtype=wp.vec3),
        v_pred: wp.array(dtype=wp.vec3),
        mass: wp.array(dtype=wp.float32),
        a: wp.array(dtype=wp.vec3),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        pairs: PairForces,
        # Out:
        residual: wp.array(dtype=wp.vec3),
        force: wp.array(dtype=wp.vec3),
        inertia: wp.array(dtype=wp.vec3),
        preconditioner: wp.array(dtype=wp.mat33),
        r: wp.array(dtype=wp.vec3),
        z: wp.array(dtype=wp.vec3),
        p: wp.array(dtype=wp.vec3),
        delta: wp.array(dtype=wp.vec3),
    ):
        """R = M a - F_s + c M v, the CG start r = -R, z = P^-1 r, and the block-Jacobi P^-1."""
        i = wp.tid()
        if wp.static(BATCHED):
            w = model.vertex_world[i]
            if loop.newton_state[w] != NEWTON_ITERATING:
                return
            world = params[w]
            n = newton[w]
        else:
            world = params
            n = newton
        h = n.h
        m = mass[i]
        ai = a[i]
        xi = x_pred[i] + h * ai
        f = wp.vec3(0.0)
        for k in range(wp.static(len(FORCES))):
            if world_has(world, wp.static(FORCE_BITS[k]), wp.static(MIXED)):
                f += wp.static(FORCES[k])(model, world, pairs, x_pred, a, h, i)
        block = wp.mat33(0.0)
        for k in range(wp.static(len(BLOCKS))):
            if world_has(world, wp.static(BLOCK_BITS[k]), wp.static(MIXED)):
                block = wp.static(BLOCKS[k])(block, model, world, rest_length, bending_rest_length, x_pred, a, h, xi, i)
        ma = m * ai
        res = ma - f
        for k in range(wp.static(len(INERTIAL))):
            if world_has(world, wp.static(INERTIAL_BITS[k]), wp.static(MIXED)):
                res += wp.static(INERTIAL[k])(world, n.gamma_dt, m, v_pred[i], ai)
        mass_scale = float(1.0)
        for k in range(wp.static(len(SCALES))):
            if world_has(world, wp.static(SCALE_BITS[k]), wp.static(MIXED)):
                mass_scale = mass_scale * wp.static(SCALES[k])(world, n.gamma_dt)
        residual[i] = res
        force[i] = f
        inertia[i] = ma
        pinv = wp.inverse(h * block + (mass_scale * m) * wp.identity(n=3, dtype=float))
        preconditioner[i] = pinv
        r[i] = -res
        z[i] = pinv * (-res)
        p[i] = wp.vec3(0.0)
        delta[i] = wp.vec3(0.0)

    @wp.kernel(enable_backward=False, module="unique")
    def newton_check(
        newton: NewtonArg,
        rr: wp.array(dtype=wp.float32),
        ff: wp.array(dtype=wp.float32),
        mm: wp.array(dtype=wp.float32),
        rz: wp.array(dtype=wp.float32),
        # Loop state:
        loop: NewtonLoop,
    ):
        """After a residual evaluation: convergence, whether to iterate, the CG start (one thread per world).

        Converged when the relative residual |R| / (|F_s| + |M a|) (2-norms over the world's
        vertices; 0 for a state at rest) is at most the tolerance, or when the last Newton
        correction moved no vertex by more than :data:`ROUNDING_ULPS` float32 units of its own
        coordinates (flagged per vertex by ``newton_apply``): there the float32 forces cannot
        resolve a smaller residual, and the positions are as accurate as float32 allows.
        A world that stops is ``NEWTON_FINISHING`` until the next check (it applies its last
        correction), then ``NEWTON_DONE``.
        """
        w = wp.tid()
        state = loop.newton_state[w]
        if state != NEWTON_ITERATING:
            if state == NEWTON_FINISHING:
                loop.newton_state[w] = NEWTON_DONE
            return
        if wp.static(BATCHED):
            n = newton[w]
        else:
            n = newton
        scale = wp.sqrt(ff[w]) + wp.sqrt(mm[w])
        rel = float(0.0)
        if scale > 0.0:
            rel = wp.sqrt(rr[w]) / scale
        if not wp.isfinite(rr[w]):
            rel = rr[w]
        loop.scalars[w, RESIDUAL] = rel
        it = loop.counters[w, NEWTON_ITERATION]
        converged = rel <= n.newton_tolerance
        if it > 0 and loop.correction_above_rounding[w] == 0:
            converged = True
        loop.correction_above_rounding[w] = 0
        if converged or it >= n.newton_max_iterations or not wp.isfinite(rel):
            loop.newton_state[w] = NEWTON_FINISHING
            wp.atomic_sub(loop.newton_loop, 0, 1)
            if not converged:
                loop.counters[w, FAILED_STEPS] = loop.counters[w, FAILED_STEPS] + 1
            if not (rel <= loop.scalars[w, MAX_RESIDUAL]):
                loop.scalars[w, MAX_RESIDUAL] = rel
            if it > loop.counters[w, MAX_NEWTON]:
                loop.counters[w, MAX_NEWTON] = it
            loop.counters[w, STEPS] = loop.counters[w, STEPS] + 1
        else:
            loop.counters[w, NEWTON_ITERATION] = it + 1
            if rz[w] > 0.0:
                loop.cg_active[w] = 1
                wp.atomic_add(loop.cg_loop, 0, 1)
        loop.scalars[w, RZ] = rz[w]
        loop.scalars[w, RZ0] = rz[w]
        loop.scalars[w, BETA_CG] = 0.0
        loop.counters[w, CG_ITERATION] = 0

    @wp.kernel(enable_backward=False, module="unique")
    def hessian_apply(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
        newton: NewtonArg,
        # Loop state:
        loop: NewtonLoop,
        # In:
        x_pred: wp.array(dtype=wp.vec3),
        a: wp.array(dtype=wp.vec3),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        z: wp.array(dtype=wp.vec3),
        p_old: wp.array(dtype=wp.vec3),
        # Out:
        elastic_y: wp.array(dtype=wp.vec3),
        bending_y: wp.array(dtype=wp.vec3),
    ):
        """y = H (p_i - p_j) per spring, with the new direction p = z + beta_cg p_old formed on the fly."""
        e = wp.tid()
        w = int(0)
        if wp.static(BATCHED):
            w = model.edge_world[e]
            if loop.cg_active[w] == 0:
                return
            p = params[w]
            h = newton[w].h
        else:
            p = params
            h = newton.h
        b = loop.scalars[w, BETA_CG]
        if wp.static(ELASTIC):
            if world_has(p, wp.static(W.ELASTIC), wp.static(MIXED)):
                ij = model.edges[e]
                d = (x_pred[ij[0]] + h * a[ij[0]]) - (x_pred[ij[1]] + h * a[ij[1]])
                dp = (z[ij[0]] + b * p_old[ij[0]]) - (z[ij[1]] + b * p_old[ij[1]])
                elastic_y[e] = psd_spring_apply(d, rest_length[e], p.elastic_stiffness, dp)
        if wp.static(BENDING):
            if world_has(p, wp.static(W.BENDING), wp.static(MIXED)):
                pq = model.flaps[e]
                if pq[0] >= 0:
                    d = (x_pred[pq[0]] + h * a[pq[0]]) - (x_pred[pq[1]] + h * a[pq[1]])
                    dp = (z[pq[0]] + b * p_old[pq[0]]) - (z[pq[1]] + b * p_old[pq[1]])
                    bending_y[e] = psd_spring_apply(d, bending_rest_length[e], p.bending_stiffness, dp)

    @wp.kernel(enable_backward=False, module="unique")
    def tangent_apply(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
        newton: NewtonArg,
        # Loop state:
        loop: NewtonLoop,
        # In:
        mass: wp.array(dtype=wp.float32),
        x_pred: wp.array(dtype=wp.vec3),
        a: wp.array(dtype=wp.vec3),
        z: wp.array(dtype=wp.vec3),
        products: PairForces,
        direction: wp.array(dtype=wp.vec3),
        # In and out:
        p: wp.array(dtype=wp.vec3),
        # Out:
        q: wp.array(dtype=wp.vec3),
    ):
        """p = z + beta_cg p (in place, own vertex only) and q = J p; ``direction`` (with a term
        whose tangent reads other vertices' directions, from ``cg_direction``) is the same p."""
        i = wp.tid()
        w = int(0)
        if wp.static(BATCHED):
            w = model.vertex_world[i]
            if loop.cg_active[w] == 0:
                return
            world = params[w]
            n = newton[w]
        else:
            world = params
            n = newton
        pi = z[i] + loop.scalars[w, BETA_CG] * p[i]
        p[i] = pi
        kp = wp.vec3(0.0)
        for k in range(wp.static(len(TANGENTS))):
            if world_has(world, wp.static(TANGENT_BITS[k]), wp.static(MIXED)):
                kp += wp.static(TANGENTS[k])(model, world, products, x_pred, a, n.h, direction, i)
        q[i] = (n.mass_scale * mass[i]) * pi + n.h * kp

    @wp.kernel(enable_backward=False, module="unique")
    def cg_direction(
        # Model:
        model: ModelArrays,
        # Loop state:
        loop: NewtonLoop,
        # In:
        z: wp.array(dtype=wp.vec3),
        p: wp.array(dtype=wp.vec3),
        # Out:
        direction: wp.array(dtype=wp.vec3),
    ):
        """The new CG direction z + beta_cg p, for the tangents that read other vertices' (``DIRECTIONS``)."""
        i = wp.tid()
        w = int(0)
        if wp.static(BATCHED):
            w = model.vertex_world[i]
            if loop.cg_active[w] == 0:
                return
        direction[i] = z[i] + loop.scalars[w, BETA_CG] * p[i]

    @wp.kernel(enable_backward=False, module="unique")
    def cg_step_length(loop: NewtonLoop, pq: wp.array(dtype=wp.float32)):
        """alpha = (r . z) / (p . J p), 0 for a degenerate direction (one thread per world)."""
        w = wp.tid()
        if loop.cg_active[w] == 0:
            return
        alpha = float(0.0)
        if pq[w] > 0.0:
            alpha = loop.scalars[w, RZ] / pq[w]
        loop.scalars[w, ALPHA] = alpha

    @wp.kernel(enable_backward=False, module="unique")
    def cg_update(
        # Model:
        model: ModelArrays,
        # Loop state:
        loop: NewtonLoop,
        # In:
        preconditioner: wp.array(dtype=wp.mat33),
        p: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.vec3),
        # In and out:
        delta: wp.array(dtype=wp.vec3),
        r: wp.array(dtype=wp.vec3),
        # Out:
        z: wp.array(dtype=wp.vec3),
    ):
        """delta += alpha p, r -= alpha q, z = P^-1 r."""
        i = wp.tid()
        w = int(0)
        if wp.static(BATCHED):
            w = model.vertex_world[i]
            if loop.cg_active[w] == 0:
                return
        alpha = loop.scalars[w, ALPHA]
        delta[i] = delta[i] + alpha * p[i]
        ri = r[i] - alpha * q[i]
        r[i] = ri
        z[i] = preconditioner[i] * ri

    @wp.kernel(enable_backward=False, module="unique")
    def cg_check(
        newton: NewtonArg,
        rz_new: wp.array(dtype=wp.float32),
        # Loop state:
        loop: NewtonLoop,
    ):
        """After a CG iteration: beta_cg, the convergence test, the loop state (one thread per world)."""
        w = wp.tid()
        if loop.cg_active[w] == 0:
            return
        if wp.static(BATCHED):
            n = newton[w]
        else:
            n = newton
        rz = loop.scalars[w, RZ]
        rzn = rz_new[w]
        b = float(0.0)
        if rz > 0.0:
            b = rzn / rz
        loop.scalars[w, BETA_CG] = b
        loop.scalars[w, RZ] = rzn
        it = loop.counters[w, CG_ITERATION] + 1
        loop.counters[w, CG_ITERATION] = it
        loop.counters[w, CG_TOTAL] = loop.counters[w, CG_TOTAL] + 1
        if rzn <= n.cg_tolerance_squared * loop.scalars[w, RZ0] or it >= n.cg_max_iterations or not wp.isfinite(rzn):
            loop.cg_active[w] = 0
            wp.atomic_sub(loop.cg_loop, 0, 1)

    @wp.kernel(enable_backward=False, module="unique")
    def newton_apply(
        # Model:
        model: ModelArrays,
        newton: NewtonArg,
        # Loop state:
        loop: NewtonLoop,
        # In:
        x_pred: wp.array(dtype=wp.vec3),
        delta: wp.array(dtype=wp.vec3),
        # In and out:
        a: wp.array(dtype=wp.vec3),
    ):
        """a += delta; flags a world whose vertex moves by more than float32 rounding."""
        i = wp.tid()
        w = int(0)
        if wp.static(BATCHED):
            w = model.vertex_world[i]
            if loop.newton_state[w] == NEWTON_DONE:
                return
            h = newton[w].h
        else:
            h = newton.h
        d = delta[i]
        a_new = a[i] + d
        a[i] = a_new
        x = x_pred[i] + h * a_new
        size = wp.max(wp.max(wp.abs(x[0]), wp.abs(x[1])), wp.abs(x[2]))
        move = h * wp.max(wp.max(wp.abs(d[0]), wp.abs(d[1])), wp.abs(d[2]))
        if move > ROUNDING_ULPS * 1.1920929e-07 * size:
            loop.correction_above_rounding[w] = 1

    @wp.kernel(enable_backward=False, module="unique")
    def implicit_finish(
        # Model:
        model: ModelArrays,
        params: ParamsArg,
        newton: NewtonArg,
        # In:
        x: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        x_pred: wp.array(dtype=wp.vec3),
        v_pred: wp.array(dtype=wp.vec3),
        a: wp.array(dtype=wp.vec3),
        # Constraint, read only with a skull:
        skull: SkullArg,
        # Out:
        x_out: wp.array(dtype=wp.vec3),
        v_out: wp.array(dtype=wp.vec3),
        moved_too_far: wp.array(dtype=wp.int32),
        constrained: wp.array(dtype=wp.int32),
        moved: wp.array(dtype=wp.int32),
    ):
        """x_{n+1} = x~ + beta dt^2 a_{n+1}, v_{n+1} = v~ + gamma dt a_{n+1}; the displacement
        monitor; with a skull, the world's rule. A world not stepped copies x and v."""
        i = wp.tid()
        w = int(0)
        if wp.static(BATCHED):
            w = model.vertex_world[i]
            p = params[w]
            n = newton[w]
            if p.active == 0:
                x_out[i] = x[i]
                v_out[i] = v[i]
                if wp.static(SKULL):
                    moved[i] = 0
                return
        else:
            p = params
            n = newton
        ai = a[i]
        x_new = x_pred[i] + n.h * ai
        v_new = v_pred[i] + n.gamma_dt * ai
        if wp.length(x_new - x[i]) > p.displacement_limit:
            moved_too_far[w] = 1
        if wp.static(SKULL):
            x_skull, v_skull, flag = wp.static(constrain)(skull[w], x[i], x_new, v_new)
            moved[i] = flag
            if flag != 0:
                x_new = x_skull
                v_new = v_skull
                constrained[i] = 1
        x_out[i] = x_new
        v_out[i] = v_new

    return ImplicitKernels(
        implicit_predict,
        newton_start,
        implicit_forces,
        implicit_residual,
        newton_check,
        cg_direction if DIRECTIONS else None,
        hessian_apply,
        tangent_apply,
        cg_step_length,
        cg_update,
        cg_check,
        newton_apply,
        implicit_finish,
    )
