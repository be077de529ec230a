"""The bending term (docs/model.md, *Forces*, paper eq. (3)): one spring per flap.

The flap of an interior edge e is the pair (p, q) of the vertices opposite e in its two
triangles (``flaps[e]``; (-1, -1) on a boundary edge, which has none). It is a spring of
stiffness K_b (``bending_stiffness``) and rest length B_e (``State.bending_rest_length``),
following the law of ``springs.py``: force, energy, PSD stiffness block and stable-rate bound.
The step evaluates its force per edge into ``bending_force[e]`` (the force on p) and gathers
it per vertex along ``vertex_flaps``. Its rest length grows with the edge's triangles and
relaxes with tau_cb (``rest_state.py``). K_b = 0 leaves the term out of the kernels.
"""

from typing import Any

import numpy as np
import warp as wp

from . import springs

SWITCHES = ("bending",)
"""The term's ``StepTerms`` field."""

PARAMS = {"bending_stiffness": "K_b [force]."}
"""The term's ``WorldParams`` fields."""


def switches(model) -> dict[str, bool]:
    """The term's compile-time switch for a model: on where K_b != 0."""
    return {"bending": model.bending_stiffness != 0.0}


def params(model, dt: float) -> dict[str, float]:
    """The term's ``WorldParams`` values for one world's step of ``dt``."""
    return {"bending_stiffness": model.bending_stiffness}


@wp.func
def explicit_force(model: Any, p: Any, pairs: Any, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                   a: wp.array(dtype=wp.vec3), i: int):
    """Vertex i's force from its flap springs: the per-edge forces the edge kernel wrote to
    ``pairs.bending``, gathered in list order."""
    return springs.gather(model.vertex_flap_start, model.vertex_flaps, pairs.bending, i)


@wp.func
def implicit_force(model: Any, p: Any, pairs: Any, x_pred: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.vec3),
                   h: float, i: int):
    """Vertex i's force from its flap springs at x~ + h a, gathered from ``pairs.bending``."""
    return springs.gather(model.vertex_flap_start, model.vertex_flaps, pairs.bending, i)


@wp.func
def tangent(model: Any, p: Any, pairs: Any, x_pred: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.vec3), h: float,
            direction: wp.array(dtype=wp.vec3), i: int):
    """Vertex i's part of K p from its flap springs, gathered from the per-edge products ``pairs.bending``."""
    return springs.gather(model.vertex_flap_start, model.vertex_flaps, pairs.bending, i)


@wp.func
def psd_block(block: wp.mat33, model: Any, p: Any, rest_length: wp.array(dtype=wp.float32),
              bending_rest_length: wp.array(dtype=wp.float32), x_pred: wp.array(dtype=wp.vec3),
              a: wp.array(dtype=wp.vec3), h: float, xi: wp.vec3, i: int):
    """``block`` plus the PSD stiffness blocks of vertex i's flap springs at x~ + h a."""
    return springs.gather_psd_block(
        block, model.vertex_flap_start, model.vertex_flaps, model.flaps, bending_rest_length, p.bending_stiffness,
        x_pred, a, h, xi, i,
    )


ENERGY = "bending"
"""The name of the term's energy (``cortexwarp.stability.energy``)."""
ENERGY_OVER = "edges"
"""The elements its energy is summed over."""


def energy_constant(model) -> float:
    """The energy's constant: K_b."""
    return model.bending_stiffness


@wp.func
def energy(model: Any, constant: wp.float64, state: Any, e: int):
    """Edge e's flap spring energy in float64 (``constant`` = K_b) [energy units]; 0 on a boundary edge."""
    pq = model.flaps[e]
    if pq[0] >= 0:
        return springs.pair_energy(state.x[pq[0]], state.x[pq[1]], state.bending_rest_length[e], constant)
    return wp.float64(0.0)


def stable_rate(model, state, x: np.ndarray):
    """(V,) float64 per-vertex sum of the flap springs' largest stiffness eigenvalues, or None
    without the term (``springs.stable_rates``; ``x`` the float64 positions)."""
    if model.bending_stiffness == 0.0:
        return None
    interior = model.topology.flaps[:, 0] >= 0
    bend = state.bending_rest_length.numpy().astype(np.float64)[interior]
    return springs.stable_rates(x, model.topology.flaps[interior], bend, model.bending_stiffness, model.num_vertices)
