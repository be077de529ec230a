"""The rest-state update (kernels/rest_state.py): the refresh around moved vertices is the update's own arithmetic."""

from __future__ import annotations

import numpy as np
import warp as wp

import cortexwarp as cw
from cortexwarp.kernels.rest_state import refresh_kernel

DT = 0.05


def _update(sim, kernel, src, dst, x, put_back):
    m = sim.model
    wp.launch(
        kernel,
        dim=m.num_edges,
        inputs=[m.arrays, sim.solver.params(DT), x, src.rest_length, src.bending_rest_length, src.rest_area, put_back],
        outputs=[dst.rest_length, dst.bending_rest_length, dst.rest_area],
        device=m.device,
    )


def test_refresh_around_moved_vertices_redoes_the_update_there(device):
    """Update the rest state at positions x, move some vertices, refresh around them: each spring
    and flap with a moved end has the rest length the update gives at the moved positions, bit for
    bit (growth read back, plasticity redone), and every other one keeps the first update's."""
    mesh = cw.make_phantom(subdivisions=1, seed=4)
    p = mesh.vertices[mesh.faces]
    mean_area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).mean()
    model = {"growth_rate": 0.2, "carrying_capacity": 10.0 * mean_area, "elastic_relaxation_time": 2.0, "bending_relaxation_time": 3.0}
    sim = cw.Simulation(cw.Scene(mesh=mesh, model=model, solver={"dt": DT}), device=device)
    sim.step(10)
    terms = sim.solver.terms
    assert terms.growth and terms.elastic_plasticity and terms.bending_plasticity
    start = sim.device_state
    x = start.x.numpy()
    V = len(x)
    rng = np.random.default_rng(5)
    moved = np.zeros(V, dtype=np.int32)
    moved[rng.choice(V, size=V // 5, replace=False)] = 1
    x_moved = x + (moved[:, None] * rng.normal(scale=0.05, size=(V, 3))).astype(np.float32)
    d = sim.model.device
    x_dev, x_moved_dev = wp.array(x, dtype=wp.vec3, device=d), wp.array(x_moved, dtype=wp.vec3, device=d)
    flags = wp.array(moved, dtype=wp.int32, device=d)

    whole = refresh_kernel(terms)
    at_x, at_moved = start.clone(), start.clone()
    _update(sim, whole, start, at_x, x_dev, None)
    _update(sim, whole, start, at_moved, x_moved_dev, None)
    refreshed = at_x.clone()
    _update(sim, refresh_kernel(terms, moved=True), start, refreshed, x_moved_dev, flags)

    t = sim.model.topology
    touched = moved[t.edges].any(axis=1)
    interior = t.flaps[:, 0] >= 0
    flap_touched = interior & moved[np.where(interior[:, None], t.flaps, 0)].any(axis=1)
    for name, near in (("rest_length", touched), ("bending_rest_length", flap_touched)):
        got, first, redone = (getattr(s, name).numpy() for s in (refreshed, at_x, at_moved))
        assert np.array_equal(got[near], redone[near]), name
        assert np.array_equal(got[~near], first[~near]), name
        # The moves changed those lengths: the test can tell a refresh from none.
        assert np.mean(first[near] != redone[near]) > 0.99, name
    assert np.array_equal(refreshed.rest_area.numpy(), at_x.rest_area.numpy())
    assert not np.array_equal(at_x.rest_area.numpy(), start.rest_area.numpy())
