"""Orthographic ray casting of a triangle surface, one thread per pixel (see ``docs/rendering.md``)."""

import warp as wp


@wp.func
def _to_byte(c: float) -> wp.uint8:
    return wp.uint8(wp.clamp(c * 255.0 + 0.5, 0.0, 255.0))


@wp.kernel(enable_backward=False)
def cast_rays(
    # Surface:
    mesh: wp.uint64,
    indices: wp.array(dtype=wp.int32),
    vertex_normals: wp.array(dtype=wp.vec3),
    vertex_values: wp.array(dtype=wp.float32),
    # Camera (world units, the mesh's length unit):
    corner: wp.vec3,
    pixel_right: wp.vec3,
    pixel_down: wp.vec3,
    direction: wp.vec3,
    max_t: float,
    # Colours (RGB in [0, 1]):
    colour_table: wp.array(dtype=wp.vec3),
    value_low: float,
    value_high: float,
    use_values: int,
    plain_colour: wp.vec3,
    nan_colour: wp.vec3,
    background: wp.vec3,
    ambient: float,
    # Out:
    image: wp.array3d(dtype=wp.uint8),
):
    """Colour of pixel (row, column): the first surface hit along ``direction``.

    The ray starts at ``corner + (column + 1/2) pixel_right + (row + 1/2) pixel_down``
    (a point on a plane behind the whole surface) and runs ``max_t`` along the unit
    ``direction``. On a hit the vertex values and normals are interpolated with the
    hit's barycentric coordinates; the value picks a colour from ``colour_table``
    (``value_low`` -> first entry, ``value_high`` -> last, linear in between, clamped;
    NaN -> ``nan_colour``; ``use_values`` 0: ``plain_colour``), which is scaled by the
    two-sided Lambert term of a light at the eye, ``ambient + (1 - ambient) |n . direction|``.
    """
    row, column = wp.tid()
    start = corner + (float(column) + 0.5) * pixel_right + (float(row) + 0.5) * pixel_down
    colour = background
    hit = wp.mesh_query_ray(mesh, start, direction, max_t)
    if hit.result:
        # Barycentric u weighs the face's first vertex, v the second, 1 - u - v the third.
        a = indices[3 * hit.face]
        b = indices[3 * hit.face + 1]
        c = indices[3 * hit.face + 2]
        w = 1.0 - hit.u - hit.v
        normal = hit.u * vertex_normals[a] + hit.v * vertex_normals[b] + w * vertex_normals[c]
        length = wp.length(normal)
        if length > 0.0:
            normal = normal / length
        else:
            normal = hit.normal
        shade = ambient + (1.0 - ambient) * wp.abs(wp.dot(normal, direction))
        base = plain_colour
        if use_values != 0:
            value = hit.u * vertex_values[a] + hit.v * vertex_values[b] + w * vertex_values[c]
            if wp.isnan(value):
                base = nan_colour
            else:
                last = colour_table.shape[0] - 1
                position = wp.clamp((value - value_low) / (value_high - value_low), 0.0, 1.0) * float(last)
                lower = wp.min(int(wp.floor(position)), last - 1)
                fraction = position - float(lower)
                base = (1.0 - fraction) * colour_table[lower] + fraction * colour_table[lower + 1]
        colour = shade * base
    image[row, column, 0] = _to_byte(colour[0])
    image[row, column, 1] = _to_byte(colour[1])
    image[row, column, 2] = _to_byte(colour[2])
