"""The fixed-order dot product used inside the implicit solver's device loops."""

import numpy as np
import pytest
import warp as wp

from cortexwarp.kernels.reduce import PARTIALS, Dot


@pytest.mark.parametrize("n", [1, 7, PARTIALS - 1, PARTIALS + 3, 20_000])
def test_dot_matches_float64(device, n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(n, 3)).astype(np.float32)
    b = rng.normal(size=(n, 3)).astype(np.float32)
    out = wp.zeros(1, dtype=wp.float32, device=device)
    dot = Dot(device)
    dot(wp.array(a, dtype=wp.vec3, device=device), wp.array(b, dtype=wp.vec3, device=device), out)
    exact = float(np.sum(a.astype(np.float64) * b.astype(np.float64)))
    assert out.numpy()[0] == pytest.approx(exact, rel=2e-6, abs=1e-6)


def test_dot_repeats_bit_for_bit_and_works_in_a_graph(device):
    rng = np.random.default_rng(3)
    a = wp.array(rng.normal(size=(5000, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    dot = Dot(device)
    first, again = (wp.zeros(1, dtype=wp.float32, device=device) for _ in range(2))
    dot(a, a, first)
    wp.capture_begin(device=device)
    try:
        dot(a, a, again)
    finally:
        graph = wp.capture_end(device=device)
    wp.capture_launch(graph)
    assert first.numpy()[0] == again.numpy()[0] > 0
