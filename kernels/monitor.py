"""Cheap device-side checks on the state."""

import warp as wp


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
