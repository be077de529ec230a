"""Implicit Newmark (``integrator = "newmark-implicit"``) against a float64 reference solved exactly.

The reference (:class:`reference.ImplicitReferenceSimulation`) solves each step's
M a = F(x~ + beta dt^2 a, v~ + gamma dt a) by Newton's method with the exact Jacobian
and a sparse direct solve, to float64 round-off; the simulator solves it in float32 by
Newton with a projected tangent and preconditioned CG, to its default tolerances.

The scene: a jittered icosphere (42 vertices, edges 1.6 to 1.9 mm), stiff springs
(elastic_stiffness 100), growth with per-triangle rates and carrying capacities (some
triangles grow, some shrink), both plasticities on (relaxation times 20 and 40),
damping 0.5, a random initial velocity that excites every mode, and dt = 0.6: the
explicit integrator blows up at this dt (tested below), its stable dt being about 0.15.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import cortexwarp as cw
import reference as ref

DT = 0.6
STEPS = 300
CHECK_EVERY = 50

# Measured on the CPU, max over the 300 steps (beta 1/4, gamma 1/2; beta 0.3, gamma 0.6):
# positions 9.4e-7, 9.5e-7 of the bounding-box diagonal; velocities 2.4e-4, 4.9e-4 of the
# initial velocity scale (float32 forces of the stiff springs); rest lengths 5.1e-6, 5.3e-6
# relative; rest areas 2.0e-6 relative. The bounds leave a factor of about 10.
POSITION_TOLERANCE = 1e-5
VELOCITY_TOLERANCE = 5e-3
REST_LENGTH_TOLERANCE = 5e-5
REST_AREA_TOLERANCE = 2e-5


@functools.cache
def _sphere():
    """Vertices, faces, model parameters and the initial velocity of the test scene."""
    x, faces = ref.jittered_sphere(1, 3.0, 0.05, seed=1)
    rng = np.random.default_rng(2)
    model = {
        "elastic_stiffness": 100.0,
        "elastic_relaxation_time": 20.0,
        "bending_stiffness": 25.0,
        "bending_relaxation_time": 40.0,
        "growth_rate": rng.uniform(0.0, 0.1, len(faces)),
        "carrying_capacity": rng.uniform(0.5, 4.0, len(faces)),  # initial triangle areas are about 1.4
        "density": 1.0,
        "damping": 0.5,
    }
    velocity = (0.02 * rng.standard_normal(x.shape)).astype(np.float32)
    return x, faces, model, velocity


def _simulation(device, *, graph=True, **solver):
    x, faces, model, v0 = _sphere()
    settings = {"integrator": "newmark-implicit", "dt": DT, "steps_per_frame": CHECK_EVERY}
    settings.update(solver)
    scene = cw.Scene(mesh=cw.TriangleMesh(x, faces), model=model, solver=settings)
    sim = cw.Simulation(scene, device=device, graph=graph)
    sim.device_state.v.assign(v0)
    return sim


@functools.cache
def _reference(beta: float, gamma: float, steps: int):
    """The reference's topology and its snapshots (positions, velocities, rest lengths, rest areas)
    every CHECK_EVERY steps."""
    x, faces, model, v0 = _sphere()
    sim = ref.ImplicitReferenceSimulation(x, faces, dt=DT, beta=beta, gamma=gamma, **model)
    sim.v = v0.astype(np.float64)
    snapshots = []
    for _ in range(steps // CHECK_EVERY):
        sim.step(CHECK_EVERY)
        snapshots.append((sim.x.copy(), sim.v.copy(), sim.rest_lengths.copy(), sim.rest_areas.copy()))
    return sim.topo, snapshots


def _errors(sim: cw.Simulation, topo, snapshot) -> dict:
    x, v, rest_lengths, rest_areas = snapshot
    _, _, _, v0 = _sphere()
    diagonal = np.linalg.norm(x.max(axis=0) - x.min(axis=0))
    order = ref.edge_permutation(topo, sim.mesh.topology.edges)
    return {
        "positions": np.abs(sim.positions() - x).max() / diagonal,
        "velocities": np.abs(sim.velocities() - v).max() / np.abs(v0).max(),
        "rest_lengths": np.abs(sim.rest_lengths()[order] / rest_lengths - 1.0).max(),
        "rest_areas": np.abs(sim.rest_areas() / rest_areas - 1.0).max(),
    }


def _assert_matches_reference(device, *, beta, gamma, steps, **solver):
    sim = _simulation(device, beta=beta, gamma=gamma, **solver)
    topo, snapshots = _reference(beta, gamma, steps)
    worst = dict.fromkeys(("positions", "velocities", "rest_lengths", "rest_areas"), 0.0)
    for snapshot in snapshots:
        sim.step(CHECK_EVERY, check=True)
        assert sim.measures()["newton_failed_steps"] == 0
        for name, value in _errors(sim, topo, snapshot).items():
            worst[name] = max(worst[name], value)
    assert worst["positions"] <= POSITION_TOLERANCE, worst
    assert worst["velocities"] <= VELOCITY_TOLERANCE, worst
    assert worst["rest_lengths"] <= REST_LENGTH_TOLERANCE, worst
    assert worst["rest_areas"] <= REST_AREA_TOLERANCE, worst


def test_dt_is_beyond_the_explicit_limit(device):
    """The scene's dt is not one the explicit integrator can take: it blows up within the run."""
    x, faces, model, v0 = _sphere()
    scene = cw.Scene(mesh=cw.TriangleMesh(x, faces), model=model, solver={"dt": DT, "steps_per_frame": CHECK_EVERY})
    sim = cw.Simulation(scene, device=device)
    sim.device_state.v.assign(v0)
    with pytest.raises(cw.NumericalError):
        sim.step(STEPS, check=True)


