"""Logistic growth of the triangles' rest areas (spec: eq. (5), exact solution per step)."""

import warp as wp


@wp.func
def logistic_area(area: float, growth_rate: float, carrying_capacity: float, dt: float):
    """A <- k / (1 + (k / A - 1) exp(-m dt))  [mm^2]; m [1 / time], k [mm^2]."""
    return carrying_capacity / (1.0 + (carrying_capacity / area - 1.0) * wp.exp(-growth_rate * dt))


@wp.func
def grow_edge_triangles(
    e: int,
    edge_triangles: wp.array(dtype=wp.vec2i),
    edge_owns: wp.array(dtype=wp.int32),
    growth_rate: wp.array(dtype=wp.float32),
    carrying_capacity: wp.array(dtype=wp.float32),
    rest_area: wp.array(dtype=wp.float32),
    rest_area_out: wp.array(dtype=wp.float32),
    dt: float,
):
    """Grow the rest areas of edge e's triangles; return the edge's length scale s_e = sqrt(mean g_t).

    g_t = A_t(new) / A_t(old). The new area of a triangle is written by the one edge that owns it
    (bit s of ``edge_owns[e]`` for ``edge_triangles[e, s]``), so every triangle is written once.
    """
    tri = edge_triangles[e]
    owns = edge_owns[e]
    a0 = rest_area[tri[0]]
    a0_new = logistic_area(a0, growth_rate[tri[0]], carrying_capacity[tri[0]], dt)
    if (owns & 1) != 0:
        rest_area_out[tri[0]] = a0_new
    g = a0_new / a0
    if tri[1] >= 0:
        a1 = rest_area[tri[1]]
        a1_new = logistic_area(a1, growth_rate[tri[1]], carrying_capacity[tri[1]], dt)
        if (owns & 2) != 0:
            rest_area_out[tri[1]] = a1_new
        g = 0.5 * (g + a1_new / a1)
    return wp.sqrt(g)
