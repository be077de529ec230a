"""Stiff and extreme cases: each one runs to the end with bounded energy or stops with the monitor's message.

The cases, their expected outcomes and the reasons are in ``docs/extreme-cases.md``;
``benchmarks/extreme.py`` runs them at full size.

Meshes are small. ``small_phantom(s)`` is the built-in phantom shrunk 16 times: at
subdivisions 1, 2 and 3 (80, 320 and 1,280 triangles) its edges are as long as those of
the full-size phantom at subdivisions 5, 6 and 7 (0.79 to 1.32 mm at 1), so its stable
time steps are close to the full-size ones (the estimates within 10 %, the exact limits
within 30 %, on the same side of the paper's dt = 0.05), while the curvature and the run
time are not. The strips are hand-built from triangles of aspect ratio 100.

A completed case must have, at every frame end, finite positions, a total energy of at
most ``ENERGY_BOUND`` times the monitor's energy floor (the energy of the mesh with every
spring strained about 4.5 %), no edge strained more than ``STRAIN_BOUND``, and, where its
trajectory is well conditioned, positions within ``AGREEMENT`` of the motion from a
converged reference run (the explicit integrator at a small fraction of its exact stable
dt, to the same end time): not silent garbage. A stopped case must raise
:class:`~cortexwarp.NumericalError` with the check that fired, at a step within the run,
leaving the last good (finite) state, with a message naming the frame and step, dt, the
estimated stable dt and the options. The explicit integrator's outcome is predicted from
its exact stability limit, 2 / omega_max of the float64 linearised spring system.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp import stability
from cortexwarp.errors import NumericalError
from extreme_cases import energy_ratio, exact_stable_dt, max_strain, strip_mesh

EXPLICIT, IMPLICIT = "newmark-explicit", "newmark-implicit"
INTEGRATORS = (EXPLICIT, IMPLICIT)

SMALL_RADII = (34.0 / 16, 27.0 / 16, 23.0 / 16)
"""[mm] The phantom's semi-axes over 16: subdivisions s + 4 of the full size has these edge lengths at s."""

ENERGY_BOUND = 1.0
"""Completed runs keep total energy / energy floor at or below this at every frame end."""

STRAIN_BOUND = 0.2
"""Completed runs keep every edge's |l / L - 1| at or below this (fast growth reaches 0.09)."""

AGREEMENT = 0.1
"""Completed runs end within this fraction of the rms motion (rms distance to the reference)."""


# --------------------------------------------------------------------------- meshes


def small_phantom(subdivisions: int = 1) -> cw.TriangleMesh:
    return cw.make_phantom(subdivisions=subdivisions, shape="ellipsoid", radii=SMALL_RADII)


def aspect_ratios(mesh: cw.TriangleMesh) -> np.ndarray:
    """(T,) longest edge over the altitude onto it."""
    p = mesh.vertices[mesh.faces]
    edges = np.linalg.norm(p[:, [1, 2, 0]] - p, axis=2)
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    longest = edges.max(axis=1)
    return longest / (2.0 * area / longest)


# --------------------------------------------------------------------------- running a case


@dataclass
class Outcome:
    sim: cw.Simulation
    error: NumericalError | None
    energy_ratios: list[float]
    """Total energy over the energy floor at the end of each completed frame."""
    steps_per_frame: int


def simulate(mesh, device, *, model=None, solver=None, frames=4, steps_per_frame=25, start=None) -> Outcome:
    """Run like the command does (the monitor after every frame); stop at the first NumericalError.

    ``start``: a function called with the Simulation before stepping.
    """
    solver = {"frames": frames, "steps_per_frame": steps_per_frame, **(solver or {})}
    sim = cw.Simulation(cw.Scene(mesh=mesh, model=model or {}, solver=solver), device=device)
    if start is not None:
        start(sim)
    ratios = []
    try:
        for _ in range(frames):
            sim.step(steps_per_frame, check=True)
            ratios.append(energy_ratio(sim))
    except NumericalError as error:
        return Outcome(sim, error, ratios, steps_per_frame)
    return Outcome(sim, None, ratios, steps_per_frame)


