"""The elastic term (docs/model.md, *Forces*, paper eq. (1)): one spring per edge.

Edge e = (i, j) is a spring of stiffness K_c (``elastic_stiffness``) and rest length L_e
(``State.rest_length``), following the law of ``springs.py``: force, energy, PSD stiffness
block and stable-rate bound. The step evaluates its force per edge into ``elastic_force[e]``
(the force on i) and gathers it per vertex along ``vertex_edges``. Its rest length grows with
the edge's triangles and relaxes with tau_ce (``rest_state.py``). K_c = 0 leaves the term out
of the kernels.
"""

from typing import Any

import numpy as np
import warp as wp

from . import springs

SWITCHES = ("elastic",)
"""The term's ``StepTerms`` field."""

PARAMS = {"elastic_stiffness": "K_c [force]."}
"""The term's ``WorldParams`` fields."""


def switches(model) -> dict[str, bool]:
    """The term's compile-time switch for a model: on where K_c != 0."""
    return {"elastic": model.elastic_stiffness != 0.0}


def params(model, dt: float) -> dict[str, float]:
    """The term's ``WorldParams`` values for one world's step of ``dt``."""
    return {"elastic_stiffness": model.elastic_stiffness}


@wp.func
def explicit_force(model: Any, p: Any, pairs: Any, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                   a: wp.array(dtype=wp.vec3), i: int):
    """Vertex i's force from its edge springs: the per-edge forces the edge kernel wrote to
    ``pairs.elastic``, gathered in list order (also the implicit step's force and J p gathers)."""
    return springs.gather(model.vertex_edge_start, model.vertex_edges, pairs.elastic, i)


@wp.func
def implicit_force(model: Any, p: Any, pairs: Any, x_pred: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.vec3),
                   h: float, i: int):
    """Vertex i's force from its edge springs at x~ + h a, gathered from ``pairs.elastic``."""
    return springs.gather(model.vertex_edge_start, model.vertex_edges, pairs.elastic, i)


@wp.func
def tangent(model: Any, p: Any, pairs: Any, x_pred: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.vec3), h: float,
            direction: wp.array(dtype=wp.vec3), i: int):
    """Vertex i's part of K p from its edge springs, gathered from the per-edge products ``pairs.elastic``."""
    return springs.gather(model.vertex_edge_start, model.vertex_edges, pairs.elastic, i)


@wp.func
def psd_block(block: wp.mat33, model: Any, p: Any, rest_length: wp.array(dtype=wp.float32),
              bending_rest_length: wp.array(dtype=wp.float32), x_pred: wp.array(dtype=wp.vec3),
              a: wp.array(dtype=wp.vec3), h: float, xi: wp.vec3, i: int):
    """``block`` plus the PSD stiffness blocks of vertex i's edge springs at x~ + h a."""
    return springs.gather_psd_block(
        block, model.vertex_edge_start, model.vertex_edges, model.edges, rest_length, p.elastic_stiffness, x_pred, a, h, xi, i
    )


ENERGY = "elastic"
"""The name of the term's energy (``cortexwarp.stability.energy``)."""
ENERGY_OVER = "edges"
"""The elements its energy is summed over."""


def energy_constant(model) -> float:
    """The energy's constant: K_c."""
    return model.elastic_stiffness


@wp.func
def energy(model: Any, constant: wp.float64, state: Any, e: int):
    """Edge e's spring energy in float64 (``constant`` = K_c) [energy units]."""
    ij = model.edges[e]
    return springs.pair_energy(state.x[ij[0]], state.x[ij[1]], state.rest_length[e], constant)


def stable_rate(model, state, x: np.ndarray):
    """(V,) float64 per-vertex sum of the edge springs' largest stiffness eigenvalues, or None
    without the term (``springs.stable_rates``; ``x`` the float64 positions)."""
    if model.elastic_stiffness == 0.0:
        return None
    rest = state.rest_length.numpy().astype(np.float64)
    return springs.stable_rates(x, model.topology.edges, rest, model.elastic_stiffness, model.num_vertices)
