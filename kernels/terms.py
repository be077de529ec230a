"""The step as a list of terms: the term modules each integrator runs, in step order, and what
the step derives from them (docs/architecture.md).

A term module holds everything about its term and declares it through one small interface:

- ``SWITCHES`` and ``switches(model)``: its compile-time switches, fields of :class:`StepTerms`
  (a term a model lacks is left out of the compiled kernels); each switch has a bit
  (:data:`BIT`) by which a batch of worlds that differ on it skips it per world at run time.
- ``PARAMS`` and ``params(model, dt)``: its per-world scalars, fields of
  :class:`~cortexwarp.kernels.worlds.WorldParams`, and their values for a step of ``dt``.
- the ``wp.func`` roles it has, each of one signature, called by the integrators' kernels for
  every term of their list that has the role and that the step runs
  (``for k in range(wp.static(len(roles)))``, unrolled at compile time):

  ``explicit_force(model, p, pairs, x, v, a, i) -> vec3``
      vertex i's force at the predicted positions x~ (explicit vertex kernel);
  ``explicit_acceleration(p, force, mass, v_pred, a) -> vec3``
      a_{n+1} from the summed force (explicit vertex kernel; ``a`` is the value so far);
  ``implicit_force(model, p, pairs, x_pred, a, h, i) -> vec3``
      vertex i's force at x~ + h a (implicit residual kernel);
  ``psd_block(block, model, p, rest_length, bending_rest_length, x_pred, a, h, xi, i) -> mat33``
      ``block`` plus the term's PSD diagonal stiffness block (block-Jacobi preconditioner);
  ``implicit_residual(p, gamma_dt, mass, v_pred, a) -> vec3``
      an inertial part of the residual; ``mass_scale(p, gamma_dt) -> float`` its factor of the
      mass in the diagonal block, with ``host_mass_scale(model, gamma_dt)`` the same in float64
      for J p (the solver's ``NewtonParams.mass_scale``);
  ``tangent(model, p, pairs, x_pred, a, h, direction, i) -> vec3``
      vertex i's part of K u, u the CG direction (implicit tangent kernel; ``direction`` holds
      u only where a term of the step sets ``DIRECTIONS``, its tangent reading other vertices').

  ``model`` is the :class:`~cortexwarp.kernels.worlds.ModelArrays`, ``p`` the world's
  ``WorldParams``, ``pairs`` the per-edge spring values of the step
  (:class:`~cortexwarp.kernels.worlds.PairForces`: forces, or H (p_i - p_j) in the tangent).
- where the term has an energy, ``ENERGY``, ``ENERGY_OVER``, ``energy_constant(model)`` and
  the ``energy`` ``wp.func`` (``kernels/energy.py`` says their signature);
  ``stable_rate(model, state, x)`` where the term adds stiffness (``cortexwarp/stability.py``).

The springs' per-edge values are evaluated in the integrators' edge kernels, fused with the
rest-state update (``kernels/rest_state.py``) that growth and plasticity make; their modules
gather them per vertex through the roles above.
"""

import collections
import functools

from . import bending, damping, elastic, growth, masses, newmark, plasticity, pressure

EXPLICIT = (newmark, masses, elastic, bending, growth, plasticity, damping, pressure)
"""The explicit step's terms (``kernels/explicit.py``). Each role is summed in this order (the
vertex force: the edge springs', the flap springs', the pressure's), so a run repeats bit for
bit; growth and plasticity act in the rest-state update, damping in the corrector."""

IMPLICIT = (newmark, masses, elastic, bending, growth, plasticity, damping, pressure)
"""The implicit step's terms (``kernels/implicit.py``), in the same order. A model with a term
not in it cannot be stepped implicitly."""

ADJOINT = (newmark, masses, elastic, bending, growth, plasticity, damping)
"""The differentiable explicit step's terms (``kernels/adjoint.py``, ``cw.grad``), which calls
their forward functions in kernels Warp can differentiate; ``cw.grad`` refuses a scene with a
term not in it (the pressure)."""

