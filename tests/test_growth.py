"""Growth of the rest state against the exact logistic solution, and masses from the rest areas."""

from __future__ import annotations

import math

import numpy as np
import pytest

import cortexwarp as cw
import reference as ref
from cortexwarp.topology import build_topology

DT = 0.05


def _logistic(a0, m, k, t):
    """A(t) = k / (1 + (k / A0 - 1) exp(-m t)), the solution of dA/dt = m A (1 - A / k)."""
    return k / (1.0 + (k / a0 - 1.0) * np.exp(-m * t))


# Plasticity off: the rest state then follows growth alone, whatever the positions do.
NO_PLASTICITY = {"elastic_relaxation_time": math.inf, "bending_relaxation_time": math.inf}


def _simulation(x, faces, device, **model):
    params = dict(NO_PLASTICITY, **model)
    return cw.Simulation(cw.Scene(mesh=cw.TriangleMesh(x, faces), model=params, solver={"dt": DT}), device=device)


def _perm(sim, topo):
    return ref.edge_permutation(topo, build_topology(sim.faces, topo.num_vertices).edges)


def test_rest_areas_follow_exact_logistic_per_triangle(device):
    x, faces = ref.jittered_sphere(1, 10.0, 0.05, seed=21)
    rng = np.random.default_rng(22)
    a0 = ref.triangle_areas(x, faces)
    m = rng.uniform(0.02, 0.4, size=len(faces))
    # Capacities above and below the initial areas: growth and shrinkage.
    k = a0 * rng.uniform(0.3, 8.0, size=len(faces))
    # Springs off: only the rest areas change.
    sim = _simulation(
        x, faces, device, elastic_stiffness=0.0, bending_stiffness=0.0, damping=0.0, growth_rate=m, carrying_capacity=k
    )
    a_start = sim.rest_areas()
    assert np.allclose(a_start, a0, rtol=1e-6)
    steps = 300
    sim.step(steps)
    t = steps * DT
    assert sim.time == pytest.approx(t, rel=1e-12)
    expected = _logistic(a0, m, k, t)
    assert np.max(np.abs(sim.rest_areas() - expected) / expected) <= 2e-5
    # The run is far from its start and each triangle followed its own m and k.
    assert np.max(np.abs(expected / a0 - 1.0)) > 3.0
    assert np.min(expected / a0) < 0.8
    # No spring acts: the surface stays where it was.
    assert np.max(np.abs(sim.positions() - x)) <= 1e-5 * np.max(np.abs(x))


def test_uniform_growth_scales_rest_lengths_by_sqrt_g(device):
    x, faces = ref.hex_patch(3, 2.0)
    a0 = ref.triangle_areas(x, faces)[0]
    m, k = 0.15, 5.0 * a0
    sim = _simulation(x, faces, device, growth_rate=m, carrying_capacity=k)
    topo = ref.reference_topology(faces, len(x))
    perm = _perm(sim, topo)
    e = topo.edges
    l0 = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    f = topo.flaps
    b0 = np.linalg.norm(x[f[:, 0]] - x[f[:, 1]], axis=1)
    steps = 200
    sim.step(steps)
    scale = math.sqrt(_logistic(a0, m, k, steps * DT) / a0)
    assert scale > 1.5
    assert np.allclose(sim.rest_areas(), a0 * scale**2, rtol=2e-5, atol=0.0)
    # Boundary edges (one triangle) and interior edges (two) alike.
    assert np.allclose(sim.rest_lengths()[perm], l0 * scale, rtol=2e-5, atol=0.0)
    bending = sim.bending_rest_lengths()[perm]
    assert np.allclose(bending[topo.flap_edges], b0 * scale, rtol=2e-5, atol=0.0)


