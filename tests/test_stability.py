"""Energy, the explicit stable-dt estimate and the stability messages (cortexwarp.stability)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

import cortexwarp as cw
import reference as ref
from cortexwarp import stability
from cortexwarp.model import Model
from cortexwarp.stability import (
    CHECKS,
    energy,
    energy_floor,
    estimate_stable_dt,
    instability_message,
    stable_dt_warning,
)
from cortexwarp.topology import build_topology

KC, KB = 1.7, 4.0


def _model(x, faces, device, *, elastic_stiffness=KC, bending_stiffness=KB, density=1.0):
    x = np.asarray(x, dtype=np.float64)
    return Model(
        x,
        build_topology(np.asarray(faces), len(x)),
        elastic_stiffness=elastic_stiffness,
        elastic_relaxation_time=math.inf,
        bending_stiffness=bending_stiffness,
        bending_relaxation_time=math.inf,
        growth_rate=0.0,
        carrying_capacity=1.0,
        density=density,
        damping=0.0,
        device=device,
    )


def _assign(array: wp.array, values: np.ndarray) -> None:
    """Overwrite a device array in place with host ``values``."""
    wp.copy(array, wp.array(values, dtype=array.dtype, device=array.device))


def _spring(l, L, K):
    """K (l - L - L ln(l / L)), float64."""
    return K * (l - L - L * np.log(l / L))


def _stiffness_matrix(x, topo, rest, bending, kc, kb):
    """(3V, 3V) spring stiffness -dF/dx by central differences of the reference forces, symmetrised."""
    n = x.size
    h = 1e-6 * np.max(np.abs(x))
    jac = np.zeros((n, n))
    for k in range(n):
        plus, minus = x.reshape(-1).copy(), x.reshape(-1).copy()
        plus[k] += h
        minus[k] -= h
        fp = ref.spring_forces(plus.reshape(-1, 3), topo, rest, bending, kc, kb)
        fm = ref.spring_forces(minus.reshape(-1, 3), topo, rest, bending, kc, kb)
        jac[:, k] = -(fp - fm).reshape(-1) / (2.0 * h)
    return 0.5 * (jac + jac.T)


def _exact_stable_dt(x, faces, rest, bending, kc, kb, masses):
    """2 / omega_max of the linearised undamped system K u = omega^2 M u (float64, dense)."""
    topo = ref.reference_topology(faces, len(x))
    stiffness = _stiffness_matrix(x, topo, rest, bending, kc, kb)
    m = np.repeat(masses, 3)
    omega2 = np.linalg.eigvalsh(stiffness / np.sqrt(np.outer(m, m)))
    return 2.0 / math.sqrt(omega2.max())


# --------------------------------------------------------------------------- energy


def test_energy_of_uniformly_scaled_triangle_and_square(device):
    # One triangle: three elastic springs, no flap. Scaling all positions by s makes every l = s L.
    tri = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.5, 2.0, 0.0]])
    model = _model(tri, [[0, 1, 2]], device)
    state = model.state()
    L = np.linalg.norm(tri[[0, 1, 2]] - tri[[1, 2, 0]], axis=1)
    at_rest = energy(model, state)  # zero up to the float32 rounding of the rest lengths
    assert at_rest["kinetic"] == 0.0 and at_rest["bending"] == 0.0
    assert 0.0 <= at_rest["elastic"] < 1e-12
    for s in (1.25, 0.6):
        _assign(state.x, (s * tri).astype(np.float32))
        e = energy(model, state)
        expected = float(np.sum(_spring(s * L, L, KC)))
        assert e["elastic"] == pytest.approx(expected, rel=1e-6)
        assert e["bending"] == 0.0 and e["kinetic"] == 0.0
        assert e["total"] == e["elastic"]
    # Two triangles sharing edge (1, 2): one flap spring (0, 3) on top of five elastic springs.
    sq = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [2.0, 2.0, 0.5]])
    faces = [[0, 1, 2], [2, 1, 3]]
    model = _model(sq, faces, device)
    state = model.state()
    _assign(state.x, (1.1 * sq).astype(np.float32))
    e = energy(model, state)
    B = np.linalg.norm(sq[0] - sq[3])
    assert e["bending"] == pytest.approx(float(_spring(1.1 * B, B, KB)), rel=1e-6)
    edges = build_topology(np.array(faces), 4).edges
    L = np.linalg.norm(sq[edges[:, 0]] - sq[edges[:, 1]], axis=1)
    assert e["elastic"] == pytest.approx(float(np.sum(_spring(1.1 * L, L, KC))), rel=1e-6)


def test_single_edge_spring_against_its_rest_length(device):
    tri = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.5, 2.0, 0.0]])
    model = _model(tri, [[0, 1, 2]], device)
    state = model.state()
    x = state.x.numpy().astype(np.float64)
    edges = model.topology.edges
    lengths = np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1)
    rest = state.rest_length.numpy().copy()  # a copy: on the CPU numpy() shares the array's memory
    for factor in (0.8, 1.3):
        changed = rest.copy()
        changed[1] = np.float32(factor * rest[1])
        _assign(state.rest_length, changed)
        expected = float(np.sum(_spring(lengths, changed.astype(np.float64), KC)))
        # The other two springs are at rest up to the float32 rounding of their rest lengths.
        assert expected == pytest.approx(float(_spring(lengths[1], float(changed[1]), KC)), rel=1e-9)
        assert energy(model, state)["elastic"] == pytest.approx(expected, rel=1e-12)


def test_near_rest_energy_keeps_its_digits(device):
    # Strain 1e-5: E = K L (s - ln(1 + s)) ~ K L s^2 / 2, far below float32 resolution of l - L - L ln(l / L).
    tri = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.5, 2.0, 0.0]])
    model = _model(tri, [[0, 1, 2]], device)
    state = model.state()
    rest = state.rest_length.numpy().astype(np.float64)
    x32 = (tri * (1.0 + 1e-5)).astype(np.float32)
    _assign(state.x, x32)
    x = x32.astype(np.float64)
    edges = model.topology.edges
    s = np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1) / rest - 1.0
    assert np.all(np.abs(s - 1e-5) < 1e-6)
    series = s**2 / 2 - s**3 / 3 + s**4 / 4
    expected = float(np.sum(KC * rest * series))
    assert energy(model, state)["elastic"] == pytest.approx(expected, rel=1e-8)


def test_kinetic_energy_of_known_velocity_fields(device):
    x, faces = ref.jittered_sphere(1, 10.0, 0.1, seed=4)
    scene = cw.Scene(mesh=cw.TriangleMesh(x, faces), model={"density": 2.5}, solver={"dt": 0.05})
    sim = cw.Simulation(scene, device=device)
    sim.step(3)  # rest areas grown off their initial values
    areas = sim.rest_areas()
    vertex_area = ref.vertex_areas(areas, faces, len(x))
    # A uniform velocity u: 1/2 rho (total rest area) |u|^2.
    u = np.array([0.3, -1.2, 0.7])
    _assign(sim.device_state.v, np.tile(u, (len(x), 1)).astype(np.float32))
    e = energy(sim.model, sim.device_state)
    assert e["kinetic"] == pytest.approx(0.5 * 2.5 * areas.sum() * float(u @ u), rel=1e-6)
    # A random field against float64 NumPy.
    v = np.random.default_rng(9).normal(size=(len(x), 3)).astype(np.float32)
    _assign(sim.device_state.v, v)
    e = energy(sim.model, sim.device_state)
    expected = 0.5 * 2.5 * float(np.sum(vertex_area * np.sum(v.astype(np.float64) ** 2, axis=1)))
    assert e["kinetic"] == pytest.approx(expected, rel=1e-12)
    assert e["total"] == pytest.approx(e["kinetic"] + e["elastic"] + e["bending"], rel=1e-15)


def test_energy_against_float64_reference_on_jittered_sphere(device):
    x, faces = ref.jittered_sphere(2, 10.0, 0.08, seed=7)
    model = _model(x, faces, device)
    state = model.state()
    rng = np.random.default_rng(11)
    E = model.num_edges
    x_new = (x * (1.0 + 0.05 * rng.uniform(-1.0, 1.0, size=(len(x), 1)))).astype(np.float32)
    rest = (state.rest_length.numpy() * rng.uniform(0.8, 1.2, size=E)).astype(np.float32)
    bend = (state.bending_rest_length.numpy() * rng.uniform(0.8, 1.2, size=E)).astype(np.float32)
    _assign(state.x, x_new)
    _assign(state.rest_length, rest)
    _assign(state.bending_rest_length, bend)
    e = energy(model, state)

    topo = ref.reference_topology(faces, len(x))
    perm = ref.edge_permutation(topo, model.topology.edges)
    xr = x_new.astype(np.float64)
    rest_ref = rest[perm].astype(np.float64)
    bend_ref = bend[perm][topo.flap_edges].astype(np.float64)
    elastic = ref.spring_energy(xr, topo, rest_ref, bend_ref, KC, 0.0)
    bending = ref.spring_energy(xr, topo, rest_ref, bend_ref, 0.0, KB)
    assert e["elastic"] == pytest.approx(elastic, rel=1e-10)
    assert e["bending"] == pytest.approx(bending, rel=1e-10)
    assert e["elastic"] > 0.1 and e["bending"] > 0.1
    # Repeatable bit for bit.
    assert energy(model, state) == e


def test_energy_of_a_non_finite_state_is_not_finite(device):
    x, faces = ref.icosphere(1, 5.0)
    model = _model(x, faces, device)
    state = model.state()
    bad = x.astype(np.float32)
    bad[3, 1] = np.nan
    _assign(state.x, bad)
    assert not math.isfinite(energy(model, state)["total"])


def test_energy_floor_is_every_spring_at_about_4_5_percent_strain(device):
    x, faces = ref.jittered_sphere(1, 10.0, 0.05, seed=2)
    model = _model(x, faces, device)
    state = model.state()
    L = state.rest_length.numpy().astype(np.float64)
    interior = model.topology.flaps[:, 0] >= 0
    B = state.bending_rest_length.numpy().astype(np.float64)[interior]
    floor = energy_floor(model, state)
    assert floor == pytest.approx(1e-3 * (KC * L.sum() + KB * B.sum()), rel=1e-12)
    # s - ln(1 + s) = 1e-3 at s = 0.0453905: the uniformly stretched mesh holds exactly the floor.
    _assign(state.x, (x * 1.0453904959636917).astype(np.float32))
    e = energy(model, state)
    assert e["elastic"] + e["bending"] == pytest.approx(floor, rel=1e-4)


# --------------------------------------------------------------------------- stable dt


def test_stable_dt_of_equilateral_triangle(device):
    L, K, rho = 2.0, 3.0, 1.5
    tri = np.array([[0.0, 0.0, 0.0], [L, 0.0, 0.0], [L / 2, L * math.sqrt(3.0) / 2, 0.0]])
    model = _model(tri, [[0, 1, 2]], device, elastic_stiffness=K, density=rho)
    state = model.state()
    m = rho * (math.sqrt(3.0) / 4 * L * L) / 3.0
    exact = _exact_stable_dt(tri, np.array([[0, 1, 2]]), np.full(3, L), np.zeros(0), K, 0.0, np.full(3, m))
    # The breathing mode: omega^2 = 3 k / m, k = K / L.
    assert exact == pytest.approx(2.0 / math.sqrt(3.0 * K / L / m), rel=1e-6)
    estimate = estimate_stable_dt(model, state)
    assert estimate == pytest.approx(2.0 / math.sqrt(4.0 * K / L / m), rel=1e-6)  # Gershgorin: 2 * 2k / m
    assert exact / 2.0 <= estimate <= exact
    # gamma > 1/2 lowers the limit to sqrt(2 / gamma) / omega_max.
    assert estimate_stable_dt(model, state, gamma=1.0) == pytest.approx(estimate * math.sqrt(2.0) / 2.0, rel=1e-12)
    with pytest.raises(ValueError, match="gamma"):
        estimate_stable_dt(model, state, gamma=0.3)


def test_stable_dt_is_a_lower_bound_on_a_stressed_mesh(device):
    # Rest lengths 20 % off both ways: compressed springs have negative transverse stiffness,
    # stretched ones positive; the estimate must stay under the exact linearised limit.
    x, faces = ref.jittered_sphere(1, 10.0, 0.1, seed=5)
    model = _model(x, faces, device, elastic_stiffness=2.0, bending_stiffness=6.0, density=0.7)
    state = model.state()
    rng = np.random.default_rng(3)
    E = model.num_edges
    rest = (state.rest_length.numpy() * rng.uniform(0.8, 1.2, size=E)).astype(np.float32)
    bend = (state.bending_rest_length.numpy() * rng.uniform(0.8, 1.2, size=E)).astype(np.float32)
    _assign(state.rest_length, rest)
    _assign(state.bending_rest_length, bend)
    topo = ref.reference_topology(faces, len(x))
    perm = ref.edge_permutation(topo, model.topology.edges)
    xs = state.x.numpy().astype(np.float64)
    masses = 0.7 * ref.vertex_areas(state.rest_area.numpy().astype(np.float64), faces, len(x))
    exact = _exact_stable_dt(
        xs, faces, rest[perm].astype(np.float64), bend[perm][topo.flap_edges].astype(np.float64), 2.0, 6.0, masses
    )
    estimate = estimate_stable_dt(model, state)
    assert exact / 2.0 <= estimate <= exact


def test_stable_dt_without_springs_and_of_a_bad_state(device):
    x, faces = ref.icosphere(1, 5.0)
    model = _model(x, faces, device, elastic_stiffness=0.0, bending_stiffness=0.0)
    assert estimate_stable_dt(model, model.state()) == math.inf
    model = _model(x, faces, device)
    state = model.state()
    bad = x.astype(np.float32)
    bad[0, 0] = np.inf
    _assign(state.x, bad)
    assert math.isnan(estimate_stable_dt(model, state))


def _phantom_run(device, dt, velocity):
    """The phantom (80 triangles) with stiff springs, no growth and no damping, started with ``velocity``."""
    scene = cw.Scene(
        mesh=cw.make_phantom(subdivisions=1),
        model={"elastic_stiffness": 1e4, "growth_rate": 0.0, "damping": 0.0},
        solver={"dt": dt, "steps_per_frame": 100},
    )
    sim = cw.Simulation(scene, device=device)
    if velocity is not None:
        _assign(sim.device_state.v, velocity)
    return sim


def test_explicit_step_below_the_estimate_stays_bounded_and_far_above_blows_up(device):
    probe = _phantom_run(device, 0.05, None)
    estimate = estimate_stable_dt(probe.model, probe.device_state)
    x = probe.positions()
    topo = ref.reference_topology(probe.faces, len(x))
    perm = ref.edge_permutation(topo, probe.model.topology.edges)
    exact = _exact_stable_dt(
        x,
        probe.faces,
        probe.rest_lengths()[perm],
        probe.bending_rest_lengths()[perm][topo.flap_edges],
        1e4,
        5.0,
        probe.masses(),
    )
    assert exact / 2.0 <= estimate <= exact

    # A small random kick (displacements ~ |v| dt, far below the ~10 mm edges): the linear regime.
    velocity = (1e-2 * np.random.default_rng(1).normal(size=x.shape)).astype(np.float32)
    stable = _phantom_run(device, 0.8 * estimate, velocity)
    start = energy(stable.model, stable.device_state)["total"]
    x0 = stable.positions()
    stable.step(300)
    end = energy(stable.model, stable.device_state)["total"]
    assert math.isfinite(end) and end < 2.0 * start  # undamped: the energy oscillates, it does not grow
    assert np.max(np.linalg.norm(stable.positions() - x0, axis=1)) < 1.0  # mm

    unstable = _phantom_run(device, 3.0 * exact, velocity)
    unstable.step(300)
    end = energy(unstable.model, unstable.device_state)["total"]
    assert not math.isfinite(end) or end > 1e3 * start


# --------------------------------------------------------------------------- messages


def _message(**changes):
    kwargs = dict(
        check="energy",
        step=1187,
        frame=12,
        dt=0.05,
        stable_dt=0.0123,
        integrator="newmark-explicit",
        detail="energy grew 35.2x in one frame, bound 10x",
    )
    kwargs.update(changes)
    return instability_message(**kwargs)


def test_instability_message_names_where_what_and_the_options():
    text = _message()
    assert "\n" not in text
    assert "frame 12" in text and "step 1187" in text
    assert "energy check" in text and "35.2x" in text
    assert "0.0123" in text
    assert "-o solver.dt=0.0061" in text  # 0.5 * 0.0123 = 0.00615, rounded down to 2 digits
    assert "-o solver.integrator=newmark-implicit" in text
    assert "-o solver.adaptive=true" in text
    for check in CHECKS:
        assert f"{check} check" in _message(check=check, detail="x\ny")
        assert "\n" not in _message(check=check, detail="x\ny")
    assert _message(frame=None).startswith("numerical instability at step 1187:")


def test_instability_message_suggested_dt():
    # Never above half the current dt, and rounded down to two significant digits.
    assert "-o solver.dt=0.01)" in _message(dt=0.02, stable_dt=0.5)
    assert "-o solver.dt=120)" in _message(dt=1000.0, stable_dt=241.0)
    assert "-o solver.dt=0.0061)" in _message(stable_dt=0.0122)  # 0.0061 exactly, not 0.006
    # Implicit runs: half the current dt, and no suggestion to switch to the implicit integrator.
    text = _message(integrator="newmark-implicit", check="displacement", dt=0.8, detail="0.9 mm, bound 0.5 mm")
    assert "-o solver.dt=0.4) or adaptive" in text and "solver.integrator" not in text
    assert "-o solver.adaptive=true" in text
    # A run that already sub-stepped adaptively is not offered it again.
    assert "adaptive" not in _message(adaptive=True).split("Options:")[1]
    assert "0.0123" in text  # the explicit estimate is still reported
    assert "could not be estimated" in _message(stable_dt=math.nan)
    assert "no stable-dt limit" in _message(stable_dt=math.inf)
    with pytest.raises(ValueError, match="check"):
        _message(check="energy-growth")
    with pytest.raises(ValueError, match="integrator"):
        _message(integrator="rk4")


def test_stable_dt_warning():
    text = stable_dt_warning(0.05, 0.0123, "newmark-explicit")
    assert text is not None and "\n" not in text
    assert "0.05" in text and "0.0123" in text
    assert "-o solver.dt=0.0061" in text
    assert "-o solver.integrator=newmark-implicit" in text and "-o solver.adaptive=true" in text
    assert stable_dt_warning(0.01, 0.0123, "newmark-explicit") is None
    assert stable_dt_warning(0.0123, 0.0123, "newmark-explicit") is None
    assert stable_dt_warning(0.05, 0.0123, "newmark-implicit") is None
    assert stable_dt_warning(0.05, math.inf, "newmark-explicit") is None
    assert stable_dt_warning(0.05, math.nan, "newmark-explicit") is None


def test_the_monitor_s_sums_are_the_energy_and_floor_and_a_world_s_own_in_a_batch(device):
    # The monitor sums every world in two launches: each world's kinetic energy and energy floor
    # agree with energy() and energy_floor() (float64 sums in another order), and a world's bits
    # are the same alone and in a batch, so its checks decide alike.
    scenes = [
        cw.Scene(mesh={"phantom": {"subdivisions": sub, "seed": seed}}, model=model, solver={"dt": 0.05})
        for sub, seed, model in ((2, 1, {}), (1, 2, {"density": 3.0, "bending_stiffness": 0.0}), (2, 3, {"elastic_stiffness": 2.0}))
    ]
    batch = cw.Batch(scenes, device=device)
    rng = np.random.default_rng(5)
    for w in range(len(scenes)):
        view = batch._view(w)
        _assign(view.v, rng.normal(size=(view.v.shape[0], 3)).astype(np.float32))
    kinetic, floors = batch._sums(batch._states[batch._current])
    for w, scene in enumerate(scenes):
        sim = cw.Simulation(scene, device=device)
        sim.set_state(velocities=batch._view(w).v.numpy())
        alone = stability.MonitorSums.alone(sim.model)(sim.device_state)
        assert alone[0][0] == kinetic[w] and alone[1][0] == floors[w]
        assert kinetic[w] == pytest.approx(energy(sim.model, sim.device_state)["kinetic"], rel=1e-12) and kinetic[w] > 0
        assert floors[w] == pytest.approx(stability.energy_floor(sim.model, sim.device_state), rel=1e-12) and floors[w] > 0