def test_matches_exact_float64_reference(device):
    """Average acceleration (beta 1/4, gamma 1/2, the defaults) with default tolerances, 300 steps."""
    _assert_matches_reference(device, beta=0.25, gamma=0.5, steps=STEPS)


def test_other_beta_gamma_match_reference(device):
    """beta 0.3, gamma 0.6 (numerically damped Newmark) against the reference with the same constants."""
    _assert_matches_reference(device, beta=0.3, gamma=0.6, steps=STEPS)


def test_reference_solves_the_implicit_equation():
    """The reference's a_{n+1} satisfies M a = F(x_{n+1}) - c M v_{n+1} at x_{n+1}, v_{n+1} to round-off."""
    x, faces, model, v0 = _sphere()
    sim = ref.ImplicitReferenceSimulation(x, faces, dt=DT, beta=0.3, gamma=0.6, **model)
    sim.v = v0.astype(np.float64)
    for _ in range(5):
        masses, rest, bending = sim.masses.copy(), sim.rest_lengths.copy(), sim.bending_rest_lengths.copy()
        sim.step()
        force = ref.spring_forces(sim.x, sim.topo, rest, bending, sim.Kc, sim.Kb)
        residual = masses[:, None] * sim.a - force + sim.c * masses[:, None] * sim.v
        assert np.linalg.norm(residual) <= 1e-10 * (np.linalg.norm(force) + np.linalg.norm(masses[:, None] * sim.a))


def test_reference_stiffness_matrix():
    """The reference's exact Jacobian is -dF/dx (central differences); the projected one is PSD."""
    x, faces, _, _ = _sphere()
    topo = ref.reference_topology(faces, len(x))
    rng = np.random.default_rng(3)
    x = x + 0.1 * rng.standard_normal(x.shape)  # springs stretched and compressed
    edges, flaps = topo.edges, topo.flaps
    rest = np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1) * rng.uniform(0.8, 1.2, len(edges))
    bending = np.linalg.norm(x[flaps[:, 0]] - x[flaps[:, 1]], axis=1) * rng.uniform(0.8, 1.2, len(flaps))
    springs = (topo, rest, bending, 2.0, 3.0)
    exact = ref.spring_stiffness_matrix(x, *springs).toarray()
    h = 1e-6
    numeric = np.empty_like(exact)
    for k in range(x.size):
        step = np.zeros(x.size)
        step[k] = h
        plus = ref.spring_forces(x + step.reshape(x.shape), *springs)
        minus = ref.spring_forces(x - step.reshape(x.shape), *springs)
        numeric[:, k] = -(plus - minus).reshape(-1) / (2.0 * h)
    assert np.abs(exact - numeric).max() <= 1e-7 * np.abs(exact).max()
    assert np.linalg.eigvalsh(exact).min() < -1e-3  # compressed springs: indefinite
    projected = ref.spring_stiffness_matrix(x, *springs, projected=True).toarray()
    assert np.linalg.eigvalsh(projected).min() >= -1e-12 * np.abs(projected).max()


