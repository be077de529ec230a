"""The masses term (docs/model.md, *The step*): lumped vertex masses from the rest areas.

Vertex i has mass m_i = rho A_i / 3, A_i the sum of the rest areas of its triangles, taken
from the rest areas a step starts from (the areas of the last rest-state update). Masses are
not stored: each step computes them again, so growth changes them with no extra pass.
Units: rho [mass / mm^2], areas [mm^2].
"""

from typing import Any

import numpy as np
import warp as wp


SWITCHES = ()
"""None: every step has masses."""

PARAMS = {"density": "rho [mass / mm^2]."}
"""The term's ``WorldParams`` fields."""


def switches(model) -> dict[str, bool]:
    """The term's compile-time switches for a model: none, every step has masses."""
    return {}


def params(model, dt: float) -> dict[str, float]:
    """The term's ``WorldParams`` values for one world's step of ``dt``."""
    return {"density": model.density}


@wp.func
def vertex_area(
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    rest_area: wp.array(dtype=wp.float32),
    i: int,
):
    """A_i: the sum of vertex i's triangles' rest areas, in list order [mm^2]."""
    area = float(0.0)
    for k in range(vertex_triangle_start[i], vertex_triangle_start[i + 1]):
        area += rest_area[vertex_triangles[k] // 3]
    return area


@wp.func
def mass(density: float, area: float):
    """m_i = rho A_i / 3 [mass]."""
    return density * area / 3.0


ENERGY = "kinetic"
"""The name of the term's energy (``cortexwarp.stability.energy``)."""
ENERGY_OVER = "vertices"
"""The elements its energy is summed over."""


def energy_constant(model) -> float:
    """The energy's constant: rho."""
    return model.density


@wp.func
def energy(model: Any, constant: wp.float64, state: Any, i: int):
    """1/2 m_i |v_i|^2 of vertex i in float64 [energy units], its mass (``constant`` = rho) summed in float64."""
    area = wp.float64(0.0)
    for k in range(model.vertex_triangle_start[i], model.vertex_triangle_start[i + 1]):
        area += wp.float64(state.rest_area[model.vertex_triangles[k] // 3])
    vi = wp.vec3d(state.v[i])
    return wp.float64(0.5) * (constant * area / wp.float64(3.0)) * wp.dot(vi, vi)


def host_masses(faces: np.ndarray, rest_area: np.ndarray, density: float, num_vertices: int) -> np.ndarray:
    """(V,) float64 m_i = rho A_i / 3 from (T, 3) ``faces`` and (T,) ``rest_area``, on the host
    (the stable-dt bound, ``cortexwarp/stability.py``)."""
    area = np.bincount(faces.reshape(-1), weights=np.repeat(rest_area.astype(np.float64) / 3.0, 3), minlength=num_vertices)
    return density * area
