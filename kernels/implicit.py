"""Implicit Newmark (beta > 0): Newton iterations on a_{n+1}, each linear solve by matrix-free PCG.

The step solves R(a) = M a - F_s(x~ + beta dt^2 a) + c M (v~ + gamma dt a) = 0 by Newton's
method from a = a_n. The tangent is

    J = (1 + c gamma dt) M + beta dt^2 K,

with K the spring stiffness, each spring's 3x3 block made positive semi-definite:
for a spring with u = d / l, H = K_s [max(l - L, 0) / l^2 (I - u u^T) + L / l^2 u u^T]
(the transverse eigenvalue (l - L) / l^2 is negative for a compressed spring and is
clamped to 0; the axial one, L / l^2, is always positive). J p is applied without a
matrix: per edge y = H (p_i - p_j), then per vertex a fixed-order gather. The
preconditioner is block Jacobi (the inverse of each vertex's 3x3 diagonal block).

All loop control lives on the device: one-thread kernels update the scalars and the
loop flags read by ``wp.capture_while``, so a whole step (and a frame of steps) is
one captured graph without host synchronisation. Dot products use the
fixed-order, allocation-free reduction of :mod:`cortexwarp.kernels.reduce`
(repeatable bit for bit, and allowed inside conditional graph bodies).
"""

from __future__ import annotations

import functools

import warp as wp

from . import damping as damping_term
from . import masses
from .explicit import StepTerms
from .newmark import predict_position, predict_velocity
from .springs import gather, gather_psd_block, pair_force, psd_spring_apply

# Indices into the float scalars array of the solver.
RZ = wp.constant(0)  # r . z of the current CG iterate
RZ0 = wp.constant(1)  # r . z at the start of the linear solve
BETA_CG = wp.constant(2)  # CG direction coefficient for the next p = z + beta p
ALPHA = wp.constant(3)  # CG step length
RESIDUAL = wp.constant(4)  # relative Newton residual of the current iterate
MAX_RESIDUAL = wp.constant(5)  # largest final relative residual of any step since the last reset
NUM_SCALARS = wp.constant(6)

# Indices into the int counters array.
NEWTON_ITERATION = wp.constant(0)  # Newton iterations done in this step
CG_ITERATION = wp.constant(1)  # CG iterations done in this linear solve
FAILED_STEPS = wp.constant(2)  # steps whose Newton solve stopped above its tolerance, since the last reset
MAX_NEWTON = wp.constant(3)  # most Newton iterations of any step since the last reset
CG_TOTAL = wp.constant(4)  # CG iterations since the last reset
STEPS = wp.constant(5)  # steps since the last reset
NUM_COUNTERS = wp.constant(6)


