"""The damping term (docs/model.md, *Forces*): mass-proportional damping, force -c m_i v_i.

c [1 / time] is ``damping``; 0 leaves the term out of the kernels. In the explicit step
(beta = 0) the damping force is taken at v_{n+1} = v~ + gamma dt a, which gives
a = (F / m - c v~) / (1 + gamma dt c) in closed form. In the implicit step it adds
c m (v~ + gamma dt a) to the Newton residual and (1 + c gamma dt) M to its tangent.
Mass-proportional damping does not lower the explicit step's stability limit, so the term has
no stable-rate bound.
"""

from typing import Any

import warp as wp

SWITCHES = ("damping",)
"""The term's ``StepTerms`` field."""

PARAMS = {"damping": "c [1 / time]."}
"""The term's ``WorldParams`` fields."""


def switches(model) -> dict[str, bool]:
    """The term's compile-time switch for a model: on where c != 0."""
    return {"damping": model.damping != 0.0}


def params(model, dt: float) -> dict[str, float]:
    """The term's ``WorldParams`` values for one world's step of ``dt``."""
    return {"damping": model.damping}


@wp.func
def damped_acceleration(force: wp.vec3, mass: float, v_pred: wp.vec3, damping: float, dt: float, gamma: float):
    """Explicit Newmark with mass-proportional damping: a = (F / m - c v~) / (1 + gamma dt c)."""
    return (force / mass - damping * v_pred) / (1.0 + gamma * dt * damping)


@wp.func
def explicit_acceleration(p: Any, force: wp.vec3, mass: float, v_pred: wp.vec3, a: wp.vec3):
    """The explicit step's a_{n+1} with damping (``a``, F / m undamped, is replaced), in the vertex kernel."""
    return damped_acceleration(force, mass, v_pred, p.damping, p.dt, p.gamma)


@wp.func
def residual(damping: float, mass: float, v_pred: wp.vec3, gamma_dt: float, a: wp.vec3):
    """The term's part of the implicit residual, c m (v~ + gamma dt a) [force units]."""
    return (damping * mass) * (v_pred + gamma_dt * a)


@wp.func
def implicit_residual(p: Any, gamma_dt: float, mass: float, v_pred: wp.vec3, a: wp.vec3):
    """:func:`residual` with the world's c, in the implicit residual kernel."""
    return residual(p.damping, mass, v_pred, gamma_dt, a)


@wp.func
def tangent_mass_scale(damping: float, gamma_dt: float):
    """The factor 1 + c gamma dt of the mass in the implicit tangent's diagonal block."""
    return 1.0 + damping * gamma_dt


@wp.func
def mass_scale(p: Any, gamma_dt: float):
    """:func:`tangent_mass_scale` with the world's c, in the implicit residual kernel's block."""
    return tangent_mass_scale(p.damping, gamma_dt)


def host_mass_scale(model, gamma_dt: float) -> float:
    """:func:`mass_scale`, 1 + c gamma dt, in float64 on the host: the implicit tangent's mass
    factor in J p (``NewtonParams.mass_scale``)."""
    return 1.0 + model.damping * gamma_dt
