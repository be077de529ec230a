"""The pressure term (kernels/pressure.py): its force against finite differences of its energy
and against the float64 reference, its implicit tangent against differences of its force, runs
against the reference and across the integrators, batches, and the gradient that refuses it."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

import cortexwarp as cw
import reference as ref
from cortexwarp.batch import Batch
from cortexwarp.errors import CortexwarpError
from cortexwarp.gradient import RunGradient
from cortexwarp.kernels import pressure
from cortexwarp.kernels.energy import KERNELS
from cortexwarp.kernels.worlds import ModelArrays, PairForces, StateArrays, WorldParams
from cortexwarp.model import Model

P = 0.3


@wp.kernel(enable_backward=False)
def _pressure_forces(model: ModelArrays, p: WorldParams, pairs: PairForces, x: wp.array(dtype=wp.vec3),
                     v: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = pressure.explicit_force(model, p, pairs, x, v, a, i)


@wp.kernel(enable_backward=False)
def _pressure_tangent(model: ModelArrays, p: WorldParams, pairs: PairForces, x_pred: wp.array(dtype=wp.vec3),
                      a: wp.array(dtype=wp.vec3), h: float, u: wp.array(dtype=wp.vec3),
                      force: wp.array(dtype=wp.vec3), ku: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    force[i] = pressure.implicit_force(model, p, pairs, x_pred, a, h, i)
    ku[i] = pressure.tangent(model, p, pairs, x_pred, a, h, u, i)


def _model(x, faces, device):
    mesh = cw.TriangleMesh(x, faces)
    params = cw.Scene(mesh=mesh, model={"pressure": P}).model
    return Model.from_mesh(mesh, params, device)


def _device_forces(model, x, v, a, dt):
    """The explicit step's pressure force per vertex at x~ = x + dt v + dt^2 / 2 a, (V, 3) float64."""
    p = WorldParams()
    p.pressure = P
    p.dt = dt
    d = model.device
    arr = lambda y: wp.array(np.asarray(y, dtype=np.float32), dtype=wp.vec3, device=d)  # noqa: E731
    out = wp.empty(len(x), dtype=wp.vec3, device=d)
    wp.launch(_pressure_forces, dim=len(x), inputs=[model.arrays, p, PairForces(), arr(x), arr(v), arr(a), out], device=d)
    return out.numpy().astype(np.float64)


def _device_energy(model, x):
    """-P V from the term's energy, per triangle in float64 on the device, summed on the host."""
    d = model.device
    out = wp.empty(model.num_triangles, dtype=wp.float64, device=d)
    xs = wp.array(np.asarray(x, dtype=np.float32), dtype=wp.vec3, device=d)
    state = StateArrays()
    state.x = xs
    inputs = [model.arrays, P, state]
    wp.launch(KERNELS[pressure], dim=model.num_triangles, inputs=inputs, outputs=[out], device=d)
    return float(np.sum(out.numpy()))


def _grid_sphere():
    """A jittered sphere on a grid of 2^-10 mm: x +- 2^-8 is exact in float32, and -P V is linear
    in each coordinate, so central differences of the float64 energy are exact up to rounding."""
    x, faces = ref.jittered_sphere(1, 10.0, 0.05, seed=4)
    return np.round(x * 1024.0) / 1024.0, faces


def test_pressure_force_is_minus_the_gradient_of_its_energy(device):
    x, faces = _grid_sphere()
    model = _model(x, faces, device)
    zero = np.zeros_like(x)
    force = _device_forces(model, x, zero, zero, 0.0)
    h = 2.0**-8
    grad = np.zeros_like(x)
    for i in range(len(x)):
        for k in range(3):
            plus, minus = x.copy(), x.copy()
            plus[i, k] += h
            minus[i, k] -= h
            grad[i, k] = (_device_energy(model, plus) - _device_energy(model, minus)) / (2.0 * h)
    scale = np.max(np.linalg.norm(force, axis=1))
    assert scale > 0.1 * P  # about P A_i / 3 n_i: outward, not vanishing
    assert np.max(np.abs(force + grad)) <= 2e-6 * scale
    assert np.all(np.einsum("ij,ij->i", force, x) > 0.0)  # P > 0 pushes every vertex of the sphere out
    assert _device_energy(model, x) == pytest.approx(ref.pressure_energy(x, faces, P), rel=1e-12)


def test_pressure_force_at_the_predicted_positions_matches_the_reference(device):
    x, faces = ref.jittered_sphere(2, 10.0, 0.04, seed=8)
    rng = np.random.default_rng(9)
    v, a = rng.normal(0.0, 0.5, x.shape), rng.normal(0.0, 0.5, x.shape)
    dt = 0.05
    x, v, a = (np.asarray(y, dtype=np.float32).astype(np.float64) for y in (x, v, a))
    force = _device_forces(_model(x, faces, device), x, v, a, dt)
    expected = ref.pressure_forces(x + dt * v + 0.5 * dt * dt * a, faces, P)
    assert np.max(np.abs(force - expected)) <= 1e-5 * np.max(np.linalg.norm(expected, axis=1))
    # Reference check: its force is minus the finite-difference gradient of its energy.
    y = x + dt * v + 0.5 * dt * dt * a
    h = 1e-5
    i = 17
    grad = [(ref.pressure_energy(y + h * e, faces, P) - ref.pressure_energy(y - h * e, faces, P)) / (2 * h)
            for e in (np.eye(3)[k] * (np.arange(len(y)) == i)[:, None] for k in range(3))]
    assert np.allclose(expected[i], -np.array(grad), rtol=1e-7, atol=1e-9)


