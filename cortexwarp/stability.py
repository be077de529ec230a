"""Stability of a run: its energy, the explicit step's stable dt and the messages a run prints.

The stability monitor compares the kinetic energy from one output frame to the
next, against a floor set by the springs' energy scale; :func:`energy` evaluates
kinetic and spring energies on the device, one value per vertex and edge, summed
on the host in float64 (repeatable bit for bit).
:func:`estimate_stable_dt` bounds the explicit integrator's stability limit
from the largest stiffness-to-mass ratio, for the warning before a run and the
message when a run fails (:func:`stable_dt_warning`, :func:`instability_message`).

Units: lengths in mm, time in the model's time unit, mass = density * area,
energy = force * mm (stiffnesses K_c, K_b are forces).
"""

from __future__ import annotations

import math
from decimal import Decimal

import numpy as np
import warp as wp

from .kernels.energy import COUNT as ENERGY_COUNT
from .kernels.energy import KERNELS as ENERGY_KERNELS
from .kernels.energy import state_arrays
from .kernels.terms import ALL as TERMS
from .kernels.terms import StepTerms
from .kernels.masses import host_masses
from .kernels.monitor import PARTIALS, SUMS, monitor_partials, monitor_totals
from .model import Model, State

__all__ = [
    "CHECKS",
    "MonitorSums",
    "energy",
    "energy_floor",
    "estimate_stable_dt",
    "instability_message",
    "stable_dt_warning",
]

CHECKS = ("non-finite", "energy", "displacement")
"""Names of the stability monitor's checks, as :attr:`NumericalError.check` carries them."""

_EXPLICIT = "newmark-explicit"
_IMPLICIT = "newmark-implicit"

_FLOOR_FRACTION = 1.0e-3

_CHECK_WHAT = {
    "non-finite": "positions or velocities became NaN or infinite",
    "energy": "the kinetic energy grew faster than its bound",
    "displacement": "a vertex moved farther in one step than its bound",
}


def energy(model: Model, state: State) -> dict:
    """The energies of ``state``, one per term module with an energy, in step order, and their
    sum ``"total"`` [force * mm].

    ``"kinetic"`` (sum of 1/2 m_i |v_i|^2, m_i = density * A_i from the rest areas),
    ``"elastic"`` (sum over edges of K_c (l - L - L ln(l / L))), ``"bending"`` (the same law
    over interior edges with K_b and the bending rest lengths), ``"pressure"`` (-P V, V the
    enclosed volume). A term the model lacks is 0 and not launched (``kernels/energy.py``). A
    non-finite state gives non-finite values.
    """
    d = model.device
    terms = StepTerms.of(model)
    arrays = state_arrays(state)
    out = {}
    with np.errstate(invalid="ignore", over="ignore"):
        for term, kernel in ENERGY_KERNELS.items():
            if not terms.runs(term):
                out[term.ENERGY] = 0.0
                continue
            count = getattr(model, ENERGY_COUNT[term.ENERGY_OVER])
            values = wp.empty(count, dtype=wp.float64, device=d)
            wp.launch(
                kernel,
                dim=count,
                inputs=[model.arrays, term.energy_constant(model), arrays],
                outputs=[values],
                device=d,
            )
            out[term.ENERGY] = float(np.sum(values.numpy()))
        out["total"] = sum(out.values())
    return out


def energy_floor(model: Model, state: State) -> float:
    """The energy scale under which the monitor does not judge growth [force * mm].

    1e-3 * (K_c * sum_e L_e + K_b * sum over interior edges of B_e), with the
    current rest lengths of ``state``.

    Why this value: a spring of stiffness K and rest length L at strain
    s = (l - L) / L holds K L (s - ln(1 + s)), about K L s^2 / 2; that equals
    1e-3 K L at s = +4.5 % (or -4.4 %). The floor is therefore the energy of the
    whole mesh with every spring strained about 4.5 %. A run starts from rest
    with zero energy, so early on the energy grows from nothing by arbitrarily
    large factors while the surface barely moves; comparing growth against at
    least this floor judges only energies that correspond to a visibly deformed
    mesh, and a blow-up, which grows without bound, still crosses it within a few
    frames.
    """
    t = model.topology
    rest = state.rest_length.numpy().astype(np.float64)
    bend = state.bending_rest_length.numpy().astype(np.float64)
    interior = t.flaps[:, 0] >= 0
    return _floor(model.elastic_stiffness, model.bending_stiffness, float(np.sum(rest)), float(np.sum(bend[interior])))


def _floor(elastic_stiffness: float, bending_stiffness: float, rest_sum: float, bending_rest_sum: float) -> float:
    """:func:`energy_floor` from the sums of the rest lengths and of the interior bending rest lengths."""
    return _FLOOR_FRACTION * (elastic_stiffness * rest_sum + bending_stiffness * bending_rest_sum)


