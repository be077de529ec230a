"""Cheap device-side checks on the state, and the stability monitor's sums per world."""

import warp as wp

from . import masses
from .worlds import ModelArrays, StateArrays


@wp.kernel(enable_backward=False)
def flag_non_finite(
    # State in:
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    # Out:
    flag: wp.array(dtype=wp.int32),
):
    """Sets ``flag[0] = 1`` if any position or velocity component is NaN or infinite."""
    i = wp.tid()
    if not (wp.isfinite(x[i]) and wp.isfinite(v[i])):
        flag[0] = 1


@wp.kernel(enable_backward=False)
def flag_non_finite_worlds(
    # Model:
    vertex_world: wp.array(dtype=wp.int32),
    # State in:
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    # Out:
    flag: wp.array(dtype=wp.int32),
):
    """Sets ``flag[w] = 1`` if a position or velocity component of a vertex of world w is NaN or infinite."""
    i = wp.tid()
    if not (wp.isfinite(x[i]) and wp.isfinite(v[i])):
        flag[vertex_world[i]] = 1


PARTIALS = wp.constant(256)
"""Threads per world that sum a strided slice of its elements (:func:`monitor_partials`)."""
SUMS = wp.constant(3)
"""The monitor's sums per world: kinetic energy, elastic rest lengths, interior bending rest lengths."""


@wp.kernel(enable_backward=False)
def monitor_partials(
    # Model:
    model: ModelArrays,
    vertex_start: wp.array(dtype=wp.int32),
    edge_start: wp.array(dtype=wp.int32),
    density: wp.array(dtype=wp.float64),
    # State in:
    state: StateArrays,
    # Out:
    partial: wp.array(dtype=wp.float64, ndim=2),
):
    """Thread k of world w (t = w PARTIALS + k) sums, in float64, world w's vertices
    vertex_start[w] + k, + 2 PARTIALS, ... : their kinetic energies (``masses.energy``, rho =
    ``density[w]``) into ``partial[t, 0]``; and its edges from edge_start[w] + k likewise: their
    rest lengths into ``partial[t, 1]`` and the bending rest lengths of the interior ones into
    ``partial[t, 2]``. The order depends only on the world's own ranges."""
    t = wp.tid()
    w = t // PARTIALS
    k = t - w * PARTIALS
    kinetic = wp.float64(0.0)
    for i in range(vertex_start[w] + k, vertex_start[w + 1], PARTIALS):
        kinetic += masses.energy(model, density[w], state, i)
    rest = wp.float64(0.0)
    bending = wp.float64(0.0)
    for e in range(edge_start[w] + k, edge_start[w + 1], PARTIALS):
        rest += wp.float64(state.rest_length[e])
        if model.flaps[e][0] >= 0:
            bending += wp.float64(state.bending_rest_length[e])
    partial[t, 0] = kinetic
    partial[t, 1] = rest
    partial[t, 2] = bending


@wp.kernel(enable_backward=False)
def monitor_totals(
    partial: wp.array(dtype=wp.float64, ndim=2),
    # Out:
    total: wp.array(dtype=wp.float64, ndim=2),
):
    """total[w, s] = world w's partial sums of kind s, added in thread order (one thread per world)."""
    w = wp.tid()
    for s in range(SUMS):
        value = wp.float64(0.0)
        for k in range(PARTIALS):
            value += partial[w * PARTIALS + k, s]
        total[w, s] = value
