"""The plasticity term (docs/model.md, *Growth and plasticity*): rest lengths relax toward the
current lengths.

Each spring's rest length relaxes exponentially with its relaxation time, tau_ce for the
elastic springs and tau_cb for the bending ones; the exact solution over one step is
L <- l + (L - l) exp(-dt / tau), applied after growth has scaled L (``rest_state.py``
composes the two). ``inf`` turns a spring's plasticity off and leaves it out of the kernels.
"""

import math

import warp as wp


def runs_elastic(model) -> bool:
    """Whether a model relaxes its elastic rest lengths: K_c != 0 and tau_ce finite."""
    return model.elastic_stiffness != 0.0 and model.has_elastic_plasticity


def runs_bending(model) -> bool:
    """Whether a model relaxes its bending rest lengths: K_b != 0 and tau_cb finite."""
    return model.bending_stiffness != 0.0 and model.has_bending_plasticity


def decay(dt: float, tau: float) -> float:
    """exp(-dt / tau) [1], the factor a step of ``dt`` keeps of L - l; 1 for tau = inf."""
    return math.exp(-dt / tau) if math.isfinite(tau) else 1.0


@wp.func
def relax(rest_length: float, length: float, decay: float):
    """Exact exponential relaxation of a rest length toward the current length.

    ``decay`` is exp(-dt / tau): L <- l + (L - l) exp(-dt / tau).
    """
    return length + (rest_length - length) * decay
