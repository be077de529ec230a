"""The elastic term (docs/model.md, *Forces*, paper eq. (1)): one spring per edge.

Edge e = (i, j) is a spring of stiffness K_c (``elastic_stiffness``) and rest length L_e
(``State.rest_length``), following the law of ``springs.py``: force, energy, PSD stiffness
block and stable-rate bound. The step evaluates its force per edge into ``elastic_force[e]``
(the force on i) and gathers it per vertex along ``vertex_edges``. Its rest length grows with
the edge's triangles and relaxes with tau_ce (``rest_state.py``). K_c = 0 leaves the term out
of the kernels.
"""

import numpy as np
import warp as wp

from . import springs


def switches(model) -> dict[str, bool]:
    """The term's compile-time switch for a model (a ``StepTerms`` field): on where K_c != 0."""
    return {"elastic": model.elastic_stiffness != 0.0}


@wp.func
def energy(
    edges: wp.array(dtype=wp.vec2i),
    x: wp.array(dtype=wp.vec3),
    rest_length: wp.array(dtype=wp.float32),
    stiffness: wp.float64,
    e: int,
):
    """Edge e's spring energy in float64 [energy units]."""
    ij = edges[e]
    return springs.pair_energy(x[ij[0]], x[ij[1]], rest_length[e], stiffness)


def stable_rate(model, state, x: np.ndarray):
    """(V,) float64 per-vertex sum of the edge springs' largest stiffness eigenvalues, or None
    without the term (``springs.stable_rates``; ``x`` the float64 positions)."""
    if model.elastic_stiffness == 0.0:
        return None
    rest = state.rest_length.numpy().astype(np.float64)
    return springs.stable_rates(x, model.topology.edges, rest, model.elastic_stiffness, model.num_vertices)