@wp.kernel(enable_backward=False)
def implicit_predict(
    # Model:
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    density: float,
    dt: float,
    beta: float,
    gamma: float,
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
    """Newmark predictor, the vertex masses of this step, and the first Newton guess a = a_n."""
    i = wp.tid()
    ai = a[i]
    x_pred[i] = predict_position(x[i], v[i], ai, dt, beta)
    v_pred[i] = predict_velocity(v[i], ai, dt, gamma)
    mass[i] = masses.mass(density, masses.vertex_area(vertex_triangle_start, vertex_triangles, rest_area, i))
    a_out[i] = ai


@functools.cache
def newton_kernels(terms: StepTerms):
    """The per-edge and per-vertex kernels of one Newton iteration, compiled for ``terms``."""
    ELASTIC = terms.elastic
    BENDING = terms.bending
    DAMPING = terms.damping

    @wp.kernel(enable_backward=False, module="unique")
    def implicit_forces(
        # Model:
        edges: wp.array(dtype=wp.vec2i),
        flaps: wp.array(dtype=wp.vec2i),
        elastic_stiffness: float,
        bending_stiffness: float,
        h: float,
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
        if wp.static(ELASTIC):
            ij = edges[e]
            force, length = pair_force(x_pred[ij[0]] + h * a[ij[0]], x_pred[ij[1]] + h * a[ij[1]], rest_length[e], elastic_stiffness)
            elastic_force[e] = force
        if wp.static(BENDING):
            pq = flaps[e]
            if pq[0] >= 0:
                force, length = pair_force(
                    x_pred[pq[0]] + h * a[pq[0]], x_pred[pq[1]] + h * a[pq[1]], bending_rest_length[e], bending_stiffness
                )
                bending_force[e] = force

    @wp.kernel(enable_backward=False, module="unique")
    def implicit_residual(
        # Model:
        edges: wp.array(dtype=wp.vec2i),
        flaps: wp.array(dtype=wp.vec2i),
        vertex_edge_start: wp.array(dtype=wp.int32),
        vertex_edges: wp.array(dtype=wp.int32),
        vertex_flap_start: wp.array(dtype=wp.int32),
        vertex_flaps: wp.array(dtype=wp.int32),
        elastic_stiffness: float,
        bending_stiffness: float,
        damping: float,
        h: float,
        gamma_dt: float,
        # In:
        x_pred: wp.array(dtype=wp.vec3),
        v_pred: wp.array(dtype=wp.vec3),
        mass: wp.array(dtype=wp.float32),
        a: wp.array(dtype=wp.vec3),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        elastic_force: wp.array(dtype=wp.vec3),
        bending_force: wp.array(dtype=wp.vec3),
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
        m = mass[i]
        ai = a[i]
        xi = x_pred[i] + h * ai
        f = wp.vec3(0.0)
        block = wp.mat33(0.0)
        if wp.static(ELASTIC):
            f += gather(vertex_edge_start, vertex_edges, elastic_force, i)
            block = gather_psd_block(
                block, vertex_edge_start, vertex_edges, edges, rest_length, elastic_stiffness, x_pred, a, h, xi, i
            )
        if wp.static(BENDING):
            f += gather(vertex_flap_start, vertex_flaps, bending_force, i)
            block = gather_psd_block(
                block, vertex_flap_start, vertex_flaps, flaps, bending_rest_length, bending_stiffness, x_pred, a, h, xi, i
            )
        ma = m * ai
        res = ma - f
        mass_scale = float(1.0)
        if wp.static(DAMPING):
            res += damping_term.residual(damping, m, v_pred[i], gamma_dt, ai)
            mass_scale = damping_term.tangent_mass_scale(damping, gamma_dt)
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
    def hessian_apply(
        # Model:
        edges: wp.array(dtype=wp.vec2i),
        flaps: wp.array(dtype=wp.vec2i),
        elastic_stiffness: float,
        bending_stiffness: float,
        h: float,
        # In:
        x_pred: wp.array(dtype=wp.vec3),
        a: wp.array(dtype=wp.vec3),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        z: wp.array(dtype=wp.vec3),
        p_old: wp.array(dtype=wp.vec3),
        scalars: wp.array(dtype=wp.float32),
        # Out:
        elastic_y: wp.array(dtype=wp.vec3),
        bending_y: wp.array(dtype=wp.vec3),
    ):
        """y = H (p_i - p_j) per spring, with the new direction p = z + beta_cg p_old formed on the fly."""
        e = wp.tid()
        b = scalars[BETA_CG]
        if wp.static(ELASTIC):
            ij = edges[e]
            d = (x_pred[ij[0]] + h * a[ij[0]]) - (x_pred[ij[1]] + h * a[ij[1]])
            dp = (z[ij[0]] + b * p_old[ij[0]]) - (z[ij[1]] + b * p_old[ij[1]])
            elastic_y[e] = psd_spring_apply(d, rest_length[e], elastic_stiffness, dp)
        if wp.static(BENDING):
            pq = flaps[e]
            if pq[0] >= 0:
                d = (x_pred[pq[0]] + h * a[pq[0]]) - (x_pred[pq[1]] + h * a[pq[1]])
                dp = (z[pq[0]] + b * p_old[pq[0]]) - (z[pq[1]] + b * p_old[pq[1]])
                bending_y[e] = psd_spring_apply(d, bending_rest_length[e], bending_stiffness, dp)

    @wp.kernel(enable_backward=False, module="unique")
    def tangent_apply(
        # Model:
        vertex_edge_start: wp.array(dtype=wp.int32),
        vertex_edges: wp.array(dtype=wp.int32),
        vertex_flap_start: wp.array(dtype=wp.int32),
        vertex_flaps: wp.array(dtype=wp.int32),
        mass_scale: float,
        h: float,
        # In:
        mass: wp.array(dtype=wp.float32),
        z: wp.array(dtype=wp.vec3),
        elastic_y: wp.array(dtype=wp.vec3),
        bending_y: wp.array(dtype=wp.vec3),
        scalars: wp.array(dtype=wp.float32),
        # In and out:
        p: wp.array(dtype=wp.vec3),
        # Out:
        q: wp.array(dtype=wp.vec3),
    ):
        """p = z + beta_cg p (in place, own vertex only) and q = J p."""
        i = wp.tid()
        pi = z[i] + scalars[BETA_CG] * p[i]
        p[i] = pi
        kp = wp.vec3(0.0)
        if wp.static(ELASTIC):
            kp += gather(vertex_edge_start, vertex_edges, elastic_y, i)
        if wp.static(BENDING):
            kp += gather(vertex_flap_start, vertex_flaps, bending_y, i)
        q[i] = (mass_scale * mass[i]) * pi + h * kp

    return implicit_forces, implicit_residual, hessian_apply, tangent_apply


@wp.kernel(enable_backward=False)
def cg_update(
    # In:
    preconditioner: wp.array(dtype=wp.mat33),
    p: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.vec3),
    scalars: wp.array(dtype=wp.float32),
    # In and out:
    delta: wp.array(dtype=wp.vec3),
    r: wp.array(dtype=wp.vec3),
    # Out:
    z: wp.array(dtype=wp.vec3),
):
    """delta += alpha p, r -= alpha q, z = P^-1 r."""
    i = wp.tid()
    alpha = scalars[ALPHA]
    delta[i] = delta[i] + alpha * p[i]
    ri = r[i] - alpha * q[i]
    r[i] = ri
    z[i] = preconditioner[i] * ri


@wp.kernel(enable_backward=False)
def cg_step_length(pq: wp.array(dtype=wp.float32), scalars: wp.array(dtype=wp.float32)):
    """alpha = (r . z) / (p . J p), 0 for a degenerate direction (one thread)."""
    alpha = float(0.0)
    if pq[0] > 0.0:
        alpha = scalars[RZ] / pq[0]
    scalars[ALPHA] = alpha


@wp.kernel(enable_backward=False)
def cg_check(
    rz_new: wp.array(dtype=wp.float32),
    tolerance_squared: float,
    max_iterations: int,
    scalars: wp.array(dtype=wp.float32),
    counters: wp.array(dtype=wp.int32),
    cg_active: wp.array(dtype=wp.int32),
):
    """After a CG iteration: beta_cg, the convergence test, the loop flag (one thread)."""
    rz = scalars[RZ]
    b = float(0.0)
    if rz > 0.0:
        b = rz_new[0] / rz
    scalars[BETA_CG] = b
    scalars[RZ] = rz_new[0]
    it = counters[CG_ITERATION] + 1
    counters[CG_ITERATION] = it
    counters[CG_TOTAL] = counters[CG_TOTAL] + 1
    active = int(1)
    if rz_new[0] <= tolerance_squared * scalars[RZ0] or it >= max_iterations or not wp.isfinite(rz_new[0]):
        active = 0
    cg_active[0] = active


@wp.kernel(enable_backward=False)
def newton_check(
    rr: wp.array(dtype=wp.float32),
    ff: wp.array(dtype=wp.float32),
    mm: wp.array(dtype=wp.float32),
    rz: wp.array(dtype=wp.float32),
    tolerance: float,
    max_iterations: int,
    scalars: wp.array(dtype=wp.float32),
    counters: wp.array(dtype=wp.int32),
    correction_above_rounding: wp.array(dtype=wp.int32),
    newton_active: wp.array(dtype=wp.int32),
    cg_active: wp.array(dtype=wp.int32),
):
    """After a residual evaluation: convergence, whether to iterate, the CG start (one thread).

    Converged when the relative residual |R| / (|F_s| + |M a|) (2-norms over all vertices;
    0 for a state at rest) is at most ``tolerance``, or when the last Newton correction
    moved no vertex by more than :data:`ROUNDING_ULPS` float32 units of its own coordinates
    (flagged per vertex by :func:`newton_apply`): there the float32 forces cannot resolve a
    smaller residual, and the positions are as accurate as float32 allows.
    """
    scale = wp.sqrt(ff[0]) + wp.sqrt(mm[0])
    rel = float(0.0)
    if scale > 0.0:
        rel = wp.sqrt(rr[0]) / scale
    if not wp.isfinite(rr[0]):
        rel = rr[0]
    scalars[RESIDUAL] = rel
    it = counters[NEWTON_ITERATION]
    converged = rel <= tolerance
    if it > 0 and correction_above_rounding[0] == 0:
        converged = True
    correction_above_rounding[0] = 0
    active = int(1)
    if converged or it >= max_iterations or not wp.isfinite(rel):
        active = 0
        if not converged:
            counters[FAILED_STEPS] = counters[FAILED_STEPS] + 1
        if not (rel <= scalars[MAX_RESIDUAL]):
            scalars[MAX_RESIDUAL] = rel
        if it > counters[MAX_NEWTON]:
            counters[MAX_NEWTON] = it
        counters[STEPS] = counters[STEPS] + 1
    else:
        counters[NEWTON_ITERATION] = it + 1
    newton_active[0] = active
    scalars[RZ] = rz[0]
    scalars[RZ0] = rz[0]
    scalars[BETA_CG] = 0.0
    counters[CG_ITERATION] = 0
    go = int(0)
    if active == 1 and rz[0] > 0.0:
        go = 1
    cg_active[0] = go


@wp.kernel(enable_backward=False)
def newton_start(counters: wp.array(dtype=wp.int32), newton_active: wp.array(dtype=wp.int32)):
    """Start a step's Newton loop (one thread)."""
    counters[NEWTON_ITERATION] = 0
    newton_active[0] = 1


ROUNDING_ULPS = wp.constant(4.0)
"""A Newton correction this many float32 units of a vertex's coordinates or less is rounding."""


@wp.kernel(enable_backward=False)
def newton_apply(
    h: float,
    x_pred: wp.array(dtype=wp.vec3),
    delta: wp.array(dtype=wp.vec3),
    a: wp.array(dtype=wp.vec3),
    correction_above_rounding: wp.array(dtype=wp.int32),
):
    """a += delta; flags a vertex whose position moves by more than float32 rounding."""
    i = wp.tid()
    d = delta[i]
    a_new = a[i] + d
    a[i] = a_new
    x = x_pred[i] + h * a_new
    size = wp.max(wp.max(wp.abs(x[0]), wp.abs(x[1])), wp.abs(x[2]))
    move = h * wp.max(wp.max(wp.abs(d[0]), wp.abs(d[1])), wp.abs(d[2]))
    if move > ROUNDING_ULPS * 1.1920929e-07 * size:
        correction_above_rounding[0] = 1


@wp.kernel(enable_backward=False)
def implicit_finish(
    h: float,
    gamma_dt: float,
    displacement_limit: float,
    # In:
    x: wp.array(dtype=wp.vec3),
    x_pred: wp.array(dtype=wp.vec3),
    v_pred: wp.array(dtype=wp.vec3),
    a: wp.array(dtype=wp.vec3),
    # Out:
    x_out: wp.array(dtype=wp.vec3),
    v_out: wp.array(dtype=wp.vec3),
    moved_too_far: wp.array(dtype=wp.int32),
):
    """x_{n+1} = x~ + beta dt^2 a_{n+1}, v_{n+1} = v~ + gamma dt a_{n+1}; the displacement monitor."""
    i = wp.tid()
    ai = a[i]
    x_new = x_pred[i] + h * ai
    x_out[i] = x_new
    v_out[i] = v_pred[i] + gamma_dt * ai
    if wp.length(x_new - x[i]) > displacement_limit:
        moved_too_far[0] = 1
