"""Per-element energies of a state, for the stability monitor.

Every value is computed in float64 from the float32 state by the terms' own energy functions
(``masses.py``, ``elastic.py``, ``bending.py``, ``pressure.py``) and written to its own slot
(one thread per vertex, edge or triangle, no atomics); the sums are taken on the host, so the totals are repeatable bit
for bit on every device.
"""

import warp as wp

from . import bending, elastic, masses, pressure


@wp.kernel(enable_backward=False)
def vertex_kinetic_energy(
    # Model:
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    density: wp.float64,
    # State in:
    v: wp.array(dtype=wp.vec3),
    rest_area: wp.array(dtype=wp.float32),
    # Out:
    kinetic: wp.array(dtype=wp.float64),
):
    """kinetic[i] = 1/2 m_i |v_i|^2 with m_i = density * (sum of the vertex's triangles' rest areas) / 3."""
    i = wp.tid()
    kinetic[i] = masses.kinetic_energy(vertex_triangle_start, vertex_triangles, density, rest_area, v[i], i)


@wp.kernel(enable_backward=False)
def edge_spring_energy(
    # Model:
    edges: wp.array(dtype=wp.vec2i),
    flaps: wp.array(dtype=wp.vec2i),
    elastic_stiffness: wp.float64,
    bending_stiffness: wp.float64,
    # State in:
    x: wp.array(dtype=wp.vec3),
    rest_length: wp.array(dtype=wp.float32),
    bending_rest_length: wp.array(dtype=wp.float32),
    # Out:
    elastic_energy: wp.array(dtype=wp.float64),
    bending_energy: wp.array(dtype=wp.float64),
):
    """elastic_energy[e]: the edge spring's energy; bending_energy[e]: the flap spring's (0 on a boundary edge)."""
    e = wp.tid()
    elastic_energy[e] = elastic.energy(edges, x, rest_length, elastic_stiffness, e)
    bending_energy[e] = bending.energy(flaps, x, bending_rest_length, bending_stiffness, e)


@wp.kernel(enable_backward=False)
def triangle_pressure_energy(
    # Model:
    faces: wp.array(dtype=wp.vec3i),
    pressure_value: wp.float64,
    # State in:
    x: wp.array(dtype=wp.vec3),
    # Out:
    energy: wp.array(dtype=wp.float64),
):
    """energy[t]: triangle t's part of the pressure energy -P V."""
    t = wp.tid()
    energy[t] = pressure.energy(faces, x, pressure_value, t)