def test_uneven_growth_rest_lengths_match_reference(device):
    x, faces = ref.hex_patch(3, 2.0)
    rng = np.random.default_rng(31)
    m = rng.uniform(0.05, 0.3, size=len(faces))
    k = ref.triangle_areas(x, faces) * rng.uniform(2.0, 6.0, size=len(faces))
    sim = _simulation(x, faces, device, growth_rate=m, carrying_capacity=k)
    reference = ref.ReferenceSimulation(x, faces, growth_rate=m, carrying_capacity=k, dt=DT, **NO_PLASTICITY)
    sim.step(150)
    reference.step(150)
    perm = _perm(sim, reference.topo)
    rest = sim.rest_lengths()[perm]
    assert np.max(np.abs(rest / reference.rest_lengths - 1.0)) <= 2e-5
    bending = sim.bending_rest_lengths()[perm][reference.topo.flap_edges]
    assert np.max(np.abs(bending / reference.bending_rest_lengths - 1.0)) <= 2e-5
    # Uneven: the edges did not all grow by one factor.
    e = reference.topo.edges
    growth = reference.rest_lengths / np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    assert np.ptp(growth) > 0.2


def test_rest_lengths_grow_by_sqrt_of_area_growth(device):
    # Without plasticity the rest lengths follow growth alone, whatever the motion:
    # L_e = L_0 sqrt(A(t) / A_0) for uniform growth of equal triangles.
    x, faces = ref.hex_patch(2, 2.0)
    a0 = ref.triangle_areas(x, faces)[0]
    m, k = 0.2, 4.0 * a0
    sim = _simulation(
        x, faces, device, elastic_stiffness=1.0, bending_stiffness=5.0, damping=0.0, growth_rate=m, carrying_capacity=k
    )
    topo = ref.reference_topology(faces, len(x))
    perm = _perm(sim, topo)
    e, f = topo.edges, topo.flaps
    steps = 100
    sim.step(steps)
    scale = math.sqrt(_logistic(a0, m, k, steps * DT) / a0)
    assert scale > 1.3
    l0 = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    b0 = np.linalg.norm(x[f[:, 0]] - x[f[:, 1]], axis=1)
    assert np.allclose(sim.rest_lengths()[perm], l0 * scale, rtol=2e-5, atol=0.0), "elastic rest lengths"
    assert np.allclose(sim.bending_rest_lengths()[perm][topo.flap_edges], b0 * scale, rtol=2e-5, atol=0.0), (
        "bending rest lengths"
    )


def test_masses_are_density_times_rest_vertex_area(device):
    x, faces = ref.jittered_sphere(1, 10.0, 0.05, seed=41)
    rho = 2.5
    rng = np.random.default_rng(42)
    model = {
        **NO_PLASTICITY,
        "elastic_stiffness": 1.0,
        "bending_stiffness": 5.0,
        "growth_rate": rng.uniform(0.1, 0.5, size=len(faces)),
        "carrying_capacity": 10.0 * ref.triangle_areas(x, faces),
        "density": rho,
        "damping": 0.0,
    }
    sim = cw.Simulation(cw.Scene(mesh=cw.TriangleMesh(x, faces), model=model, solver={"dt": DT}), device=device)
    topo = ref.reference_topology(sim.faces, len(x))
    perm = _perm(sim, topo)
    initial_mass = rho * ref.vertex_areas(ref.triangle_areas(sim.positions(), sim.faces), sim.faces, len(x))
    assert np.allclose(sim.masses(), initial_mass, rtol=1e-5)

    sim.step(30)  # grow the rest areas well past the current areas
    areas = sim.rest_areas()
    mass = rho * ref.vertex_areas(areas, sim.faces, len(x))
    assert np.max(mass / initial_mass) > 1.5
    assert np.allclose(sim.masses(), mass, rtol=1e-5)

    # The next step's acceleration uses exactly these masses: a = F(x_{n+1}) / m (no damping).
    rest = sim.rest_lengths()[perm]
    bending = sim.bending_rest_lengths()[perm][topo.flap_edges]
    x0, v0, acc0 = sim.positions(), sim.velocities(), sim.accelerations()
    sim.step(1)
    x1 = sim.positions()
    assert np.allclose(x1, x0 + DT * v0 + 0.5 * DT * DT * acc0, rtol=0.0, atol=1e-5 * np.max(np.abs(x0)))
    force = ref.spring_forces(x1, topo, rest, bending, 1.0, 5.0)
    expected = force / mass[:, None]
    scale = np.max(np.linalg.norm(expected, axis=1))
    assert scale > 0.0
    assert np.max(np.linalg.norm(sim.accelerations() - expected, axis=1)) <= 1e-4 * scale