class MonitorSums:
    """What the stability monitor sums over each world of a state, in two launches and one
    download, whatever the number of worlds: each world's kinetic energy and its
    :func:`energy_floor`. The additions run in an order fixed by the world's own vertices and
    edges, so a world gives the same bits alone and in a batch.

    Args:
        arrays: the model's :class:`~cortexwarp.kernels.worlds.ModelArrays` (a batch's: global indices).
        vertex_start, edge_start: (B + 1,) prefix sums of the worlds' vertex and edge counts.
        models: the B worlds' :class:`~cortexwarp.model.Model` (their density and stiffnesses).
        device: the Warp device.
    """

    def __init__(self, arrays, vertex_start, edge_start, models, device):
        B = len(models)
        self._arrays = arrays
        self._vertex_start = wp.array(np.asarray(vertex_start, dtype=np.int32), dtype=wp.int32, device=device)
        self._edge_start = wp.array(np.asarray(edge_start, dtype=np.int32), dtype=wp.int32, device=device)
        self._density = wp.array([float(m.density) for m in models], dtype=wp.float64, device=device)
        self._stiffness = [(float(m.elastic_stiffness), float(m.bending_stiffness)) for m in models]
        self._partial = wp.zeros((B * int(PARTIALS), SUMS), dtype=wp.float64, device=device)
        self._total = wp.zeros((B, SUMS), dtype=wp.float64, device=device)
        self._device = device

    @classmethod
    def alone(cls, model: Model) -> "MonitorSums":
        """The sums of one scene's model."""
        return cls(model.arrays, [0, model.num_vertices], [0, model.num_edges], [model], model.device)

    def __call__(self, state: State) -> tuple[np.ndarray, np.ndarray]:
        """((B,) kinetic energies, (B,) energy floors) of ``state`` [force * mm] (a host synchronisation)."""
        B = len(self._stiffness)
        wp.launch(
            monitor_partials, dim=B * int(PARTIALS),
            inputs=[self._arrays, self._vertex_start, self._edge_start, self._density, state_arrays(state)],
            outputs=[self._partial], device=self._device,
        )
        wp.launch(monitor_totals, dim=B, inputs=[self._partial], outputs=[self._total], device=self._device)
        total = self._total.numpy()
        floors = np.array([_floor(kc, kb, total[w, 1], total[w, 2]) for w, (kc, kb) in enumerate(self._stiffness)])
        return total[:, 0].copy(), floors


def estimate_stable_dt(model: Model, state: State, *, gamma: float = 0.5) -> float:
    """A lower bound of the explicit Newmark stability limit at ``state`` [time].

    Explicit Newmark (beta = 0) is stable for omega_max dt <= sqrt(2 / gamma)
    (2 / omega_max for the default central difference, gamma = 1/2; mass-proportional
    damping does not lower this limit), omega_max^2 being the largest eigenvalue of
    M^-1 K for the spring Hessian K linearised at the current positions.

    Spring stiffness: for a spring with d = x_i - x_j, l = |d|, n = d / l, the force
    f = -K (l - L) / l^2 d has the Jacobian -df/dd = H with

        H = K [ (l - L) / l^2 (I - n n^T) + L / l^2 n n^T ],

    from d/dl ((l - L) / l^2) = (2 L - l) / l^3 and dl/dd = n: the axial eigenvalue
    is K L / l^2 (the stretch stiffness, K / L at rest) and the two transverse ones
    K (l - L) / l^2 (the geometric stiffness, negative under compression). Projected
    onto the positive semi-definite cone, its largest eigenvalue is
    k_e = K max(L / l^2, (l - L) / l^2) = K max(L, l - L) / l^2. The pair's 6 x 6
    block is [[H, -H], [-H, H]].

    Bound: the projection only adds positive semi-definite terms, so it does not
    lower the largest eigenvalue. Block Gershgorin on M^-1 K (M = diag(m_i I),
    m_i = density * A_i from the rest areas): the diagonal block of vertex i has
    largest eigenvalue at most sum_e k_e / m_i and its off-diagonal blocks norms
    k_e / m_i, so omega_max^2 <= max_i 2 sum_{e at i} k_e / m_i. The springs are the
    elastic edges (K_c, L_e) and the bending flaps (K_b, B_e): each term module
    (``kernels/terms.py``, ``ALL``) with a ``stable_rate`` adds its per-vertex sum
    (``kernels/springs.py``, ``stable_rates``; masses from ``kernels/masses.py``). Returned:
    sqrt(2 / gamma) / sqrt(that bound). For an equilateral triangle at rest the
    bound is 4 K / (L m) against the exact 3 K / (L m), and it stays within a small
    factor of omega_max on regular meshes.

    Returns ``inf`` when no spring acts (both stiffnesses 0) and NaN for a
    non-finite state. Vectorised NumPy on host copies of the state.

    Args:
        model: the :class:`~cortexwarp.model.Model`.
        state: positions and rest state to linearise at.
        gamma: Newmark gamma of the explicit integrator, in [1/2, 1].
    """
    if not 0.5 <= gamma <= 1.0:
        raise ValueError(f"gamma {gamma!r}: valid: 0.5 <= gamma <= 1")
    V = model.num_vertices
    x = state.x.numpy().astype(np.float64)
    mass = host_masses(model.topology.faces, state.rest_area.numpy(), model.density, V)
    rate = np.zeros(V)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for term in TERMS:
            term_rate = term.stable_rate(model, state, x) if hasattr(term, "stable_rate") else None
            if term_rate is not None:
                rate += term_rate
        ratio = 2.0 * rate / mass
        if not np.all(np.isfinite(x)) or np.any(np.isnan(ratio)):
            return math.nan
        omega2 = float(np.max(ratio)) if V else 0.0
    if omega2 == 0.0:
        return math.inf
    return math.sqrt(2.0 / gamma) / math.sqrt(omega2)


