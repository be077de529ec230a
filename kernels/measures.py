"""Per-vertex curvature and area (docs/model.md, *Measures*), one thread per vertex."""

import math

import warp as wp


@wp.kernel(enable_backward=False)
def vertex_curvature(
    # Model:
    faces: wp.array(dtype=wp.vec3i),
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    boundary_vertex: wp.array(dtype=wp.int32),
    # State in:
    x: wp.array(dtype=wp.vec3),
    # Out:
    vertex_area: wp.array(dtype=wp.float32),
    gaussian_curvature: wp.array(dtype=wp.float32),
    mean_curvature: wp.array(dtype=wp.float32),
):
    """Barycentric area A_i [mm^2], K_i = angle deficit / A_i [1/mm^2], H_i = -(L x)_i . n_i / 2 [1/mm].

    (L x)_i is the cotangent Laplacian divided by 2 A_i, n_i the area-weighted
    vertex normal. Boundary vertices get NaN curvatures.
    """
    i = wp.tid()
    xi = x[i]
    angle_sum = float(0.0)
    area = float(0.0)
    laplacian = wp.vec3(0.0)
    normal = wp.vec3(0.0)
    for k in range(vertex_triangle_start[i], vertex_triangle_start[i + 1]):
        code = vertex_triangles[k]
        face = faces[code // 3]
        corner = code % 3
        xj = x[face[(corner + 1) % 3]]
        xk = x[face[(corner + 2) % 3]]
        eij = xj - xi
        eik = xk - xi
        n = wp.cross(eij, eik)
        twice_area = wp.length(n)
        angle_sum += wp.atan2(twice_area, wp.dot(eij, eik))
        area += twice_area
        normal += n
        # cot of the angles at j and k: cot = dot / |cross|, |cross| = 2 A_t at every corner.
        cot_j = wp.dot(xi - xj, xk - xj) / twice_area
        cot_k = wp.dot(xi - xk, xj - xk) / twice_area
        laplacian += cot_k * eij + cot_j * eik
    area = area / 6.0
    vertex_area[i] = area
    if boundary_vertex[i] != 0:
        gaussian_curvature[i] = wp.nan
        mean_curvature[i] = wp.nan
    else:
        gaussian_curvature[i] = (wp.static(2.0 * math.pi) - angle_sum) / area
        mean_curvature[i] = -wp.dot(laplacian / (2.0 * area), wp.normalize(normal)) / 2.0


@wp.kernel(enable_backward=False, module="unique")
def written_positions(
    # State in:
    x: wp.array(dtype=wp.vec3),
    origin: wp.vec3d,
    # Out:
    written: wp.array(dtype=wp.vec3),
    back: wp.array(dtype=wp.vec3),
):
    """The absolute float32 coordinates a run writes for device positions ``x`` [mm]:
    float32(float64(x) + origin), each operation rounded to nearest as NumPy rounds it, so the
    same bits; and those moved back to device coordinates, float32(float64(written) - origin)."""
    i = wp.tid()
    p = x[i]
    w = wp.vec3(
        wp.float32(wp.float64(p[0]) + origin[0]),
        wp.float32(wp.float64(p[1]) + origin[1]),
        wp.float32(wp.float64(p[2]) + origin[2]),
    )
    written[i] = w
    back[i] = wp.vec3(
        wp.float32(wp.float64(w[0]) - origin[0]),
        wp.float32(wp.float64(w[1]) - origin[1]),
        wp.float32(wp.float64(w[2]) - origin[2]),
    )
