"""Per-element energies of a state, for the stability monitor.

Every value is computed in float64 from the float32 state and written to its
own slot (one thread per vertex or edge, no atomics); the sums are taken on the
host, so the totals are repeatable bit for bit on every device.

Spring energy (docs/model.md, *Forces*; both springs follow one law): for a pair with
current length l and rest length L, E = K (l - L - L ln(l / L)), whose negative
gradient is the force f = -K (l - L) / l^2 d. Written with the strain
s = (l - L) / L as E = K L (s - ln(1 + s)); for |s| < 1e-3 the difference is
taken from its series, s^2/2 - s^3/3 + ... - s^7/7, so that a spring near rest
(E ~ K L s^2 / 2) does not lose its digits to cancellation. A spring of
stiffness 0 has energy 0 whatever its length.
"""

import warp as wp


@wp.func
def strain_energy(s: wp.float64):
    """s - ln(1 + s) [dimensionless] for s > -1, to a relative error below 1e-12."""
    if wp.abs(s) < wp.float64(1.0e-3):
        c = wp.float64(1.0) / wp.float64(6.0) - s / wp.float64(7.0)
        c = wp.float64(0.2) - s * c
        c = wp.float64(0.25) - s * c
        c = wp.float64(1.0) / wp.float64(3.0) - s * c
        return s * s * (wp.float64(0.5) - s * c)
    return s - wp.log(wp.float64(1.0) + s)


@wp.func
def pair_energy(xi: wp.vec3, xj: wp.vec3, rest_length: wp.float32, stiffness: wp.float64):
    """Energy K (l - L - L ln(l / L)) of the spring between xi and xj [energy units]."""
    if stiffness == wp.float64(0.0):
        return wp.float64(0.0)
    d = wp.vec3d(xi) - wp.vec3d(xj)
    length = wp.length(d)
    rest = wp.float64(rest_length)
    return stiffness * rest * strain_energy((length - rest) / rest)


@wp.kernel(enable_backward=False)
def vertex_kinetic_energy(
    # Model:
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    density: wp.float64,
    # State in:
    v: wp.array(dtype=wp.vec3),
    rest_area: wp.array(dtype=wp.float32),
    # Out:
    kinetic: wp.array(dtype=wp.float64),
):
    """kinetic[i] = 1/2 m_i |v_i|^2 with m_i = density * (sum of the vertex's triangles' rest areas) / 3."""
    i = wp.tid()
    area = wp.float64(0.0)
    for k in range(vertex_triangle_start[i], vertex_triangle_start[i + 1]):
        area += wp.float64(rest_area[vertex_triangles[k] // 3])
    vi = wp.vec3d(v[i])
    kinetic[i] = wp.float64(0.5) * (density * area / wp.float64(3.0)) * wp.dot(vi, vi)


@wp.kernel(enable_backward=False)
def edge_spring_energy(
    # Model:
    edges: wp.array(dtype=wp.vec2i),
    flaps: wp.array(dtype=wp.vec2i),
    elastic_stiffness: wp.float64,
    bending_stiffness: wp.float64,
    # State in:
    x: wp.array(dtype=wp.vec3),
    rest_length: wp.array(dtype=wp.float32),
    bending_rest_length: wp.array(dtype=wp.float32),
    # Out:
    elastic: wp.array(dtype=wp.float64),
    bending: wp.array(dtype=wp.float64),
):
    """elastic[e]: the edge spring's energy; bending[e]: the flap spring's (0 on a boundary edge, flap -1)."""
    e = wp.tid()
    ij = edges[e]
    elastic[e] = pair_energy(x[ij[0]], x[ij[1]], rest_length[e], elastic_stiffness)
    pq = flaps[e]
    if pq[0] >= 0:
        bending[e] = pair_energy(x[pq[0]], x[pq[1]], bending_rest_length[e], bending_stiffness)
    else:
        bending[e] = wp.float64(0.0)
