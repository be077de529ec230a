"""The Warp step against the float64 NumPy reference of the model (tests/reference.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import cortexwarp as cw
import reference as ref
from cortexwarp.topology import build_topology

DT = 0.05
STEPS = 500

# Growth, plasticity, bending and damping all on and strong enough to move the
# surface well within STEPS: t = 25, m t = 1.25, tau = 5.
MODEL = {
    "elastic_stiffness": 1.0,
    "elastic_relaxation_time": 5.0,
    "bending_stiffness": 5.0,
    "bending_relaxation_time": 5.0,
    "growth_rate": 0.05,
    "density": 1.0,
    "damping": 0.5,
}

ALL_TERMS = {"predict", "elastic", "bending", "growth", "elastic_plasticity", "bending_plasticity", "damping"}


def _sphere():
    """A perturbed sphere, 162 vertices, radius about 10 mm, radial jitter 4 %."""
    return ref.jittered_sphere(2, 10.0, 0.04, seed=7)


def _capacity(x, faces, seed=11):
    """(T,) carrying capacities 3 to 6 times each triangle's initial area: uneven growth, so the surface buckles."""
    rng = np.random.default_rng(seed)
    return ref.triangle_areas(x, faces) * rng.uniform(3.0, 6.0, size=len(faces))


def _scene(x, faces, **model):
    return cw.Scene(
        mesh=cw.TriangleMesh(x, faces),
        model=model,
        solver={"integrator": "newmark-explicit", "beta": 0.0, "gamma": 0.5, "dt": DT},
    )


def _pair(model, device):
    """A Warp simulation and a reference started from the same (float32-rounded) surface."""
    x, faces = _sphere()
    model = dict(model)
    model.setdefault("carrying_capacity", _capacity(x, faces))
    sim = cw.Simulation(_scene(x, faces, **model), device=device)
    reference = ref.ReferenceSimulation(sim.positions(), sim.faces, dt=DT, beta=0.0, gamma=0.5, **model)
    return sim, reference


def _diagonal(x):
    return float(np.linalg.norm(x.max(axis=0) - x.min(axis=0)))


def _max_norm(a):
    return float(np.max(np.linalg.norm(a, axis=1)))


def _assert_matches(sim, reference, *, position_tol=1e-4, relative_tol=1e-4, velocity_tol=1e-3):
    """Positions within ``position_tol`` of the bounding-box diagonal; rest state relative; velocities relative to their max."""
    topo = reference.topo
    perm = ref.edge_permutation(topo, build_topology(sim.faces, len(reference.x)).edges)
    diag = _diagonal(reference.x)

    dx = _max_norm(sim.positions() - reference.x)
    assert dx <= position_tol * diag, f"positions differ by {dx:.3e} = {dx / diag:.3e} of the diagonal"

    area = sim.rest_areas()
    err = np.max(np.abs(area - reference.rest_areas) / reference.rest_areas)
    assert err <= relative_tol, f"rest areas differ by {err:.3e} (relative)"

    lengths = sim.rest_lengths()[perm]
    err = np.max(np.abs(lengths - reference.rest_lengths) / reference.rest_lengths)
    assert err <= relative_tol, f"rest lengths differ by {err:.3e} (relative)"

    if reference.Kb != 0.0:  # with K_b = 0 the bending rest lengths act on nothing (see test_growth)
        bending = sim.bending_rest_lengths()[perm][topo.flap_edges]
        err = np.max(np.abs(bending - reference.bending_rest_lengths) / reference.bending_rest_lengths)
        assert err <= relative_tol, f"bending rest lengths differ by {err:.3e} (relative)"

    # Relative to the largest velocity, with a floor of 1e-6 diagonals per time unit for a surface at rest.
    vmax = _max_norm(reference.v)
    dv = _max_norm(sim.velocities() - reference.v)
    assert dv <= velocity_tol * vmax + 1e-6 * diag, f"velocities differ by {dv:.3e} (largest {vmax:.3e})"

    assert sim.step_count == reference.step_count
    assert sim.time == pytest.approx(reference.time, rel=1e-12)


