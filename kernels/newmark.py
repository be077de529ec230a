"""Newmark time integration (docs/model.md, *The step*).

The predictor and the explicit corrector as Warp functions; the fused step
kernels in :mod:`cortexwarp.kernels.explicit` call them.
"""

import warp as wp


@wp.func
def predict_position(x: wp.vec3, v: wp.vec3, a: wp.vec3, dt: float, beta: float):
    """x~ = x_n + dt v_n + dt^2 (1/2 - beta) a_n  [mm]."""
    return x + dt * v + (dt * dt * (0.5 - beta)) * a


@wp.func
def predict_velocity(v: wp.vec3, a: wp.vec3, dt: float, gamma: float):
    """v~ = v_n + dt (1 - gamma) a_n  [mm / time]."""
    return v + (dt * (1.0 - gamma)) * a


@wp.func
def damped_acceleration(force: wp.vec3, mass: float, v_pred: wp.vec3, damping: float, dt: float, gamma: float):
    """Explicit Newmark with mass-proportional damping: a = (F / m - c v~) / (1 + gamma dt c)."""
    return (force / mass - damping * v_pred) / (1.0 + gamma * dt * damping)
