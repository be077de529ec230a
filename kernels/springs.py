"""Edge and bending springs (docs/model.md, *Forces*) and their plasticity (*Growth and plasticity*).

Both springs follow one law: for a pair (i, j) with d = x_i - x_j and l = |d|,
f_i = -K (l - L) / l^2 d and f_j = -f_i. Its energy is K (l - L - L ln(l / L)).
"""

import warp as wp


@wp.func
def spring_force(d: wp.vec3, length: float, rest_length: float, stiffness: float):
    """Force on the first end of a spring [force units]; ``d`` points from the second end to the first."""
    return d * (-stiffness * (length - rest_length) / (length * length))


@wp.func
def relax(rest_length: float, length: float, decay: float):
    """Exact exponential relaxation of a rest length toward the current length.

    ``decay`` is exp(-dt / tau): L <- l + (L - l) exp(-dt / tau).
    """
    return length + (rest_length - length) * decay
