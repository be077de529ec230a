"""The explicit Newmark step (beta = 0) as kernels Warp can differentiate, for gradients of a run.

The production step (``kernels/explicit.py``) fuses everything into two kernels and rewrites
rest lengths in place around the vertices the skull moved; Warp's adjoints need kernels that
never overwrite their inputs, so here one step from state n to n+1 is

1. the prediction x~ = x_n + dt v_n + dt^2/2 a_n, which is x_{n+1} before the constraints (with
   beta = 0 the springs are evaluated there): the previous step's :func:`finish_kernel` computes
   it, and :func:`predict_kernel` at the start of a recorded segment;
2. :func:`force_kernel`, per vertex: the spring forces of its edges and flaps at x~, gathered
   in the production step's order, and its rest area;
3. the Newmark update of v and a with the mass from that area: in :func:`finish_kernel` for a
   step without constraints, else :func:`newmark_kernel`, after which the skull's rule
   (:func:`skull_kernels`: the production function forward, the projection's Jacobian backward)
   and the self-intersection rule (as in production; a fixed displacement backward) act;
4. :func:`finish_kernel`, per edge: logistic growth of its triangles, rest-length growth and both
   plasticities at the final positions x_{n+1}; per vertex: the next prediction.

Every value comes from the term functions the production step calls (``springs.py``,
``masses.py``, ``newmark.py``, ``damping.py``, and the rest-state update of ``rest_state.py``),
in the same order on the same float32 values, so a run of these kernels is the production run
bit for bit. Terms are compile-time switches as in production.
"""

import functools

import warp as wp

from . import masses
from .damping import damped_acceleration
from .newmark import corrected_velocity, predict_position, predict_velocity
from .rest_state import update_func
from .springs import gather_pair_forces
from .worlds import ModelArrays, WorldParams


@wp.kernel
def predict_kernel(
    # Model:
    dt: float,
    # State in:
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    a: wp.array(dtype=wp.vec3),
    # State out:
    x_pred: wp.array(dtype=wp.vec3),
):
    """x~ = x + dt v + dt^2 / 2 a [mm], one thread per vertex."""
    i = wp.tid()
    x_pred[i] = predict_position(x[i], v[i], a[i], dt, 0.0)


@functools.cache
def force_kernel(terms) -> wp.Kernel:
    """Spring forces at x~ and the vertex's rest area, one thread per vertex (``terms``: the step's
    :class:`~cortexwarp.kernels.explicit.StepTerms`).

    Sums over a vertex's neighbours are dynamic loops, whose results Warp's adjoint does not
    replay: the sums go to arrays here and :func:`newmark_kernel` reads them.
    """
    ELASTIC = terms.elastic
    BENDING = terms.bending

    @wp.kernel(module="unique")
    def grad_forces(
        # Model:
        model: ModelArrays,
        params: WorldParams,
        # State in:
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        rest_area: wp.array(dtype=wp.float32),
        x_pred: wp.array(dtype=wp.vec3),
        # Out:
        force_out: wp.array(dtype=wp.vec3),
        area_out: wp.array(dtype=wp.float32),
    ):
        i = wp.tid()
        force = wp.vec3(0.0)
        if wp.static(ELASTIC):
            force += gather_pair_forces(
                model.vertex_edge_start, model.vertex_edges, model.edges, rest_length, params.elastic_stiffness, x_pred, i
            )
        if wp.static(BENDING):
            force += gather_pair_forces(
                model.vertex_flap_start, model.vertex_flaps, model.flaps, bending_rest_length, params.bending_stiffness, x_pred, i
            )
        force_out[i] = force
        area_out[i] = masses.vertex_area(model.vertex_triangle_start, model.vertex_triangles, rest_area, i)

    return grad_forces


@wp.func
def newmark_update(v: wp.vec3, a: wp.vec3, force: wp.vec3, area: float, p: WorldParams):
    """(v_{n+1}, a_{n+1}) of a vertex from its force at x~ and its rest area; the mass is rho A_i / 3.

    With damping 0 the damped formula (F / m - 0 v~) / 1 is F / m bit for bit, the undamped step's value.
    """
    mass = masses.mass(p.density, area)
    v_pred = predict_velocity(v, a, p.dt, p.gamma)
    a_new = damped_acceleration(force, mass, v_pred, p.damping, p.dt, p.gamma)
    return corrected_velocity(v_pred, a_new, p.dt, p.gamma), a_new