def jiggle(sim: cw.Simulation, *, fraction: float = 1e-4, seed: int = 0) -> None:
    """Displace every vertex by ``fraction`` of the shortest edge in a random direction (seeded)."""
    x = sim.mesh.vertices
    edges = sim.model.edges.numpy()
    shortest = np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1).min()
    direction = np.random.default_rng(seed).normal(size=x.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    sim.device_state.x.assign(sim.device_state.x.numpy() + (fraction * shortest * direction).astype(np.float32))


_references: dict = {}


def reference_positions(key, mesh, device, *, model=None, end_time: float, dt: float) -> np.ndarray:
    """Positions at ``end_time`` of an explicit run at the largest step <= ``dt`` that divides it (cached by key)."""
    full_key = (key, device, end_time, dt)
    if full_key not in _references:
        steps = math.ceil(end_time / dt - 1e-9)
        scene = cw.Scene(mesh=mesh, model=model or {}, solver={"dt": end_time / steps, "steps_per_frame": 100})
        sim = cw.Simulation(scene, device=device)
        sim.step(steps, check=True)
        _references[full_key] = sim.positions()
    return _references[full_key]


def assert_completed(outcome: Outcome, *, frames: int = 4) -> None:
    sim = outcome.sim
    assert outcome.error is None, f"expected to complete, stopped: {outcome.error}"
    assert sim.step_count == frames * outcome.steps_per_frame
    assert np.all(np.isfinite(sim.positions())) and np.all(np.isfinite(sim.velocities()))
    assert len(outcome.energy_ratios) == frames
    assert max(outcome.energy_ratios) <= ENERGY_BOUND, outcome.energy_ratios
    assert max_strain(sim) <= STRAIN_BOUND
    assert all(math.isfinite(v) for v in sim.measures().values())


def assert_agrees(outcome: Outcome, reference: np.ndarray, *, fraction: float = AGREEMENT) -> None:
    x, x0 = outcome.sim.positions(), outcome.sim.mesh.vertices
    motion = np.sqrt(np.mean(np.sum((reference - x0) ** 2, axis=1)))
    error = np.sqrt(np.mean(np.sum((x - reference) ** 2, axis=1)))
    assert motion > 0.0
    assert error <= fraction * motion, f"rms distance {error:.3g} to the reference, motion {motion:.3g}"


def assert_stopped(outcome: Outcome, *, check: str = "displacement") -> None:
    error, sim = outcome.error, outcome.sim
    assert error is not None, f"expected the {check} check to stop the run; it completed"
    assert error.check == check, str(error)
    assert isinstance(error, cw.CortexwarpError) and error.exit_code == 3
    frames_run = len(outcome.energy_ratios) + 1
    assert (error.step - 1) // outcome.steps_per_frame + 1 == error.frame == frames_run
    if check != "energy":  # checked every step: the state is left after the last good one
        assert sim.step_count == error.step - 1
    assert np.all(np.isfinite(sim.positions()))
    message = str(error)
    assert "\n" not in message
    assert f"frame {error.frame}, step {error.step}: the {check} check fired" in message
    assert f"{sim.solver.name} with dt = {sim.dt:g}" in message
    estimate = stability.estimate_stable_dt(sim.model, sim.device_state, gamma=sim.solver.gamma)
    assert f"the estimated stable dt of the explicit integrator is {estimate:.3g}" in message
    assert "-o solver.dt=" in message
    assert ("-o solver.adaptive=true" in message) == (not sim.adaptive)  # not offered to a run that has it
    if sim.solver.name == EXPLICIT:
        assert f"-o solver.integrator={IMPLICIT}" in message


# --------------------------------------------------------------------------- stiffness and dt


@pytest.mark.parametrize("dt", [0.05, 0.5])
@pytest.mark.parametrize("stiffness", [1.0, 100.0, 1e4])
@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_elastic_stiffness_and_dt(device, integrator, stiffness, dt):
    # Explicit: stops exactly when dt exceeds its exact limit (0.44, 0.075, 0.0075 for K_c = 1, 100,
    # 1e4 here), so it completes only K_c = 1 and 100 at dt = 0.05; implicit completes all six.
    mesh = small_phantom()
    model = {"elastic_stiffness": stiffness}
    out = simulate(mesh, device, model=model, solver={"integrator": integrator, "dt": dt})
    limit = exact_stable_dt(cw.Simulation(cw.Scene(mesh=mesh, model=model), device=device))
    assert out.sim.stable_dt <= limit  # the estimate is a lower bound
    if integrator == EXPLICIT and dt > limit:
        assert_stopped(out)
        return
    assert dt < 0.9 * limit or integrator == IMPLICIT  # no case sits on the edge
    assert_completed(out)
    end = 100 * dt
    reference = reference_positions(("stiffness", stiffness), mesh, device, model=model, end_time=end,
                                    dt=min(limit / 8, dt / 10))
    assert_agrees(out, reference)


def test_adaptive_substeps_carry_the_stiffest_case_and_stop_where_they_cannot(device):
    # K_c = 1e4: the exact limit is 0.0075. From dt = 0.05 halving reaches 0.00625 and completes;
    # from dt = 0.5 the smallest sub-step, 0.5 / 64 = 0.0078, is still above it: stopped, not hung.
    mesh = small_phantom()
    model = {"elastic_stiffness": 1e4}
    out = simulate(mesh, device, model=model, solver={"dt": 0.05, "adaptive": True})
    assert_completed(out)
    limit = exact_stable_dt(out.sim)
    assert 0.05 / 64 <= out.sim.measures()["dt"] < limit
    assert all(dt < limit for _, dt in out.sim.dt_history)
    assert_agrees(out, reference_positions(("stiffness", 1e4), mesh, device, model=model, end_time=5.0,
                                           dt=limit / 8))
    out = simulate(mesh, device, model=model, solver={"dt": 0.5, "adaptive": True})
    assert 0.5 / 64 > exact_stable_dt(out.sim)
    assert_stopped(out)


def test_unconverged_newton_solves_are_counted_and_retried_adaptively(device):
    # Two Newton iterations of two CG iterations, to a tolerance of 1e-9, leave the stiff step
    # unconverged. Without adaptive sub-stepping the run goes on and counts the steps; with it the
    # frame is redone with smaller sub-steps, where the same caps do converge.
    solver = {"integrator": IMPLICIT, "dt": 0.5, "newton_max_iterations": 2, "cg_max_iterations": 2,
              "newton_tolerance": 1e-9, "steps_per_frame": 5}
    scene = cw.Scene(mesh=small_phantom(), model={"elastic_stiffness": 1e4}, solver=solver)
    sim = cw.Simulation(scene, device=device)
    sim.step(5, check=True)
    m = sim.measures()
    assert m["newton_failed_steps"] >= 1 and m["newton_residual"] > 1e-9
    adaptive = cw.Simulation(scene.with_overrides({"solver.adaptive": True}), device=device)
    adaptive.step(5, check=True)
    m = adaptive.measures()
    assert m["dt"] < 0.5 and m["newton_failed_steps"] == 0


# --------------------------------------------------------------------------- slivers and near-degenerate triangles


@pytest.mark.parametrize("kind", ["needle", "cap"])
def test_aspect_ratio_100_strips(device, kind):
    # Explicit at the paper's dt is far above the strips' exact limits (0.0067 needle, 0.0052 cap):
    # stopped. It completes at 0.9 times the exact limit and stops at 1.2 times. Implicit completes.
    # Their trajectories are ill conditioned (a thin strip buckling under growth): explicit runs at
    # limit / 5 ... limit / 40 differ by 8 to 23 % of the motion, so no reference agreement is asked.
    mesh = strip_mesh(kind)
    assert np.all(np.abs(aspect_ratios(mesh) / 100.0 - 1.0) < 0.01)
    assert_stopped(simulate(mesh, device, solver={"dt": 0.05}))
    limit = exact_stable_dt(cw.Simulation(cw.Scene(mesh=mesh), device=device))
    assert 0.004 < limit < 0.01
    assert_completed(simulate(mesh, device, solver={"dt": 0.9 * limit}))
    # Seeded by a displacement of 1e-4 of the shortest edge (not by device-dependent rounding), the
    # unstable mode stops the run within a frame at 1.5 times the limit. At 1.2 times, on the cap strip,
    # the springs' nonlinearity saturates it at about 6 % strain and the monitor may not fire
    # (docs/extreme-cases.md, Findings).
    assert_stopped(simulate(mesh, device, solver={"dt": 1.5 * limit}, frames=2, start=jiggle))
    assert_completed(simulate(mesh, device, solver={"integrator": IMPLICIT, "dt": 0.05}))


def test_implicit_on_a_long_cap_strip_completes(device):
    # 200 x 4 cells (1,600 triangles, 200 mm long). A Newton solve may stop early only where its last
    # correction is float32 rounding at every vertex; a rule on whole-mesh norms, which grow with the
    # strip's length, once ended every step here after one iteration and the run diverged.
    out = simulate(strip_mesh("cap", cells=200), device, solver={"integrator": IMPLICIT}, frames=8)
    assert_completed(out, frames=8)


# --------------------------------------------------------------------------- refinement at fixed dt


def test_refinement_lowers_the_stable_dt_as_edge_length_to_the_1_5(device):
    # Halving the edges quarters the masses and doubles the spring rates: omega_max doubles
    # times sqrt 2, the stable dt falls by 2^1.5 = 2.83 per subdivision (4x the triangles).
    estimates, limits = [], []
    for subdivisions in (1, 2, 3):
        sim = cw.Simulation(cw.Scene(mesh=small_phantom(subdivisions)), device=device)
        estimates.append(sim.stable_dt)
        limits.append(exact_stable_dt(sim))
    for coarse, fine in zip(limits, limits[1:]):
        assert coarse / fine == pytest.approx(2.0**1.5, rel=0.15)
    for estimate, limit in zip(estimates, limits):
        assert 0.4 * limit < estimate <= limit
    assert limits[1] > 0.05 > limits[2]  # the paper's dt: stable at 4x, not at 16x


@pytest.mark.parametrize("subdivisions", [2, 3])
@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_refined_mesh_at_fixed_dt(device, integrator, subdivisions):
    # 4x (320 triangles) and 16x (1,280) the triangles of small_phantom(1), at dt = 0.05: explicit
    # completes at 4x and stops at 16x, whose exact limit (0.045) is below dt; implicit completes both.
    mesh = small_phantom(subdivisions)
    out = simulate(mesh, device, solver={"integrator": integrator})
    limit = exact_stable_dt(cw.Simulation(cw.Scene(mesh=mesh), device=device))
    if integrator == EXPLICIT and subdivisions == 3:
        assert limit < 0.05
        assert_stopped(out)
        return
    assert_completed(out)
    assert_agrees(out, reference_positions(("refined", subdivisions), mesh, device, end_time=5.0, dt=limit / 8))


# --------------------------------------------------------------------------- growth and carrying capacity


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_fast_growth(device, integrator):
    # growth_rate 0.1 (50 times the paper's): the rest areas grow 5-fold in 800 steps (t = 40); the
    # surface follows, springs stay within a few per cent of their rest lengths.
    mesh = small_phantom()
    model = {"growth_rate": 0.1}
    out = simulate(mesh, device, model=model, solver={"integrator": integrator}, frames=8, steps_per_frame=100)
    assert_completed(out, frames=8)
    assert out.sim.rest_areas().sum() > 4.0 * _area(mesh)
    assert out.sim.measures()["area"] > 4.0 * _area(mesh)
    assert_agrees(out, reference_positions(("growth", 0.1), mesh, device, model=model, end_time=40.0, dt=0.005))


def _area(mesh) -> float:
    p = mesh.vertices[mesh.faces]
    return float(0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_carrying_capacity_far_above_the_areas(device, integrator):
    # k = 100 times the mean initial triangle area: nearly exponential growth at the paper's rate.
    mesh = small_phantom()
    model = {"carrying_capacity": 100.0 * _area(mesh) / len(mesh.faces)}
    out = simulate(mesh, device, model=model, solver={"integrator": integrator}, frames=8, steps_per_frame=100)
    assert_completed(out, frames=8)
    assert_agrees(out, reference_positions(("capacity", 100.0), mesh, device, model=model, end_time=40.0, dt=0.005))


def test_carrying_capacity_far_below_the_areas(device):
    # k = mean initial area / 100: the triangles shrink toward k (fast: the logistic rate is
    # m (A / k - 1), about 0.2 here), the edges shorten and the explicit limit falls with them. The
    # explicit run completes while its limit is above dt and stops once it falls below; the implicit
    # run goes on and follows the reference.
    mesh = small_phantom()
    model = {"carrying_capacity": 0.01 * _area(mesh) / len(mesh.faces)}
    out = simulate(mesh, device, model=model, frames=30, steps_per_frame=100)
    assert_stopped(out)
    assert out.error.frame > 5  # the first frames are stable: it is the shrinking that breaks it
    assert exact_stable_dt(out.sim) < 0.05 < exact_stable_dt(cw.Simulation(out.sim.scene, device=device))
    frames = out.error.frame
    out = simulate(mesh, device, model=model, solver={"integrator": IMPLICIT}, frames=frames, steps_per_frame=100)
    assert_completed(out, frames=frames)
    assert out.sim.measures()["area"] < 0.1 * _area(mesh)
    end = 5.0 * frames
    assert_agrees(out, reference_positions(("capacity", 0.01), mesh, device, model=model, end_time=end, dt=0.005))


# --------------------------------------------------------------------------- relaxation times


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_relaxation_time_infinite(device, integrator):
    # tau = inf: no plasticity; the plasticity terms are compiled out. Completes.
    mesh = small_phantom()
    model = {"elastic_relaxation_time": math.inf, "bending_relaxation_time": math.inf}
    out = simulate(mesh, device, model=model, solver={"integrator": integrator}, frames=8, steps_per_frame=100)
    assert "elastic_plasticity" not in out.sim.terms and "bending_plasticity" not in out.sim.terms
    assert_completed(out, frames=8)
    assert_agrees(out, reference_positions(("tau", math.inf), mesh, device, model=model, end_time=40.0, dt=0.005))


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_relaxation_time_of_one_step(device, integrator):
    # tau = dt = 0.05: each step the rest lengths forget 1 - 1/e of their strain, the surface is nearly
    # fluid. Completes with bounded energy, but the rest-state update (docs/model.md, *The step*, 5.) relaxes toward the
    # lengths at x_{n+1} held fixed over the step, a first-order error in dt / tau: at dt = tau the
    # result lies about half the motion away from the dt -> 0 limit, and halving dt halves that.
    mesh = small_phantom()
    tau = 0.05
    model = {"elastic_relaxation_time": tau, "bending_relaxation_time": tau}
    out = simulate(mesh, device, model=model, solver={"integrator": integrator, "dt": tau}, frames=4, steps_per_frame=50)
    assert_completed(out)
    limit = reference_positions(("tau", tau), mesh, device, model=model, end_time=10.0, dt=tau / 40)
    half = reference_positions(("tau", tau), mesh, device, model=model, end_time=10.0, dt=tau / 2)
    motion = np.sqrt(np.mean(np.sum((limit - mesh.vertices) ** 2, axis=1)))
    distance = lambda x: np.sqrt(np.mean(np.sum((x - limit) ** 2, axis=1))) / motion  # noqa: E731
    assert 0.25 < distance(out.sim.positions()) < 0.75
    assert distance(out.sim.positions()) / distance(half) == pytest.approx(2.0, rel=0.25)


# --------------------------------------------------------------------------- zero damping


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_zero_damping(device, integrator):
    # No dissipation: growth drives undamped oscillations whose energy stays bounded.
    mesh = small_phantom()
    model = {"damping": 0.0}
    out = simulate(mesh, device, model=model, solver={"integrator": integrator}, frames=8, steps_per_frame=100)
    assert "damping" not in out.sim.terms
    assert_completed(out, frames=8)
    assert_agrees(out, reference_positions(("damping", 0.0), mesh, device, model=model, end_time=40.0, dt=0.005))


# --------------------------------------------------------------------------- far from the origin


OFFSET = 1e4
"""[mm] added to every coordinate."""


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_coordinates_far_from_the_origin(device, integrator):
    # The device stores positions relative to the initial centroid, so a mesh 1e4 mm out is simulated
    # with the float32 resolution of one at the origin: its run must agree with the unshifted run at
    # least as well as a control run whose initial coordinates are perturbed by rounding at their own
    # spacing (about 4096 times finer than the float32 spacing at 1e4 mm, u = 2^-10 mm). The bounds
    # derived for float32 at 1e4 (rounding of u / 2 per step, remembered over N = 2 / (c dt) = 80
    # steps: rms 2 sqrt(N) u / sqrt(12), largest N u / 2) hold a fortiori.
    mesh = small_phantom()
    shifted = cw.TriangleMesh(mesh.vertices + OFFSET, mesh.faces)
    own = float(np.spacing(np.float32(np.max(np.abs(mesh.vertices)))))
    rng = np.random.default_rng(0)
    control = cw.TriangleMesh(mesh.vertices + rng.uniform(-own / 2, own / 2, mesh.vertices.shape), mesh.faces)
    solver = {"integrator": integrator}
    base, far, near = (
        simulate(m, device, solver=solver, frames=8, steps_per_frame=100) for m in (mesh, shifted, control)
    )
    for out in (base, far, near):
        assert_completed(out, frames=8)
    u = float(np.spacing(np.float32(OFFSET)))
    memory = 2.0 / (base.sim.scene.model.damping * base.sim.dt)
    rms_bound = 2.0 * math.sqrt(memory) * u / math.sqrt(12.0)
    x = base.sim.positions()
    error = far.sim.positions() - OFFSET - x
    rms = float(np.sqrt(np.mean(error**2)))
    assert rms <= rms_bound
    assert np.max(np.abs(error)) <= memory * u / 2.0
    control_rms = float(np.sqrt(np.mean((near.sim.positions() - x) ** 2)))
    assert rms <= control_rms
    exact = base.sim.measures()
    noisy = [cw.measures(x + rng.normal(scale=rms_bound, size=x.shape), mesh.faces, device=device) for _ in range(4)]
    got = far.sim.measures()  # evaluated where the surface is, 1e4 mm out
    for name in cw.MEASURE_NAMES:
        scale = np.mean([abs(n[name] - exact[name]) for n in noisy])
        assert abs(got[name] - exact[name]) <= max(3.0 * scale, 8 * 2.0**-23 * abs(exact[name])), name
