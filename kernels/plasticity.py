"""The plasticity term (docs/model.md, *Growth and plasticity*): rest lengths relax toward the
current lengths.

Each spring's rest length relaxes exponentially with its relaxation time, tau_ce for the
elastic springs and tau_cb for the bending ones; the exact solution over one step is
L <- l + (L - l) exp(-dt / tau), applied after growth has scaled L (``rest_state.py``
composes the two). ``inf`` turns a spring's plasticity off and leaves it out of the kernels.
"""

import math

import warp as wp


SWITCHES = ("elastic_plasticity", "bending_plasticity")
"""The term's ``StepTerms`` fields."""

PARAMS = {
    "elastic_decay": "exp(-dt / tau_ce) [1]; 1 without elastic plasticity.",
    "bending_decay": "exp(-dt / tau_cb) [1]; 1 without bending plasticity.",
}
"""The term's ``WorldParams`` fields."""


def switches(model) -> dict[str, bool]:
    """The term's compile-time switches for a model: the elastic rest lengths relax where
    K_c != 0 and tau_ce is finite, the bending ones where K_b != 0 and tau_cb is finite."""
    return {
        "elastic_plasticity": model.elastic_stiffness != 0.0 and model.has_elastic_plasticity,
        "bending_plasticity": model.bending_stiffness != 0.0 and model.has_bending_plasticity,
    }


def params(model, dt: float) -> dict[str, float]:
    """The term's ``WorldParams`` values for one world's step of ``dt``: the decays."""
    return {
        "elastic_decay": decay(dt, model.elastic_relaxation_time),
        "bending_decay": decay(dt, model.bending_relaxation_time),
    }


def decay(dt: float, tau: float) -> float:
    """exp(-dt / tau) [1], the factor a step of ``dt`` keeps of L - l; 1 for tau = inf."""
    return math.exp(-dt / tau) if math.isfinite(tau) else 1.0


@wp.func
def relax(rest_length: float, length: float, decay: float):
    """Exact exponential relaxation of a rest length toward the current length.

    ``decay`` is exp(-dt / tau): L <- l + (L - l) exp(-dt / tau).
    """
    return length + (rest_length - length) * decay