@wp.kernel
def newmark_kernel(
    # Model:
    params: WorldParams,
    # State in:
    v: wp.array(dtype=wp.vec3),
    a: wp.array(dtype=wp.vec3),
    force: wp.array(dtype=wp.vec3),
    area: wp.array(dtype=wp.float32),
    # State out:
    v_out: wp.array(dtype=wp.vec3),
    a_out: wp.array(dtype=wp.vec3),
):
    """The Newmark update of v and a from the forces and areas of :func:`force_kernel`, one thread
    per vertex (a step with constraints, which then act on x~ and v_{n+1})."""
    i = wp.tid()
    v_new, a_new = newmark_update(v[i], a[i], force[i], area[i], params)
    v_out[i] = v_new
    a_out[i] = a_new


@functools.cache
def finish_kernel(terms, *, newmark: bool) -> wp.Kernel:
    """The step's end, one thread per vertex and per edge (dim = max(V, E)).

    Per edge: the rest-state update at the final positions ``x`` (logistic growth, rest-length
    growth, plasticity); every output entry is written (a term that is off copies its input), so
    each state of a recorded run is whole. Per vertex: the next step's prediction
    x~_{n+1} = x_{n+1} + dt v_{n+1} + dt^2/2 a_{n+1}, and, with ``newmark`` (a step without
    constraints, where x_{n+1} = x~_n), first the Newmark update of v and a from the forces and
    areas of :func:`force_kernel`. So a step without constraints is two launches, as in production.
    """
    EL_PLASTIC = terms.rest_length_changes and terms.elastic_plasticity
    BEND_PLASTIC = terms.bending_rest_length_changes and terms.bending_plasticity
    NEWMARK = newmark
    update = update_func(terms, whole=True)

    @wp.kernel(module="unique")
    def grad_finish(
        # Model (``model.growth_rate`` and ``model.carrying_capacity`` the differentiated ones):
        num_vertices: int,
        num_edges: int,
        model: ModelArrays,
        params: WorldParams,
        # State in (v_in, a_in, force and area read with ``newmark``, else v and a of the state out):
        x: wp.array(dtype=wp.vec3),
        v_in: wp.array(dtype=wp.vec3),
        a_in: wp.array(dtype=wp.vec3),
        force: wp.array(dtype=wp.vec3),
        area: wp.array(dtype=wp.float32),
        rest_length: wp.array(dtype=wp.float32),
        bending_rest_length: wp.array(dtype=wp.float32),
        rest_area: wp.array(dtype=wp.float32),
        # State out (v_out and a_out written with ``newmark``):
        v_out: wp.array(dtype=wp.vec3),
        a_out: wp.array(dtype=wp.vec3),
        rest_length_out: wp.array(dtype=wp.float32),
        bending_rest_length_out: wp.array(dtype=wp.float32),
        rest_area_out: wp.array(dtype=wp.float32),
        x_pred_next: wp.array(dtype=wp.vec3),
    ):
        t = wp.tid()
        if t < num_vertices:
            vi = v_in[t]
            ai = a_in[t]
            if wp.static(NEWMARK):
                vi, ai = newmark_update(vi, ai, force[t], area[t], params)
                v_out[t] = vi
                a_out[t] = ai
            x_pred_next[t] = predict_position(x[t], vi, ai, params.dt, 0.0)
        if t < num_edges:
            e = t
            ij = model.edges[e]
            pq = model.flaps[e]
            length = float(0.0)
            bending_length = float(0.0)
            if wp.static(EL_PLASTIC):
                length = wp.length(x[ij[0]] - x[ij[1]])
            if wp.static(BEND_PLASTIC):
                if pq[0] >= 0:
                    bending_length = wp.length(x[pq[0]] - x[pq[1]])
            wp.static(update)(
                e, model.edge_triangles, model.edge_owns, model.growth_rate, model.carrying_capacity, params,
                True, length, rest_length[e], pq[0] >= 0, bending_length, bending_rest_length[e],
                rest_area, rest_length_out, bending_rest_length_out, rest_area_out,
            )

    return grad_finish


