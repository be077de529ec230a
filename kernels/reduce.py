"""Dot products of vec3 arrays in a fixed order, without atomics or scratch allocation.

One dot product per world of a batch (each world a contiguous range of the arrays; a
single scene is one world) in three plain launches: ``PARTIALS`` threads per world each
sum a strided slice of the world's range in float64, ``GROUPS`` threads per world sum
those in groups, one thread per world sums its groups. The order of every addition is
fixed and depends only on the world's own range, so a world's result repeats bit for bit
on any device, alone or in a batch, and no launch allocates memory, so the reduction can
sit inside conditional CUDA graph bodies (``wp.capture_while``). A world whose flag is
not 1 is skipped (its result is left as it was): a world that has converged costs
nothing while the others iterate.
"""

import numpy as np
import warp as wp

PARTIALS = wp.constant(1024)
GROUPS = wp.constant(32)


@wp.kernel(enable_backward=False)
def dot_partials(
    start: wp.array(dtype=wp.int32),
    running: wp.array(dtype=wp.int32),
    a: wp.array(dtype=wp.vec3),
    b: wp.array(dtype=wp.vec3),
    partial: wp.array(dtype=wp.float64),
):
    """partial[w, t] = sum over i = start[w] + t, start[w] + t + PARTIALS, ... < start[w + 1] of a_i . b_i (float64)."""
    t = wp.tid()
    w = t // PARTIALS
    if running[w] != 1:
        return
    s = wp.float64(0.0)
    for i in range(start[w] + t - w * PARTIALS, wp.min(start[w + 1], a.shape[0]), PARTIALS):
        s += wp.float64(wp.dot(a[i], b[i]))
    partial[t] = s


@wp.kernel(enable_backward=False)
def sum_groups(running: wp.array(dtype=wp.int32), partial: wp.array(dtype=wp.float64), group: wp.array(dtype=wp.float64)):
    """group[w, g] = sum of world w's partial[g * PARTIALS / GROUPS : (g + 1) * PARTIALS / GROUPS]."""
    t = wp.tid()
    w = t // GROUPS
    if running[w] != 1:
        return
    size = PARTIALS // GROUPS
    first = w * PARTIALS + (t - w * GROUPS) * size
    s = wp.float64(0.0)
    for k in range(first, first + size):
        s += partial[k]
    group[t] = s


@wp.kernel(enable_backward=False)
def sum_final(running: wp.array(dtype=wp.int32), group: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.float32)):
    """out[w] = sum of world w's groups, rounded to float32 (one thread per world)."""
    w = wp.tid()
    if running[w] != 1:
        return
    s = wp.float64(0.0)
    for g in range(w * GROUPS, (w + 1) * GROUPS):
        s += group[g]
    out[w] = wp.float32(s)


class Dot:
    """``dot(a, b, out, running)``: out[w] = sum of a_i . b_i over world w's range, for each world
    w whose ``running[w]`` is 1 (None: every world), with its scratch allocated once.

    ``world_start``: (B + 1,) prefix sums of the worlds' sizes; None: one world, the whole array.
    """

    def __init__(self, device, world_start=None):
        self.device = device
        if world_start is None:
            world_start = [0, np.iinfo(np.int32).max]  # clipped to the array's length
        self.num_worlds = len(world_start) - 1
        self._start = wp.array(np.asarray(world_start, dtype=np.int32), dtype=wp.int32, device=device)
        self._all = wp.ones(self.num_worlds, dtype=wp.int32, device=device)
        self._partial = wp.zeros(self.num_worlds * PARTIALS, dtype=wp.float64, device=device)
        self._group = wp.zeros(self.num_worlds * GROUPS, dtype=wp.float64, device=device)

    def __call__(self, a: wp.array, b: wp.array, out: wp.array, running: wp.array | None = None) -> None:
        d, B = self.device, self.num_worlds
        running = self._all if running is None else running
        wp.launch(dot_partials, dim=B * PARTIALS, inputs=[self._start, running, a, b], outputs=[self._partial], device=d)
        wp.launch(sum_groups, dim=B * GROUPS, inputs=[running, self._partial], outputs=[self._group], device=d)
        wp.launch(sum_final, dim=B, inputs=[running, self._group], outputs=[out], device=d)
