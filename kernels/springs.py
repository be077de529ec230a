"""The spring law shared by the elastic term (``elastic.py``) and the bending term
(``bending.py``): docs/model.md, *Forces*.

For a pair (i, j) with d = x_i - x_j, l = |d| and rest length L, the force on i is
f_i = -K (l - L) / l^2 d and f_j = -f_i. Its energy is K (l - L - L ln(l / L)). Its
Jacobian -df/dd = H = K [(l - L) / l^2 (I - u u^T) + L / l^2 u u^T], u = d / l, is made
positive semi-definite by clamping the transverse eigenvalue (l - L) / l^2 (negative for a
compressed spring) to 0; the axial one, L / l^2, is always positive. A term module applies
this law to its own pairs, rest lengths and stiffness.
"""

import numpy as np
import warp as wp


@wp.func
def spring_force(d: wp.vec3, length: float, rest_length: float, stiffness: float):
    """Force on the first end of a spring [force units]; ``d`` points from the second end to the first."""
    return d * (-stiffness * (length - rest_length) / (length * length))


@wp.func
def pair_force(xi: wp.vec3, xj: wp.vec3, rest_length: float, stiffness: float):
    """(force on the first end, current length) of the spring between xi and xj [force units, mm]."""
    d = xi - xj
    length = wp.length(d)
    return spring_force(d, length, rest_length, stiffness), length


@wp.func
def gather(
    start: wp.array(dtype=wp.int32),
    codes: wp.array(dtype=wp.int32),
    forces: wp.array(dtype=wp.vec3),
    i: int,
):
    """Sum of the forces on vertex i of its pairs, in list order: +f where it is the first end, -f the second.

    ``codes[start[i] .. start[i + 1]]`` are 2 e + side for vertex i's pairs; ``forces[e]`` is
    the force on the first end of pair e. A fixed order and no atomics: a run repeats bit for bit.
    """
    force = wp.vec3(0.0)
    for k in range(start[i], start[i + 1]):
        code = codes[k]
        f = forces[code >> 1]
        if (code & 1) != 0:
            force -= f
        else:
            force += f
    return force


@wp.func
def gather_pair_forces(
    start: wp.array(dtype=wp.int32),
    codes: wp.array(dtype=wp.int32),
    pairs: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=wp.float32),
    stiffness: float,
    x: wp.array(dtype=wp.vec3),
    i: int,
):
    """Spring force on vertex i from its pairs at positions ``x``, each force computed in place:
    :func:`gather`'s sum, in its order and to its bits (force + (-1) f is force - f exactly), for the
    differentiable step (``adjoint.py``), which evaluates the forces per vertex in one kernel."""
    force = wp.vec3(0.0)
    for k in range(start[i], start[i + 1]):
        code = codes[k]
        e = code >> 1
        ij = pairs[e]
        f, length = pair_force(x[ij[0]], x[ij[1]], rest[e], stiffness)
        sign = 1.0 - 2.0 * float(code & 1)
        force = force + sign * f
    return force


@wp.func
def strain_energy(s: wp.float64):
    """s - ln(1 + s) [dimensionless] for s > -1, to a relative error below 1e-12.

    For |s| < 1e-3 the difference is taken from its series, s^2/2 - s^3/3 + ... - s^7/7, so
    that a spring near rest (E ~ K L s^2 / 2) does not lose its digits to cancellation.
    """
    if wp.abs(s) < wp.float64(1.0e-3):
        c = wp.float64(1.0) / wp.float64(6.0) - s / wp.float64(7.0)
        c = wp.float64(0.2) - s * c
        c = wp.float64(0.25) - s * c
        c = wp.float64(1.0) / wp.float64(3.0) - s * c
        return s * s * (wp.float64(0.5) - s * c)
    return s - wp.log(wp.float64(1.0) + s)


@wp.func
def pair_energy(xi: wp.vec3, xj: wp.vec3, rest_length: wp.float32, stiffness: wp.float64):
    """Energy K (l - L - L ln(l / L)) = K L (s - ln(1 + s)), s = (l - L) / L, of the spring
    between xi and xj, in float64 [energy units]; 0 for stiffness 0 whatever its length."""
    if stiffness == wp.float64(0.0):
        return wp.float64(0.0)
    d = wp.vec3d(xi) - wp.vec3d(xj)
    length = wp.length(d)
    rest = wp.float64(rest_length)
    return stiffness * rest * strain_energy((length - rest) / rest)


@wp.func
def psd_spring_apply(d: wp.vec3, rest: float, stiffness: float, p: wp.vec3):
    """H p for the PSD-projected stiffness block of a spring with end difference d."""
    l2 = wp.dot(d, d)
    length = wp.sqrt(l2)
    u = d / length
    along = wp.dot(u, p)
    transverse = wp.max(length - rest, 0.0) / l2
    return stiffness * (transverse * (p - along * u) + (rest / l2) * along * u)


@wp.func
def psd_spring_block(d: wp.vec3, rest: float, stiffness: float):
    """The PSD-projected 3x3 stiffness block of a spring with end difference d."""
    l2 = wp.dot(d, d)
    length = wp.sqrt(l2)
    u = d / length
    uu = wp.outer(u, u)
    transverse = wp.max(length - rest, 0.0) / l2
    return stiffness * (transverse * (wp.identity(n=3, dtype=float) - uu) + (rest / l2) * uu)


def stable_rates(x: np.ndarray, pairs: np.ndarray, rest: np.ndarray, stiffness: float, num_vertices: int) -> np.ndarray:
    """(V,) float64: per vertex, the sum over its springs of each spring's largest PSD-projected
    Hessian eigenvalue k_e = K max(L, l - L) / l^2 [force / mm], for the stable-dt bound
    (``cortexwarp/stability.py``, :func:`~cortexwarp.stability.estimate_stable_dt`).

    ``x``: (V, 3) float64 positions; ``pairs``: (P, 2) end points; ``rest``: (P,) float64 rest lengths.
    """
    d = x[pairs[:, 0]] - x[pairs[:, 1]]
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    k = stiffness * np.maximum(rest, length - rest) / (length * length)
    return np.bincount(pairs[:, 0], weights=k, minlength=num_vertices) + np.bincount(
        pairs[:, 1], weights=k, minlength=num_vertices
    )


@wp.func
def gather_psd_block(
    block: wp.mat33,
    start: wp.array(dtype=wp.int32),
    codes: wp.array(dtype=wp.int32),
    pairs: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=wp.float32),
    stiffness: float,
    x_pred: wp.array(dtype=wp.vec3),
    a: wp.array(dtype=wp.vec3),
    h: float,
    xi: wp.vec3,
    i: int,
):
    """``block`` plus the PSD stiffness blocks of vertex i's pairs at x = x~ + h a, in list order
    (the implicit step's block-Jacobi preconditioner; ``xi`` is vertex i's x)."""
    for k in range(start[i], start[i + 1]):
        code = codes[k]
        e = code >> 1
        j = pairs[e][1 - (code & 1)]
        block += psd_spring_block(xi - (x_pred[j] + h * a[j]), rest[e], stiffness)
    return block
