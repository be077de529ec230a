"""The pressure term (docs/model.md, *Forces*): a uniform pressure P inside the closed surface.

P [force / mm^2] (``[model] pressure``) pushes every triangle t outward with the force
P A_t n_t, shared by its three corners: on vertex i,

    f_i = (P / 6) sum over i's triangles (i, j, k) of (x_j - x_i) x (x_k - x_i),

(i, j, k) in the triangle's own (outward) order from i. It is minus the gradient of the energy
-P V, V = (1/6) sum_t x_0 . (x_1 x x_2) the volume the closed surface encloses. The step
evaluates the force per vertex at its positions (x~ explicitly, x~ + h a in a Newton
iteration), summing its triangles in list order (no atomics, so a run repeats bit for bit).
0, the default, leaves the term out of the kernels. On an open surface the force is the same
load on each triangle (a pressure difference across the sheet); -P V is then not its energy.

In the implicit step its stiffness K = -df/dx enters J p exactly (:func:`tangent`, the
derivative of the force in the CG direction u, which reads the direction of its triangles'
corners: ``DIRECTIONS``). K is symmetric but not positive semi-definite; its diagonal
block, (P / 6) sum (x_j - x_k) x, is skew, so its PSD part is 0 and the term adds nothing to
the block-Jacobi preconditioner. J = (1 + c gamma dt) M + beta dt^2 (K_springs + K) stays
positive definite, as CG needs, while beta dt^2 P l is small against the masses. Its
stiffness, of order P l against the springs' K / l, adds no stable-rate bound.
"""

from typing import Any

import warp as wp

from .newmark import predict_position

SWITCHES = ("pressure",)
"""The term's ``StepTerms`` field."""

PARAMS = {"pressure": "P [force / mm^2]."}
"""The term's ``WorldParams`` fields."""


def switches(model) -> dict[str, bool]:
    """The term's compile-time switch for a model: on where P != 0."""
    return {"pressure": model.pressure != 0.0}


def params(model, dt: float) -> dict[str, float]:
    """The term's ``WorldParams`` values for one world's step of ``dt``."""
    return {"pressure": model.pressure}


DIRECTIONS = True
"""Its implicit ``tangent`` reads the CG direction of other vertices (``kernels/implicit.py``)."""


@wp.func
def corners(model: Any, k: int):
    """The other two corners (j, l), in outward order, of the triangle ``vertex_triangles[k]``."""
    code = model.vertex_triangles[k]
    tri = model.faces[code // 3]
    corner = code % 3
    return tri[(corner + 1) % 3], tri[(corner + 2) % 3]


@wp.func
def explicit_force(model: Any, p: Any, pairs: Any, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                   a: wp.array(dtype=wp.vec3), i: int):
    """Vertex i's pressure force at the predicted positions x~ = x + dt v + dt^2 / 2 a of its
    triangles' corners, its triangles summed in list order [force units]."""
    dt = p.dt
    xi = predict_position(x[i], v[i], a[i], dt, 0.0)
    area2 = wp.vec3(0.0)
    for k in range(model.vertex_triangle_start[i], model.vertex_triangle_start[i + 1]):
        j, l = corners(model, k)
        xj = predict_position(x[j], v[j], a[j], dt, 0.0)
        xl = predict_position(x[l], v[l], a[l], dt, 0.0)
        area2 += wp.cross(xj - xi, xl - xi)
    return (p.pressure / 6.0) * area2


@wp.func
def implicit_force(model: Any, p: Any, pairs: Any, x_pred: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.vec3),
                   h: float, i: int):
    """Vertex i's pressure force at x = x~ + h a [force units]."""
    xi = x_pred[i] + h * a[i]
    area2 = wp.vec3(0.0)
    for k in range(model.vertex_triangle_start[i], model.vertex_triangle_start[i + 1]):
        j, l = corners(model, k)
        area2 += wp.cross((x_pred[j] + h * a[j]) - xi, (x_pred[l] + h * a[l]) - xi)
    return (p.pressure / 6.0) * area2


@wp.func
def tangent(model: Any, p: Any, pairs: Any, x_pred: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.vec3), h: float,
            direction: wp.array(dtype=wp.vec3), i: int):
    """Vertex i's part of K u, K = -df/dx the pressure's stiffness at x = x~ + h a and u the CG
    ``direction``: -(P / 6) sum of (u_j - u_i) x (x_l - x_i) + (x_j - x_i) x (u_l - u_i)."""
    xi = x_pred[i] + h * a[i]
    ui = direction[i]
    d = wp.vec3(0.0)
    for k in range(model.vertex_triangle_start[i], model.vertex_triangle_start[i + 1]):
        j, l = corners(model, k)
        d += wp.cross(direction[j] - ui, (x_pred[l] + h * a[l]) - xi) + wp.cross((x_pred[j] + h * a[j]) - xi, direction[l] - ui)
    return -(p.pressure / 6.0) * d


ENERGY = "pressure"
"""The name of the term's energy (``cortexwarp.stability.energy``)."""
ENERGY_OVER = "triangles"
"""The elements its energy is summed over."""


def energy_constant(model) -> float:
    """The energy's constant: P."""
    return model.pressure


@wp.func
def energy(model: Any, constant: wp.float64, state: Any, t: int):
    """Triangle t's part of -P V, -P x_0 . (x_1 x x_2) / 6 (``constant`` = P), in float64 [energy units]."""
    tri = model.faces[t]
    x0 = wp.vec3d(state.x[tri[0]])
    x1 = wp.vec3d(state.x[tri[1]])
    x2 = wp.vec3d(state.x[tri[2]])
    return -constant * wp.dot(x0, wp.cross(x1, x2)) / wp.float64(6.0)
