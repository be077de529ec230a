"""The pressure term (docs/model.md, *Forces*): a uniform pressure P inside the closed surface.

P [force / mm^2] (``[model] pressure``) pushes every triangle t outward with the force
P A_t n_t, shared by its three corners: on vertex i,

    f_i = (P / 6) sum over i's triangles (i, j, k) of (x_j - x_i) x (x_k - x_i),

(i, j, k) in the triangle's own (outward) order from i. It is minus the gradient of the energy
-P V, V = (1/6) sum_t x_0 . (x_1 x x_2) the volume the closed surface encloses. The explicit
step evaluates the force per vertex at the predicted positions x~ of its triangles' corners,
summing its triangles in list order (no atomics, so a run repeats bit for bit). 0, the
default, leaves the term out of the kernels.

The implicit step does not have the term: its Hessian is not positive semi-definite, so the
step's PSD preconditioner and its J p would need a projection of it that is not built; a
scene with P != 0 and the implicit integrator is an input error. Its stiffness, of order
P l against the springs' K / l, adds no stable-rate bound.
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


@wp.func
def explicit_force(model: Any, p: Any, pairs: Any, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                   a: wp.array(dtype=wp.vec3), i: int):
    """Vertex i's pressure force at the predicted positions x~ = x + dt v + dt^2 / 2 a of its
    triangles' corners, its triangles summed in list order [force units]."""
    dt = p.dt
    xi = predict_position(x[i], v[i], a[i], dt, 0.0)
    area2 = wp.vec3(0.0)
    for k in range(model.vertex_triangle_start[i], model.vertex_triangle_start[i + 1]):
        code = model.vertex_triangles[k]
        tri = model.faces[code // 3]
        corner = code % 3
        j = tri[(corner + 1) % 3]
        l = tri[(corner + 2) % 3]
        xj = predict_position(x[j], v[j], a[j], dt, 0.0)
        xl = predict_position(x[l], v[l], a[l], dt, 0.0)
        area2 += wp.cross(xj - xi, xl - xi)
    return (p.pressure / 6.0) * area2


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
