"""Dot products of vec3 arrays in a fixed order, without atomics or scratch allocation.

Three plain launches: ``PARTIALS`` threads each sum a strided slice in float64,
``GROUPS`` threads sum those in groups, one thread sums the groups. The order of
every addition is fixed, so the result repeats bit for bit on any device, and no
launch allocates memory, so the reduction can sit inside conditional CUDA graph
bodies (``wp.capture_while``).
"""

import warp as wp

PARTIALS = wp.constant(1024)
GROUPS = wp.constant(32)


@wp.kernel(enable_backward=False)
def dot_partials(
    a: wp.array(dtype=wp.vec3),
    b: wp.array(dtype=wp.vec3),
    partial: wp.array(dtype=wp.float64),
):
    """partial[t] = sum over i = t, t + PARTIALS, ... of a_i . b_i (float64)."""
    t = wp.tid()
    s = wp.float64(0.0)
    for i in range(t, a.shape[0], PARTIALS):
        s += wp.float64(wp.dot(a[i], b[i]))
    partial[t] = s


@wp.kernel(enable_backward=False)
def sum_groups(partial: wp.array(dtype=wp.float64), group: wp.array(dtype=wp.float64)):
    """group[g] = sum of partial[g * PARTIALS / GROUPS : (g + 1) * PARTIALS / GROUPS]."""
    g = wp.tid()
    size = PARTIALS // GROUPS
    s = wp.float64(0.0)
    for k in range(g * size, (g + 1) * size):
        s += partial[k]
    group[g] = s


@wp.kernel(enable_backward=False)
def sum_final(group: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.float32)):
    """out[0] = sum of the groups, rounded to float32 (one thread)."""
    s = wp.float64(0.0)
    for g in range(GROUPS):
        s += group[g]
    out[0] = wp.float32(s)


class Dot:
    """``dot(a, b, out)``: out[0] = sum_i a_i . b_i, with its scratch allocated once."""

    def __init__(self, device):
        self.device = device
        self._partial = wp.zeros(PARTIALS, dtype=wp.float64, device=device)
        self._group = wp.zeros(GROUPS, dtype=wp.float64, device=device)

    def __call__(self, a: wp.array, b: wp.array, out: wp.array) -> None:
        d = self.device
        wp.launch(dot_partials, dim=PARTIALS, inputs=[a, b], outputs=[self._partial], device=d)
        wp.launch(sum_groups, dim=GROUPS, inputs=[self._partial], outputs=[self._group], device=d)
        wp.launch(sum_final, dim=1, inputs=[self._group], outputs=[out], device=d)
