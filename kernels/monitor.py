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
