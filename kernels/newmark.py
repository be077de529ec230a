"""The Newmark predictor and corrector (docs/model.md, *The step*).

A step from n to n+1 predicts x~ = x_n + dt v_n + dt^2 (1/2 - beta) a_n and
v~ = v_n + dt (1 - gamma) a_n, finds a_{n+1} (explicitly with beta = 0, where x_{n+1} = x~;
by Newton's method otherwise), and corrects x_{n+1} = x~ + beta dt^2 a_{n+1},
v_{n+1} = v~ + gamma dt a_{n+1}. The integrators (``explicit.py``, ``implicit.py``,
``adjoint.py``) call these functions.
"""

import warp as wp


SWITCHES = ()
"""None: every step predicts and corrects."""

PARAMS = {}
"""None of its own: dt and gamma are every step's (``WorldParams``)."""


def switches(model) -> dict[str, bool]:
    """The term's compile-time switches for a model: none, every step predicts and corrects."""
    return {}


def params(model, dt: float) -> dict[str, float]:
    """The term's ``WorldParams`` values: none of its own."""
    return {}


@wp.func
def predict_position(x: wp.vec3, v: wp.vec3, a: wp.vec3, dt: float, beta: float):
    """x~ = x_n + dt v_n + dt^2 (1/2 - beta) a_n  [mm]."""
    return x + dt * v + (dt * dt * (0.5 - beta)) * a


@wp.func
def predict_velocity(v: wp.vec3, a: wp.vec3, dt: float, gamma: float):
    """v~ = v_n + dt (1 - gamma) a_n  [mm / time]."""
    return v + (dt * (1.0 - gamma)) * a


@wp.func
def corrected_velocity(v_pred: wp.vec3, a: wp.vec3, dt: float, gamma: float):
    """v_{n+1} = v~ + gamma dt a_{n+1}  [mm / time]."""
    return v_pred + (gamma * dt) * a