def test_trajectory_matches_reference(device):
    sim, reference = _pair(MODEL, device)
    x0 = reference.x.copy()
    diag = _diagonal(x0)
    for _ in range(5):  # compare along the way, not only at the end
        sim.step(STEPS // 5)
        reference.step(STEPS // 5)
        _assert_matches(sim, reference)
    # The scenario must move far more than the tolerance, or the comparison proves nothing.
    moved = _max_norm(reference.x - x0)
    assert moved >= 1e-2 * diag, f"the surface moved only {moved:.3e} mm"
    # Growth and plasticity changed the rest state far beyond the tolerances too.
    assert np.max(reference.rest_areas / ref.triangle_areas(x0, reference.faces)) > 2.0
    assert ALL_TERMS <= set(sim.terms)


def test_repeatable_bit_for_bit(device):
    x, faces = _sphere()
    model = dict(MODEL, carrying_capacity=_capacity(x, faces))
    runs = []
    for _ in range(2):
        sim = cw.Simulation(_scene(x, faces, **model), device=device)
        sim.step(120)
        runs.append((sim.positions(), sim.velocities(), sim.rest_lengths()))
    for first, second in zip(*runs):
        assert np.array_equal(first, second)
    assert not np.array_equal(runs[0][0], cw.Simulation(_scene(x, faces, **model), device=device).positions())


def test_one_call_equals_single_steps(device):
    x, faces = _sphere()
    model = dict(MODEL, carrying_capacity=_capacity(x, faces))
    n = 37
    together = cw.Simulation(_scene(x, faces, **model), device=device)
    together.step(n)
    single = cw.Simulation(_scene(x, faces, **model), device=device)
    for _ in range(n):
        single.step(1)
    assert together.step_count == single.step_count == n
    assert np.array_equal(together.positions(), single.positions())
    assert np.array_equal(together.velocities(), single.velocities())
    assert np.array_equal(together.rest_areas(), single.rest_areas())
    assert np.array_equal(together.rest_lengths(), single.rest_lengths())


# Switching a term off by its constant, and the names that must then be gone.
# bending_stiffness = 0 also makes bending plasticity moot, so that one may go with it.
SWITCHES = [
    ("bending_stiffness", 0.0, {"bending"}, {"bending_plasticity"}),
    ("elastic_relaxation_time", math.inf, {"elastic_plasticity"}, set()),
    ("bending_relaxation_time", math.inf, {"bending_plasticity"}, set()),
    ("growth_rate", 0.0, {"growth"}, set()),
    ("damping", 0.0, {"damping"}, set()),
]


@pytest.mark.parametrize("key, value, gone, may_go", SWITCHES, ids=[s[0] for s in SWITCHES])
def test_vanishing_term_is_not_run(device, key, value, gone, may_go):
    x, faces = _sphere()
    model = dict(MODEL, carrying_capacity=_capacity(x, faces))
    full = set(cw.Simulation(_scene(x, faces, **model), device=device).terms)
    assert ALL_TERMS <= full
    off = set(cw.Simulation(_scene(x, faces, **dict(model, **{key: value})), device=device).terms)
    assert not (gone & off), f"{key} = {value}: {sorted(gone & off)} still in the step"
    assert full - gone - may_go <= off, f"{key} = {value} also removed {sorted(full - gone - may_go - off)}"


def test_trajectory_with_terms_off_matches_reference(device):
    # Growth is the only source of motion left: no bending, no plasticity, no damping.
    model = dict(
        MODEL,
        bending_stiffness=0.0,
        elastic_relaxation_time=math.inf,
        bending_relaxation_time=math.inf,
        damping=0.0,
    )
    sim, reference = _pair(model, device)
    assert {"bending", "elastic_plasticity", "bending_plasticity", "damping"}.isdisjoint(sim.terms)
    x0 = reference.x.copy()
    sim.step(200)
    reference.step(200)
    _assert_matches(sim, reference)
    assert _max_norm(reference.x - x0) >= 1e-2 * _diagonal(x0)


def test_without_growth_a_stress_free_surface_stays(device):
    sim, reference = _pair(dict(MODEL, growth_rate=0.0), device)
    assert "growth" not in sim.terms
    x0 = reference.x.copy()
    sim.step(100)
    reference.step(100)
    _assert_matches(sim, reference)
    assert _max_norm(sim.positions() - x0) <= 1e-5 * _diagonal(x0)
