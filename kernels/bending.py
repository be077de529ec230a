"""The bending term (docs/model.md, *Forces*, paper eq. (3)): one spring per flap.

The flap of an interior edge e is the pair (p, q) of the vertices opposite e in its two
triangles (``flaps[e]``; (-1, -1) on a boundary edge, which has none). It is a spring of
stiffness K_b (``bending_stiffness``) and rest length B_e (``State.bending_rest_length``),
following the law of ``springs.py``: force, energy, PSD stiffness block and stable-rate bound.
The step evaluates its force per edge into ``bending_force[e]`` (the force on p) and gathers
it per vertex along ``vertex_flaps``. Its rest length grows with the edge's triangles and
relaxes with tau_cb (``rest_state.py``). K_b = 0 leaves the term out of the kernels.
"""

import numpy as np
import warp as wp

from . import springs


def switches(model) -> dict[str, bool]:
    """The term's compile-time switch for a model (a ``StepTerms`` field): on where K_b != 0."""
    return {"bending": model.bending_stiffness != 0.0}


@wp.func
def energy(
    flaps: wp.array(dtype=wp.vec2i),
    x: wp.array(dtype=wp.vec3),
    bending_rest_length: wp.array(dtype=wp.float32),
    stiffness: wp.float64,
    e: int,
):
    """Edge e's flap spring energy in float64 [energy units]; 0 on a boundary edge."""
    pq = flaps[e]
    if pq[0] >= 0:
        return springs.pair_energy(x[pq[0]], x[pq[1]], bending_rest_length[e], stiffness)
    return wp.float64(0.0)


def stable_rate(model, state, x: np.ndarray):
    """(V,) float64 per-vertex sum of the flap springs' largest stiffness eigenvalues, or None
    without the term (``springs.stable_rates``; ``x`` the float64 positions)."""
    if model.bending_stiffness == 0.0:
        return None
    interior = model.topology.flaps[:, 0] >= 0
    bend = state.bending_rest_length.numpy().astype(np.float64)[interior]
    return springs.stable_rates(x, model.topology.flaps[interior], bend, model.bending_stiffness, model.num_vertices)