@wp.kernel
def initial_rest_lengths(
    # Model:
    edges: wp.array(dtype=wp.vec2i),
    flaps: wp.array(dtype=wp.vec2i),
    # State in:
    x: wp.array(dtype=wp.vec3),
    # State out:
    rest_length: wp.array(dtype=wp.float32),
    bending_rest_length: wp.array(dtype=wp.float32),
):
    """Rest lengths of the stress-free initial mesh [mm] (0 for a boundary edge's missing flap)."""
    e = wp.tid()
    ij = edges[e]
    rest_length[e] = wp.length(x[ij[0]] - x[ij[1]])
    pq = flaps[e]
    if pq[0] >= 0:
        bending_rest_length[e] = wp.length(x[pq[0]] - x[pq[1]])


@wp.kernel
def initial_rest_areas(
    # Model:
    faces: wp.array(dtype=wp.vec3i),
    # State in:
    x: wp.array(dtype=wp.vec3),
    # State out:
    rest_area: wp.array(dtype=wp.float32),
):
    """Rest areas of the stress-free initial mesh [mm^2]."""
    t = wp.tid()
    f = faces[t]
    rest_area[t] = 0.5 * wp.length(wp.cross(x[f[1]] - x[f[0]], x[f[2]] - x[f[0]]))


@wp.kernel
def shift_positions(
    x: wp.array(dtype=wp.vec3),
    offset: wp.vec3,
    x_out: wp.array(dtype=wp.vec3),
):
    """x_out = x + offset [mm]: device positions to the mesh's coordinates."""
    i = wp.tid()
    x_out[i] = x[i] + offset


@wp.kernel(enable_backward=False)
def copy_state(
    num_vertices: int,
    num_edges: int,
    num_triangles: int,
    # In:
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    a: wp.array(dtype=wp.vec3),
    rest_length: wp.array(dtype=wp.float32),
    bending_rest_length: wp.array(dtype=wp.float32),
    rest_area: wp.array(dtype=wp.float32),
    # Out:
    x_out: wp.array(dtype=wp.vec3),
    v_out: wp.array(dtype=wp.vec3),
    a_out: wp.array(dtype=wp.vec3),
    rest_length_out: wp.array(dtype=wp.float32),
    bending_rest_length_out: wp.array(dtype=wp.float32),
    rest_area_out: wp.array(dtype=wp.float32),
):
    """Every field of a state (or of its adjoint) into another, one launch; dim = max(V, E, T)."""
    t = wp.tid()
    if t < num_vertices:
        x_out[t] = x[t]
        v_out[t] = v[t]
        a_out[t] = a[t]
    if t < num_edges:
        rest_length_out[t] = rest_length[t]
        bending_rest_length_out[t] = bending_rest_length[t]
    if t < num_triangles:
        rest_area_out[t] = rest_area[t]


@wp.kernel(enable_backward=False)
def copy_motion(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    x_out: wp.array(dtype=wp.vec3),
    v_out: wp.array(dtype=wp.vec3),
):
    """x_out = x, v_out = v (values only: ``wp.copy`` would copy the adjoints too)."""
    i = wp.tid()
    x_out[i] = x[i]
    v_out[i] = v[i]


@wp.kernel(enable_backward=False)
def accumulate(
    src: wp.array(dtype=wp.vec3),
    dst: wp.array(dtype=wp.vec3),
):
    """dst += src (adjoints)."""
    i = wp.tid()
    dst[i] = dst[i] + src[i]


@wp.func
def tangential(n: wp.vec3, g: wp.vec3):
    """g without its component along the unit vector n: (I - n n^T) g."""
    return g - n * wp.dot(n, g)