def test_pressure_tangent_is_minus_the_derivative_of_its_force(device):
    x_pred, faces = ref.jittered_sphere(2, 10.0, 0.04, seed=5)
    rng = np.random.default_rng(6)
    a, u = rng.normal(0.0, 1.0, x_pred.shape), rng.normal(0.0, 1.0, x_pred.shape)
    h = 0.01
    x_pred, a, u = (np.asarray(y, dtype=np.float32).astype(np.float64) for y in (x_pred, a, u))
    model = _model(x_pred, faces, device)
    p = WorldParams()
    p.pressure = P
    d = model.device
    arr = lambda y: wp.array(np.asarray(y, dtype=np.float32), dtype=wp.vec3, device=d)  # noqa: E731
    force, ku = (wp.empty(len(x_pred), dtype=wp.vec3, device=d) for _ in range(2))
    wp.launch(_pressure_tangent, dim=len(x_pred), inputs=[model.arrays, p, PairForces(), arr(x_pred), arr(a), h, arr(u)],
              outputs=[force, ku], device=d)
    x = x_pred + h * a
    assert np.max(np.abs(force.numpy() - ref.pressure_forces(x, faces, P))) <= 1e-5 * P * 10.0**2
    # The reference force is quadratic in x: central differences are exact up to rounding.
    eps = 1e-3
    expected = -(ref.pressure_forces(x + eps * u, faces, P) - ref.pressure_forces(x - eps * u, faces, P)) / (2.0 * eps)
    scale = np.max(np.linalg.norm(expected, axis=1))
    assert scale > 0.1 * P
    assert np.max(np.abs(ku.numpy() - expected)) <= 1e-5 * scale


def test_a_run_with_pressure_follows_the_reference(device):
    x, faces = ref.jittered_sphere(2, 10.0, 0.04, seed=7)
    model = {"pressure": 0.05, "growth_rate": 0.0, "damping": 0.5, "elastic_relaxation_time": 5.0}
    scene = cw.Scene(mesh=cw.TriangleMesh(x, faces), model=model, solver={"dt": 0.05})
    sim = cw.Simulation(scene, device=device)
    assert "pressure" in sim.solver.terms.names()
    reference = ref.ReferenceSimulation(sim.positions(), sim.faces, dt=0.05, **model)
    volume = -ref.pressure_energy(reference.x, faces, 1.0)
    for _ in range(4):
        sim.step(50)
        reference.step(50)
        diag = float(np.linalg.norm(reference.x.max(axis=0) - reference.x.min(axis=0)))
        assert np.max(np.linalg.norm(sim.positions() - reference.x, axis=1)) <= 1e-4 * diag
    assert -ref.pressure_energy(reference.x, faces, 1.0) > 1.02 * volume  # the pressure inflated it
    energy = sim.measures()
    assert np.isfinite(list(energy.values())).all()


def test_the_implicit_step_with_pressure_converges_to_the_explicit_run(device):
    x, faces = ref.jittered_sphere(2, 10.0, 0.04, seed=7)
    model = {"pressure": 0.05, "growth_rate": 0.0, "damping": 0.5, "elastic_relaxation_time": 5.0}
    runs = {}
    for integrator in ("newmark-explicit", "newmark-implicit"):
        scene = cw.Scene(mesh=cw.TriangleMesh(x, faces), model=model, solver={"dt": 0.05, "integrator": integrator})
        sim = cw.Simulation(scene, device=device)
        sim.step(100)
        runs[integrator] = sim
    implicit = runs["newmark-implicit"]
    assert "pressure" in implicit.solver.terms.names()
    stats = implicit.solver.stats()
    assert stats["newton_failed_steps"] == 0 and stats["newton_iterations"] <= 3
    x_explicit, x_implicit = runs["newmark-explicit"].positions(), implicit.positions()
    moved = np.max(np.linalg.norm(x_explicit - x, axis=1))
    assert moved > 0.2  # the pressure inflated it by far more than the two schemes differ
    assert np.max(np.linalg.norm(x_implicit - x_explicit, axis=1)) <= 1e-3 * moved


@pytest.mark.parametrize("integrator", ["newmark-explicit", "newmark-implicit"])
def test_worlds_with_and_without_pressure_match_them_alone(device, integrator):
    solver = {"steps_per_frame": 4, "integrator": integrator}
    scenes = [
        cw.Scene(mesh={"phantom": {"subdivisions": 1, "seed": s}}, model={"pressure": p}, solver=solver)
        for s, p in ((1, 0.2), (2, 0.0))
    ]
    batch = Batch(scenes, device=device)
    alone = [cw.Simulation(s, device=device) for s in scenes]
    assert batch.solver.terms.pressure and batch.solver.terms.mixed != 0
    batch.step(4)
    for w, sim in enumerate(alone):
        sim.step(4)
        assert batch.positions(w).tobytes() == sim.positions().tobytes(), w


def test_the_gradient_refuses_the_term():
    scene = cw.Scene(mesh={"phantom": {"subdivisions": 1}}, model={"pressure": 0.1})
    with pytest.raises(CortexwarpError, match="the term pressure is not differentiated"):
        RunGradient(scene, steps=2)
