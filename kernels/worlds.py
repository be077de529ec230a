"""One world's step parameters, and how a batched kernel finds its world.

A batch of B worlds is one concatenated mesh: world w owns the vertices
``vertex_start[w] .. vertex_start[w + 1]`` (and likewise its edges and
triangles), and every index in the model arrays is global, so one kernel
thread serves one vertex or edge of the whole batch. A thread reads its
world from a per-element world index (``vertex_world``, ``edge_world``) and
that world's scalars from a :class:`WorldParams` array. A single scene passes
its :class:`WorldParams` by value and reads no index.

A term is compiled into a kernel when any world of the batch has it; where
the worlds differ on a term, a world without it skips it at run time
(:func:`world_has`), so its arithmetic is exactly that of the scene alone.
"""

from typing import Any

import warp as wp

from . import terms as T

ELASTIC = T.BIT["elastic"]
"""Term bit: edge springs (K_c != 0)."""
BENDING = T.BIT["bending"]
"""Term bit: bending springs (K_b != 0)."""
GROWTH = T.BIT["growth"]
"""Term bit: logistic growth (some triangle with m != 0)."""
ELASTIC_PLASTICITY = T.BIT["elastic_plasticity"]
"""Term bit: plastic relaxation of the edge springs (K_c != 0 and tau_ce finite)."""
BENDING_PLASTICITY = T.BIT["bending_plasticity"]
"""Term bit: plastic relaxation of the bending springs (K_b != 0 and tau_cb finite)."""
REST_LENGTH_CHANGES = T.REST_LENGTH_CHANGES
"""Term bit: the elastic rest lengths change (edge springs with growth or plasticity)."""
BENDING_REST_LENGTH_CHANGES = T.BENDING_REST_LENGTH_CHANGES
"""Term bit: the bending rest lengths change (bending springs with growth or plasticity)."""


@wp.struct
class ModelArrays:
    """A model's topology and per-triangle parameters on the device, as the step kernels read
    them (:attr:`Model.arrays <cortexwarp.model.Model.arrays>`; indices global in a batch)."""

    edges: wp.array(dtype=wp.vec2i)
    """(E,) edge end points (i, j)."""
    flaps: wp.array(dtype=wp.vec2i)
    """(E,) flap vertices (p, q), -1 on boundary edges."""
    edge_triangles: wp.array(dtype=wp.vec2i)
    """(E,) the edge's triangles, -1 for a missing second one."""
    edge_owns: wp.array(dtype=wp.int32)
    """(E,) bit s set: the edge writes the grown rest area of edge_triangles[e, s]."""
    vertex_edge_start: wp.array(dtype=wp.int32)
    """(V + 1,) offsets into vertex_edges."""
    vertex_edges: wp.array(dtype=wp.int32)
    """(2E,) 2 e + side: the vertex is edges[e, side]."""
    vertex_flap_start: wp.array(dtype=wp.int32)
    """(V + 1,) offsets into vertex_flaps."""
    vertex_flaps: wp.array(dtype=wp.int32)
    """2 e + side: the vertex is flaps[e, side]."""
    vertex_triangle_start: wp.array(dtype=wp.int32)
    """(V + 1,) offsets into vertex_triangles."""
    vertex_triangles: wp.array(dtype=wp.int32)
    """(3T,) 3 t + corner: the vertex is faces[t, corner]."""
    faces: wp.array(dtype=wp.vec3i)
    """(T,) triangle vertices, in outward order."""
    growth_rate: wp.array(dtype=wp.float32)
    """(T,) m per triangle [1 / time]."""
    carrying_capacity: wp.array(dtype=wp.float32)
    """(T,) k per triangle [mm^2]."""
    vertex_world: wp.array(dtype=wp.int32)
    """(V,) the world of each vertex in a batch; unset alone."""
    edge_world: wp.array(dtype=wp.int32)
    """(E,) the world of each edge in a batch; unset alone."""


_STEP_FIELDS = {
    "dt": (float, "The step [time]."),
    "gamma": (float, "Newmark gamma [1]."),
    "displacement_limit": (float, "The monitor's bound on one step's motion of a vertex [mm]."),
    "terms": (wp.int32, "Bit set of the world's terms (``kernels/terms.py``, ``BIT``)."),
    "active": (wp.int32, "1 while the world runs; 0 once it stopped: its threads copy their state unchanged."),
}


def _world_params():
    """The :class:`WorldParams` struct: every term module's ``PARAMS`` (floats), in step order,
    then the step's own scalars."""
    fields = {name: (float, doc) for term in T.ALL for name, doc in term.PARAMS.items()}
    fields.update(_STEP_FIELDS)
    doc = "One world's scalars for one step of size ``dt``:\n\n" + "\n".join(
        f"- ``{name}``: {text}" for name, (_, text) in fields.items()
    )
    cls = type("WorldParams", (), {
        "__annotations__": {name: kind for name, (kind, _) in fields.items()},
        "__doc__": doc,
        "__module__": __name__,
        "__qualname__": "WorldParams",
    })
    return wp.struct(cls)


WorldParams = _world_params()


@wp.struct
class StateArrays:
    """A state's arrays (``cortexwarp.model.State``) as one struct, as the energy kernels read them."""

    x: wp.array(dtype=wp.vec3)
    """(V,) positions [mm]."""
    v: wp.array(dtype=wp.vec3)
    """(V,) velocities [mm / time]."""
    rest_length: wp.array(dtype=wp.float32)
    """(E,) L_e [mm]."""
    bending_rest_length: wp.array(dtype=wp.float32)
    """(E,) B_e [mm]."""
    rest_area: wp.array(dtype=wp.float32)
    """(T,) A_t [mm^2]."""


@wp.struct
class PairForces:
    """The springs' per-edge values a vertex pass gathers: the force on the first end of each
    pair, or, in the implicit tangent, the pair's product H (p_i - p_j)."""

    elastic: wp.array(dtype=wp.vec3)
    """(E,) of the edge springs (empty without them)."""
    bending: wp.array(dtype=wp.vec3)
    """(E,) of the flap springs (empty without them)."""


@wp.func
def world_has(p: Any, bit: int, mixed: int):
    """Whether world ``p`` runs the term ``bit``, known at compile time unless ``mixed`` has the bit
    (the batch's worlds differ on it); only called where the kernel has the term at all."""
    return (mixed & bit) == 0 or (p.terms & bit) != 0


def params_arg(batched: bool):
    """A kernel's parameter type: a :class:`WorldParams` array in a batch, one by value alone."""
    return wp.array(dtype=WorldParams) if batched else WorldParams