@functools.cache
def skull_kernels(rule):
    """(forward, adjoint) kernels of a skull's :class:`~cortexwarp.kernels.skull.SkullRule`.

    The forward applies the rule to (x~, v) per vertex. The adjoint recomputes it and passes the
    adjoints of the corrected position and velocity back as the Jacobian of a projection:

    - a vertex the rule left alone: the identity;
    - a vertex it moved to the free side: the tangential projector I - n n^T, n the direction of
      its move (the wall's normal), so no gradient flows through the normal component the wall
      fixes; the velocity likewise with the direction of the velocity it removed;
    - a vertex it held at its start position: the gradient goes to that start position.

    The dependence of n on the position (the wall's curvature) is left out: the Jacobian is the
    one of the projection onto the wall's tangent plane at the contact point.
    """
    constrain = rule.constrain
    from .skull import SkullQuery

    @wp.kernel(enable_backward=False, module="unique")
    def skull_forward(
        # Model:
        skull: SkullQuery,
        # State in:
        x_prev: wp.array(dtype=wp.vec3),
        x_pred: wp.array(dtype=wp.vec3),
        v_pred: wp.array(dtype=wp.vec3),
        # State out:
        x_out: wp.array(dtype=wp.vec3),
        v_out: wp.array(dtype=wp.vec3),
        constrained: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        p, vel, flag = wp.static(constrain)(skull, x_prev[i], x_pred[i], v_pred[i])
        x_out[i] = p
        v_out[i] = vel
        if flag != 0:
            constrained[i] = 1

    @wp.kernel(enable_backward=False, module="unique")
    def skull_adjoint(
        # Model:
        skull: SkullQuery,
        # State in:
        x_prev: wp.array(dtype=wp.vec3),
        x_pred: wp.array(dtype=wp.vec3),
        v_pred: wp.array(dtype=wp.vec3),
        adj_x_out: wp.array(dtype=wp.vec3),
        adj_v_out: wp.array(dtype=wp.vec3),
        # Adjoints out (accumulated):
        adj_x_prev: wp.array(dtype=wp.vec3),
        adj_x_pred: wp.array(dtype=wp.vec3),
        adj_v_pred: wp.array(dtype=wp.vec3),
    ):
        i = wp.tid()
        start = x_prev[i]
        p0 = x_pred[i]
        v0 = v_pred[i]
        gx = adj_x_out[i]
        gv = adj_v_out[i]
        p, vel, flag = wp.static(constrain)(skull, start, p0, v0)
        if flag == 0:
            adj_x_pred[i] = adj_x_pred[i] + gx
            adj_v_pred[i] = adj_v_pred[i] + gv
            return
        if p == start:
            adj_x_prev[i] = adj_x_prev[i] + gx
            return
        moved = p - p0
        if wp.length(moved) > 0.0:
            gx = tangential(wp.normalize(moved), gx)
        adj_x_pred[i] = adj_x_pred[i] + gx
        removed = v0 - vel
        if wp.length(removed) > 0.0:
            gv = tangential(wp.normalize(removed), gv)
        adj_v_pred[i] = adj_v_pred[i] + gv

    return skull_forward, skull_adjoint


# --------------------------------------------------------------------------- losses


@wp.kernel
def vertex_distance(
    # In:
    x: wp.array(dtype=wp.vec3),
    target: wp.array(dtype=wp.vec3),
    weight: float,
    # Out (accumulated):
    loss: wp.array(dtype=wp.float32),
):
    """loss += weight |x_i - y_i|^2 [mm^2], one thread per vertex."""
    i = wp.tid()
    d = x[i] - target[i]
    wp.atomic_add(loss, 0, weight * wp.dot(d, d))


@wp.kernel(enable_backward=False)
def closest_points(
    # In:
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    max_distance: float,
    # Out:
    face: wp.array(dtype=wp.int32),
    bary: wp.array(dtype=wp.vec2),
):
    """For each point, the closest point of ``mesh``: its face and barycentric (u, v) (face -1: none in range)."""
    i = wp.tid()
    query = wp.mesh_query_point_no_sign(mesh, points[i], max_distance)
    if query.result:
        face[i] = query.face
        bary[i] = wp.vec2(query.u, query.v)
    else:
        face[i] = -1


@wp.func
def surface_point(points: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.vec3i), f: int, uv: wp.vec2):
    """The point u p0 + v p1 + (1 - u - v) p2 of face f (``wp.mesh_eval_position``'s convention)."""
    t = faces[f]
    return points[t[0]] * uv[0] + points[t[1]] * uv[1] + points[t[2]] * (1.0 - uv[0] - uv[1])


@wp.kernel
def point_to_surface(
    # In:
    points: wp.array(dtype=wp.vec3),
    surface: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    face: wp.array(dtype=wp.int32),
    bary: wp.array(dtype=wp.vec2),
    weight: float,
    # Out (accumulated):
    loss: wp.array(dtype=wp.float32),
):
    """loss += weight |p_i - c_i|^2 [mm^2], c_i the closest point found on the surface, held at its
    face and barycentric coordinates (so the gradient of the distance to the surface, which is the
    same at the minimum)."""
    i = wp.tid()
    f = face[i]
    if f >= 0:
        d = points[i] - surface_point(surface, faces, f, bary[i])
        wp.atomic_add(loss, 0, weight * wp.dot(d, d))