def _round_down(value: float) -> str:
    # ``value`` rounded down to 2 significant digits, as plain decimal text.
    exponent = math.floor(math.log10(value)) - 1
    digits = math.floor(value / 10.0**exponent * (1.0 + 1e-12))
    return format(Decimal(digits).scaleb(exponent).normalize(), "f")


def _smaller_dt(dt: float, stable_dt: float, integrator: str) -> str:
    # The dt to suggest: half the estimate for the explicit integrator, never above half the current dt.
    target = 0.5 * dt
    if integrator == _EXPLICIT and math.isfinite(stable_dt) and stable_dt > 0.0:
        target = min(target, 0.5 * stable_dt)
    return _round_down(target)


def _options(dt: float, stable_dt: float, integrator: str, adaptive: bool) -> str:
    parts = [f"a smaller dt (-o solver.dt={_smaller_dt(dt, stable_dt, integrator)})"]
    if integrator == _EXPLICIT:
        parts.append(f"the implicit integrator (-o solver.integrator={_IMPLICIT})")
    if not adaptive:
        parts.append("adaptive sub-stepping (-o solver.adaptive=true)")
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " or " + parts[-1]


def _check_integrator(integrator: str) -> None:
    if integrator not in (_EXPLICIT, _IMPLICIT):
        raise ValueError(f"integrator {integrator!r}: valid: {_EXPLICIT}, {_IMPLICIT}")


def _stable_dt_text(stable_dt: float) -> str:
    if math.isnan(stable_dt):
        return "the stable dt of the explicit integrator could not be estimated (non-finite state)"
    if math.isinf(stable_dt):
        return "the explicit integrator has no stable-dt limit here (no spring acts)"
    return (
        f"the estimated stable dt of the explicit integrator is {stable_dt:.3g} "
        "(from the largest stiffness-to-mass ratio)"
    )


def instability_message(
    *,
    check: str,
    step: int,
    frame: int | None,
    dt: float,
    stable_dt: float,
    integrator: str,
    detail: str,
    adaptive: bool = False,
) -> str:
    """The one-paragraph (single-line) message of a run stopped by the stability monitor.

    Args:
        check: which check fired, one of :data:`CHECKS`.
        step: the first bad step (1-based).
        frame: the output frame that step belongs to; None outside a run.
        dt: the run's time step [time].
        stable_dt: :func:`estimate_stable_dt` at the last good state [time].
        integrator: "newmark-explicit" or "newmark-implicit".
        detail: the measured quantity against its bound, e.g. "energy grew 35.2x in
            one frame, bound 10x" or "0.61 mm in one step, bound 0.25 mm".
        adaptive: the run had adaptive sub-stepping on.

    Names the frame and step, the check and its detail, the explicit integrator's
    estimated stable dt, and the options: a smaller dt (half the estimate, rounded
    down to 2 significant digits, for the explicit integrator; half the current dt
    for the implicit one), the implicit integrator (for explicit runs) and adaptive
    sub-stepping (unless ``adaptive``: the run already had it, down to its finest sub-step).
    """
    if check not in CHECKS:
        raise ValueError(f"check {check!r}: valid: {', '.join(CHECKS)}")
    _check_integrator(integrator)
    where = f"frame {frame}, step {step}" if frame is not None else f"step {step}"
    detail = " ".join(str(detail).split())
    message = (
        f"numerical instability at {where}: the {check} check fired, {_CHECK_WHAT[check]}"
        + (f" ({detail})" if detail else "")
        + f"; {integrator} with dt = {dt:g}, and {_stable_dt_text(stable_dt)}. "
        + f"Options: {_options(dt, stable_dt, integrator, adaptive)}."
    )
    return message


def stable_dt_warning(dt: float, stable_dt: float, integrator: str) -> str | None:
    """The warning before an explicit run whose dt exceeds the estimated stable dt (one line, no prefix).

    None for the implicit integrator, when dt <= ``stable_dt`` and when the
    estimate is not finite.
    """
    _check_integrator(integrator)
    if integrator != _EXPLICIT or not math.isfinite(stable_dt) or not dt > stable_dt:
        return None
    return (
        f"dt = {dt:g} exceeds the estimated stable dt of the explicit integrator, {stable_dt:.3g} "
        "(from the largest stiffness-to-mass ratio); the run will likely become unstable. "
        f"Options: {_options(dt, stable_dt, integrator, False)}."
    )