ALL = tuple(dict.fromkeys(EXPLICIT + IMPLICIT + ADJOINT))
"""Every term module, once, in step order."""

SWITCHES = tuple(name for term in ALL for name in term.SWITCHES)
"""Every term switch, in step order: the fields of :class:`StepTerms`."""

BIT = {name: 1 << k for k, name in enumerate(SWITCHES)}
"""The world term bit of each switch (``WorldParams.terms``)."""

REST_LENGTH_CHANGES = 1 << len(SWITCHES)
"""Term bit: the elastic rest lengths change (edge springs with growth or plasticity)."""
BENDING_REST_LENGTH_CHANGES = 2 << len(SWITCHES)
"""Term bit: the bending rest lengths change (bending springs with growth or plasticity)."""


def _bit(term) -> int:
    """The bit of the switch that turns the term's roles on (its first); 0 for a term every step has."""
    return BIT[term.SWITCHES[0]] if term.SWITCHES else 0


class StepTerms(collections.namedtuple("StepTerms", SWITCHES + ("mixed",), defaults=(0,))):
    """Which physics terms the step is compiled with: in a batch, those any world has. One
    bool field per switch of :data:`SWITCHES`.

    ``mixed``: bit set (:data:`BIT`) of the terms the batch's worlds differ on; a world
    without such a term skips it at run time.
    """

    __slots__ = ()

    def names(self) -> tuple[str, ...]:
        """The terms the step runs, in step order."""
        return ("predict",) + tuple(name for name in SWITCHES if getattr(self, name))

    def bits(self) -> int:
        """The terms as a bit set (:data:`BIT`, and the rest-length bits)."""
        on = sum(BIT[name] for name in SWITCHES if getattr(self, name))
        return (
            on
            + (REST_LENGTH_CHANGES if self.rest_length_changes else 0)
            + (BENDING_REST_LENGTH_CHANGES if self.bending_rest_length_changes else 0)
        )

    def runs(self, term) -> bool:
        """Whether the step runs ``term``'s roles (its first switch is on; a term without switches always)."""
        return not term.SWITCHES or getattr(self, term.SWITCHES[0])

    def missing(self, terms) -> tuple[str, ...]:
        """The switches that are on but belong to no module of the term list ``terms``."""
        have = {name for term in terms for name in term.SWITCHES}
        return tuple(name for name in SWITCHES if getattr(self, name) and name not in have)

    @staticmethod
    def of(model) -> "StepTerms":
        """The terms one world's model runs: those whose constants do not make them vanish, as
        each term module says (its ``switches``)."""
        on = {}
        for term in ALL:
            on.update(term.switches(model))
        return StepTerms(**on)

    @staticmethod
    def union(worlds: "list[StepTerms]") -> "StepTerms":
        """The terms of a batch: each one any world has, and ``mixed`` where they differ."""
        bits = [t.bits() for t in worlds]
        anyof = functools.reduce(lambda x, y: x | y, bits, 0)
        allof = functools.reduce(lambda x, y: x & y, bits, anyof)
        return StepTerms(*(any(getattr(t, name) for t in worlds) for name in SWITCHES), mixed=anyof & ~allof)

    @property
    def rest_length_changes(self) -> bool:
        return self.elastic and (self.growth or self.elastic_plasticity)

    @property
    def bending_rest_length_changes(self) -> bool:
        return self.bending and (self.growth or self.bending_plasticity)


def roles(terms, role: str, step: StepTerms) -> tuple[tuple, tuple[int, ...]]:
    """(functions, bits): the ``role`` functions of the terms of the list ``terms`` that have the
    role and that ``step`` runs, in list order, with each term's bit (for ``world_has``).

    Raises ValueError where ``step`` has a term the list lacks: the integrator cannot step it."""
    missing = step.missing(terms)
    if missing:
        raise ValueError(f"this integrator's term list has no {', '.join(missing)}")
    on = [term for term in terms if hasattr(term, role) and step.runs(term)]
    return tuple(getattr(term, role) for term in on), tuple(_bit(term) for term in on)
