"""The growth term (docs/model.md, *Growth and plasticity*): logistic growth of the triangles'
rest areas, exact over each step, and the growth of the rest lengths it implies.

Triangle t grows with rate m_t [1 / time] toward its carrying capacity k_t [mm^2]; an edge
scales its rest lengths by s_e = sqrt(mean g_t) over its triangles, g_t = A_t(new) / A_t(old).
Growth does not depend on positions; ``rest_state.py`` composes it with plasticity. A model
whose every triangle has m = 0 leaves the term out of the kernels.
"""

import warp as wp


SWITCHES = ("growth",)
"""The term's ``StepTerms`` field."""

PARAMS = {}
"""None: its constants are per triangle (``ModelArrays.growth_rate``, ``carrying_capacity``)."""


def switches(model) -> dict[str, bool]:
    """The term's compile-time switch for a model: on where some triangle has m != 0."""
    return {"growth": model.has_growth}


def params(model, dt: float) -> dict[str, float]:
    """The term's ``WorldParams`` values: none."""
    return {}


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
    a1 = float(1.0)
    a1_new = float(1.0)
    if tri[1] >= 0:
        a1 = rest_area[tri[1]]
        a1_new = logistic_area(a1, growth_rate[tri[1]], carrying_capacity[tri[1]], dt)
        if (owns & 2) != 0:
            rest_area_out[tri[1]] = a1_new
    return length_scale(a0, a0_new, a1, a1_new, tri[1] >= 0)


@wp.func
def length_scale(a0: float, a0_new: float, a1: float, a1_new: float, two: bool):
    """s_e = sqrt(mean g_t) of an edge with one or ``two`` triangles, g_t = A_t(new) / A_t(old)."""
    g = a0_new / a0
    if two:
        g = 0.5 * (g + a1_new / a1)
    return wp.sqrt(g)


@wp.func
def grown_length_scale(
    e: int,
    edge_triangles: wp.array(dtype=wp.vec2i),
    rest_area: wp.array(dtype=wp.float32),
    rest_area_out: wp.array(dtype=wp.float32),
):
    """s_e of edge e once :func:`grow_edge_triangles` has written this step's rest areas (the same value it returned)."""
    tri = edge_triangles[e]
    a1 = float(1.0)
    a1_new = float(1.0)
    if tri[1] >= 0:
        a1 = rest_area[tri[1]]
        a1_new = rest_area_out[tri[1]]
    return length_scale(rest_area[tri[0]], rest_area_out[tri[0]], a1, a1_new, tri[1] >= 0)