def test_repeatable_and_graph_matches_plain_launches(device):
    """Two runs are bit for bit the same, with frames replayed as graphs or launched one by one.

    steps_per_frame 7 and 50 steps: seven graph replays (odd length, so the state parity
    flips) then one plain step.
    """
    runs = []
    for graph in (True, True, False):
        sim = _simulation(device, graph=graph, steps_per_frame=7)
        sim.step(50, check=True)
        s = sim.device_state
        runs.append([a.numpy().copy() for a in (s.x, s.v, s.a, s.rest_length, s.bending_rest_length, s.rest_area)])
        runs[-1].append(sim.measures()["cg_iterations"])
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            assert np.array_equal(a, b)


def test_explicit_and_implicit_agree_as_dt_goes_to_zero(device):
    """Both Newmark variants are second order: their difference at a fixed time falls as dt^2.

    Springs of elastic_stiffness 100 (explicit stable for dt below about 0.17), an initial
    stretching velocity, t = 4. Measured RMS differences over the bounding-box diagonal:
    8.2e-5, 2.1e-5, 5.1e-6 at dt 0.05, 0.025, 0.0125 (ratios 3.96, 4.03).
    """
    x, faces, model, _ = _sphere()
    velocity = (0.1 / 3.0 * np.stack([x[:, 0], -x[:, 1], np.zeros(len(x))], axis=1)).astype(np.float32)
    diagonal = np.linalg.norm(x.max(axis=0) - x.min(axis=0))
    differences = []
    for dt in (0.05, 0.025, 0.0125):
        end = {}
        for integrator in ("newmark-explicit", "newmark-implicit"):
            scene = cw.Scene(
                mesh=cw.TriangleMesh(x, faces),
                model=model,
                solver={"integrator": integrator, "dt": dt, "steps_per_frame": 20},
            )
            sim = cw.Simulation(scene, device=device)
            sim.device_state.v.assign(velocity)
            sim.step(round(4.0 / dt), check=True)
            end[integrator] = sim.positions()
        difference = end["newmark-explicit"] - end["newmark-implicit"]
        differences.append(np.sqrt(np.mean(np.sum(difference**2, axis=1))) / diagonal)
    ratios = np.array(differences[:-1]) / np.array(differences[1:])
    assert differences[0] > 1e-5, differences  # well above the float32 level: the test can see the trend
    assert np.all((ratios > 3.0) & (ratios < 5.3)), (differences, ratios)


def test_newton_statistics_report_converged_solves(device):
    sim = _simulation(device)
    sim.step(CHECK_EVERY, check=True)
    stats = sim.measures()
    assert stats["newton_failed_steps"] == 0
    assert 1 <= stats["newton_iterations"] <= 8
    assert stats["cg_iterations"] >= CHECK_EVERY
    assert np.isfinite(stats["newton_residual"])


def test_newton_statistics_report_a_solve_that_did_not_converge(device):
    """One Newton iteration cannot reach a relative residual of 1e-9 in float32 on a stiff, moving mesh."""
    sim = _simulation(device, newton_max_iterations=1, newton_tolerance=1e-9)
    sim.step(CHECK_EVERY, check=True)
    stats = sim.measures()
    assert stats["newton_failed_steps"] > 0
    assert stats["newton_iterations"] == 1
    assert stats["newton_residual"] > 1e-9
