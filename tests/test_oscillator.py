"""The breathing mode of one equilateral triangle against the known discrete behaviour of Newmark.

Three vertices, three edge springs (no flaps, bending off), no growth, no plasticity,
no damping. Displacing every vertex radially by u from the centroid stretches each side
by sqrt(3) u; linearised, each spring has the stiffness K L / l^2 = K / L at l = L, and
the radial restoring force on a vertex is 3 (K / L) u. With the vertex mass
m = rho A / 3 the mode is a linear oscillator of omega^2 = 3 K / (L m).

Newmark on a linear oscillator (state x, v, a) is a linear map per step. For the
average-acceleration method (beta 1/4, gamma 1/2) its eigenvalues are exp(+-i theta),
theta = 2 arctan(omega dt / 2): no numerical damping, period elongation of order
(omega dt)^2. For central difference (explicit, beta 0, gamma 1/2), theta =
2 arcsin(omega dt / 2), stable for omega dt < 2. The sampled displacement is then
u_n = A cos(theta n + phi) exactly; the amplitude A follows from the initial state,
which is the simulator's (v = a = 0 at the start, the displaced positions): see
:func:`newmark_oscillator`.

Measured: the period from the upward zero crossings of u_n (linearly interpolated),
the amplitude by least squares of u_n against cos, sin of theta n and a constant over
the first and the last three periods. The amplitude is 1e-3 L: the quadratic term of
the force law, K (l - L) / l = (K / L)(l - L)(1 - (l - L) / L + ...), shifts the
fundamental's amplitude by -u_0 / (3 r) (r = L / sqrt(3) the circumradius; 5.8e-4
relative here, from the Lindstedt expansion of u'' + omega^2 (u - u^2 / r) = 0) and its
frequency only at second order (1e-6). Float32 positions resolve u to about 3e-5 of
its amplitude; over thousands of steps that noise moves the fitted amplitude by up to
1e-3 relative. Measured deviations from the predictions on the CPU (2000 steps): period
at most 3.7e-5 relative (omega dt = 1.5, four samples a period; 3e-6 otherwise),
amplitude at most 1.6e-3 relative (after the -u_0 / (3 r) correction; the last window
at omega dt = 0.1 is 1.1e-3 off, float32 noise). Tolerances: period 1e-4 relative (the
smallest effect it must resolve, the elongation at omega dt = 0.1, is 8.3e-4),
amplitude 3e-3 relative (the discrete amplitude factors are 1.1e-2 and more from
omega dt = 0.3 on).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import cortexwarp as cw

L = 1.0  # side [mm]
K = 1.0  # elastic_stiffness
RHO = 1.0  # density
RADIUS = L / math.sqrt(3.0)
MASS = RHO * (math.sqrt(3.0) / 4.0 * L * L) / 3.0
OMEGA = math.sqrt(3.0 * K / (L * MASS))
AMPLITUDE = 1e-3 * L
STEPS = 2000

PERIOD_TOLERANCE = 1e-4
AMPLITUDE_TOLERANCE = 3e-3


def newmark_oscillator(omega_dt: float, beta: float, gamma: float) -> tuple[float, float, float]:
    """Newmark on u'' = -omega^2 u: (theta, rho, amplitude) of the oscillating eigenpair.

    From the 3 x 3 map of one step on (u, dt v, dt^2 a) (a_{n+1} = -omega^2 u_{n+1}).
    theta: phase advance per step; rho: amplitude factor per step; amplitude: that of
    u_n = amplitude rho^n cos(theta n + phi) for n >= 1, started from (1, 0, 0), the
    simulator's start (a = 0 at the first step, not -omega^2 u_0).
    """
    w2 = omega_dt**2
    step = np.empty((3, 3))
    for k, state in enumerate(np.eye(3)):
        u, v, a = state  # v in units of 1 / dt, a of 1 / dt^2
        u_pred = u + v + (0.5 - beta) * a
        v_pred = v + (1.0 - gamma) * a
        u_new = u_pred / (1.0 + beta * w2)
        a_new = -w2 * u_new
        step[:, k] = (u_new, v_pred + gamma * a_new, a_new)
    values, vectors = np.linalg.eig(step)
    k = int(np.argmax(values.imag))
    coefficients = np.linalg.solve(vectors, np.array([1.0, 0.0, 0.0], dtype=complex))
    return float(np.angle(values[k])), float(abs(values[k])), float(2.0 * abs(coefficients[k] * vectors[0, k]))


def test_closed_forms_of_the_discrete_oscillator():
    """The map above reproduces the known closed forms (a check of the predictions themselves)."""
    for omega_dt in (0.1, 0.6, 1.5):
        theta, rho, amplitude = newmark_oscillator(omega_dt, 0.25, 0.5)
        assert theta == pytest.approx(2.0 * math.atan(omega_dt / 2.0), rel=1e-12)
        assert rho == pytest.approx(1.0, abs=1e-12)
        # u_1 = u_0 / (1 + (omega dt / 2)^2), v_1 = -omega^2 dt u_1 / 2; energy conserved from there.
        assert amplitude == pytest.approx(1.0 / math.sqrt(1.0 + (omega_dt / 2.0) ** 2), rel=1e-12)
        theta, rho, amplitude = newmark_oscillator(omega_dt, 0.0, 0.5)
        assert theta == pytest.approx(2.0 * math.asin(omega_dt / 2.0), rel=1e-12)
        assert rho == pytest.approx(1.0, abs=1e-12)
        # u_1 = u_0; u_n = u_0 cos(theta n) + u_0 tan(theta / 2) sin(theta n).
        assert amplitude == pytest.approx(1.0 / math.cos(theta / 2.0), rel=1e-12)


def _triangle_run(device, *, integrator, omega_dt, steps=STEPS, **solver) -> np.ndarray:
    """u_n, n = 0..steps: the mean radial displacement of the three vertices from the centroid."""
    angles = 0.3 + np.array([0.0, 2.0, 4.0]) * math.pi / 3.0
    directions = np.stack([np.cos(angles), np.sin(angles), np.zeros(3)], axis=1)
    scene = cw.Scene(
        mesh=cw.TriangleMesh(RADIUS * directions, np.array([[0, 1, 2]])),
        model={
            "elastic_stiffness": K,
            "elastic_relaxation_time": math.inf,
            "bending_stiffness": 0.0,
            "bending_relaxation_time": math.inf,
            "growth_rate": 0.0,
            "density": RHO,
            "damping": 0.0,
        },
        solver={"integrator": integrator, "dt": omega_dt / OMEGA, "steps_per_frame": 1, **solver},
    )
    sim = cw.Simulation(scene, device=device)
    sim.device_state.x.assign(((RADIUS + AMPLITUDE) * directions).astype(np.float32))
    u = np.empty(steps + 1)
    for n in range(steps + 1):
        if n:
            sim.step(1)
        x = sim.positions()
        u[n] = np.mean(np.linalg.norm(x - x.mean(axis=0), axis=1)) - RADIUS
    return u


def _period_steps(u: np.ndarray) -> float:
    """Mean period in steps from the upward zero crossings of u (linear interpolation)."""
    up = np.nonzero((u[:-1] < 0.0) & (u[1:] >= 0.0))[0]
    crossings = up + u[up] / (u[up] - u[up + 1])
    assert len(crossings) >= 5
    return float((crossings[-1] - crossings[0]) / (len(crossings) - 1))


def _amplitude(u: np.ndarray, theta: float, window: slice) -> float:
    """Least-squares amplitude of u_n ~ A cos(theta n) + B sin(theta n) + C over ``window``."""
    n = np.arange(len(u))[window]
    basis = np.stack([np.cos(theta * n), np.sin(theta * n), np.ones(len(n))], axis=1)
    (c, s, _), *_ = np.linalg.lstsq(basis, u[window], rcond=None)
    return math.hypot(c, s)


def _check_mode(u: np.ndarray, omega_dt: float, beta: float, gamma: float) -> None:
    theta, rho, amplitude = newmark_oscillator(omega_dt, beta, gamma)
    assert rho == pytest.approx(1.0, abs=1e-12)
    period = _period_steps(u)
    assert period * theta / (2.0 * math.pi) == pytest.approx(1.0, abs=PERIOD_TOLERANCE)
    expected = AMPLITUDE * (1.0 - AMPLITUDE / (3.0 * RADIUS)) * amplitude
    window = max(int(3 * 2.0 * math.pi / theta), 10)
    for part in (slice(1, 1 + window), slice(len(u) - window, None)):
        assert _amplitude(u, theta, part) == pytest.approx(expected, rel=AMPLITUDE_TOLERANCE)


@pytest.mark.parametrize("omega_dt", [0.1, 0.3, 0.6])
def test_average_acceleration_period_and_amplitude(device, omega_dt):
    """Implicit Newmark, beta 1/4, gamma 1/2: omega_h = (2 / dt) arctan(omega dt / 2), amplitude kept."""
    u = _triangle_run(device, integrator="newmark-implicit", omega_dt=omega_dt)
    _check_mode(u, omega_dt, 0.25, 0.5)
    # The period is longer than the exact 2 pi / omega by the predicted elongation.
    elongation = _period_steps(u) * omega_dt / (2.0 * math.pi) - 1.0
    assert elongation == pytest.approx(omega_dt / (2.0 * math.atan(omega_dt / 2.0)) - 1.0, abs=PERIOD_TOLERANCE)
    assert elongation > 5.0 * PERIOD_TOLERANCE


@pytest.mark.parametrize("omega_dt", [0.1, 0.6, 1.5])
def test_central_difference_period_and_amplitude(device, omega_dt):
    """Explicit Newmark, gamma 1/2: omega_h = (2 / dt) arcsin(omega dt / 2), amplitude bounded."""
    u = _triangle_run(device, integrator="newmark-explicit", omega_dt=omega_dt)
    _check_mode(u, omega_dt, 0.0, 0.5)
    shortening = 1.0 - _period_steps(u) * omega_dt / (2.0 * math.pi)
    assert shortening > 2.0 * PERIOD_TOLERANCE


def test_numerical_damping_of_gamma_above_one_half(device):
    """Implicit Newmark with gamma 0.6, beta 0.3025 = (gamma + 1/2)^2 / 4: the amplitude decays by rho per step.

    At omega dt = 0.2 the predicted rho is 1 - 2.0e-3: a factor 0.55 over 300 steps. The
    amplitude tolerance then resolves the decay rate to about 1 %.
    """
    beta, gamma, omega_dt, steps = 0.3025, 0.6, 0.2, 300
    u = _triangle_run(device, integrator="newmark-implicit", omega_dt=omega_dt, steps=steps, beta=beta, gamma=gamma)
    theta, rho, _ = newmark_oscillator(omega_dt, beta, gamma)
    assert rho < 1.0 - 1e-3
    window = int(2.0 * math.pi / theta)
    # Fit u_n rho^-n, which is a pure sinusoid when the decay is the predicted one.
    n = np.arange(steps + 1)
    undamped = u / rho**n
    first = _amplitude(undamped, theta, slice(1, 1 + window))
    last = _amplitude(undamped, theta, slice(steps + 1 - window, None))
    assert last == pytest.approx(first, rel=AMPLITUDE_TOLERANCE)
    assert _period_steps(u) * theta / (2.0 * math.pi) == pytest.approx(1.0, abs=PERIOD_TOLERANCE)


def test_central_difference_unstable_beyond_omega_dt_2(device):
    """At omega dt = 2.1 the explicit map has the eigenvalue (b - sqrt(b^2 - 4)) / 2, b = 2 - (omega dt)^2,
    of modulus 1.88: the mode grows by 150 in 8 steps (less once nonlinear)."""
    u = _triangle_run(device, integrator="newmark-explicit", omega_dt=2.1, steps=8)
    assert not np.all(np.isfinite(u)) or np.nanmax(np.abs(u)) > 20.0 * AMPLITUDE
