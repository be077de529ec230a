"""Spring forces against finite differences of the spring energy, and their conservation laws."""

from __future__ import annotations

import numpy as np
import pytest

import cortexwarp as cw
import reference as ref
from cortexwarp.topology import build_topology

KC, KB = 1.3, 4.0


def _gradient_fd(energy, x, h):
    """Central finite differences of ``energy`` at ``x`` (V, 3), step ``h``: (V, 3)."""
    grad = np.zeros_like(x)
    for i in range(x.shape[0]):
        for k in range(3):
            plus, minus = x.copy(), x.copy()
            plus[i, k] += h
            minus[i, k] -= h
            grad[i, k] = (energy(plus) - energy(minus)) / (2.0 * h)
    return grad


def _stressed_simulation(device):
    """A perturbed sphere after fast uneven growth: rest lengths several % off the current lengths."""
    x, faces = ref.jittered_sphere(1, 10.0, 0.05, seed=3)
    rng = np.random.default_rng(5)
    scene = cw.Scene(
        mesh=cw.TriangleMesh(x, faces),
        model={
            "elastic_stiffness": KC,
            "bending_stiffness": KB,
            "growth_rate": rng.uniform(0.2, 1.0, size=len(faces)),
            "carrying_capacity": 20.0 * ref.triangle_areas(x, faces),
            "damping": 0.5,
        },
        solver={"dt": 0.05},
    )
    sim = cw.Simulation(scene, device=device)
    sim.step(20)
    return sim


def _reference_state(sim):
    """Positions, topology, rest lengths (E,) and bending rest lengths (F,) of ``sim`` in reference order."""
    x = sim.positions()
    topo = ref.reference_topology(sim.faces, len(x))
    perm = ref.edge_permutation(topo, build_topology(sim.faces, len(x)).edges)
    rest = sim.rest_lengths()[perm]
    bending = sim.bending_rest_lengths()[perm][topo.flap_edges]
    return x, topo, rest, bending


def test_reference_forces_are_minus_energy_gradient():
    x, faces = ref.jittered_sphere(1, 10.0, 0.05, seed=1)
    topo = ref.reference_topology(faces, len(x))
    rng = np.random.default_rng(2)
    e = topo.edges
    rest = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) * rng.uniform(0.8, 1.25, size=len(e))
    f = topo.flaps
    bending = np.linalg.norm(x[f[:, 0]] - x[f[:, 1]], axis=1) * rng.uniform(0.8, 1.25, size=len(f))
    force = ref.spring_forces(x, topo, rest, bending, KC, KB)
    grad = _gradient_fd(lambda y: ref.spring_energy(y, topo, rest, bending, KC, KB), x, 1e-5)
    scale = np.max(np.linalg.norm(force, axis=1))
    assert scale > 0.1
    assert np.max(np.abs(force + grad)) <= 1e-7 * scale
    # The energy is minimal (zero) at rest: l = L gives no force and no energy.
    x_rest, faces_rest = ref.icosphere(1, 10.0)
    t = ref.reference_topology(faces_rest, len(x_rest))
    L0 = np.linalg.norm(x_rest[t.edges[:, 0]] - x_rest[t.edges[:, 1]], axis=1)
    B0 = np.linalg.norm(x_rest[t.flaps[:, 0]] - x_rest[t.flaps[:, 1]], axis=1)
    assert ref.spring_energy(x_rest, t, L0, B0, KC, KB) == pytest.approx(0.0, abs=1e-12)
    assert np.max(np.abs(ref.spring_forces(x_rest, t, L0, B0, KC, KB))) <= 1e-12


def test_spring_forces_match_energy_gradient(device):
    sim = _stressed_simulation(device)
    x, topo, rest, bending = _reference_state(sim)
    lengths = np.linalg.norm(x[topo.edges[:, 0]] - x[topo.edges[:, 1]], axis=1)
    assert np.max(np.abs(lengths - rest) / rest) > 0.03, "the state is not stressed enough to test forces"

    diag = float(np.linalg.norm(x.max(axis=0) - x.min(axis=0)))
    grad = _gradient_fd(lambda y: ref.spring_energy(y, topo, rest, bending, KC, KB), x, 1e-5 * diag)
    force = sim.spring_forces()
    assert force.shape == x.shape and force.dtype == np.float64
    scale = np.max(np.linalg.norm(grad, axis=1))
    err = np.max(np.linalg.norm(force + grad, axis=1))
    assert err <= 1e-5 * scale, f"forces differ from -grad E by {err:.3e} = {err / scale:.3e} of the largest"
    # Also term by term against the reference force law.
    direct = ref.spring_forces(x, topo, rest, bending, KC, KB)
    assert np.max(np.linalg.norm(force - direct, axis=1)) <= 1e-5 * scale


def test_spring_forces_conserve_momentum(device):
    sim = _stressed_simulation(device)
    x = sim.positions()
    force = sim.spring_forces()
    magnitude = np.sum(np.linalg.norm(force, axis=1))
    assert magnitude > 0.0
    # Pairwise, equal and opposite, along the line of centres: no net force, no net torque.
    assert np.linalg.norm(force.sum(axis=0)) <= 1e-6 * magnitude
    centre = x.mean(axis=0)
    torque = np.cross(x - centre, force).sum(axis=0)
    assert np.linalg.norm(torque) <= 1e-6 * magnitude * np.max(np.linalg.norm(x - centre, axis=1))
