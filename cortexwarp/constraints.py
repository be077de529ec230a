"""The constraints of a scene (docs/model.md, *Constraints*), built once on the device.

Every constraint implements one small protocol, :class:`Constraint`: an
optional per-vertex rule the explicit step's vertex kernel may fuse
(:attr:`Constraint.rule`, ``kernels/stage.py``), an :meth:`~Constraint.apply`
that enforces it on the step's new positions and marks the vertices it moved
in the shared per-vertex array ``moved``, its per-frame
:meth:`~Constraint.measures` and :meth:`~Constraint.tallies`, a
:meth:`~Constraint.reset` and the :meth:`~Constraint.kernels` it launches.

A :class:`Constraints` is the stage the solver runs after the integrator's
update: the scene's constraints in step order, which it applies one after
another, and the marks they share. The solver knows none of them by name:
it fuses the rules the stage offers and refreshes the rest state where the
constraints moved vertices. The constraints of :data:`CONSTRAINTS` are
built from their scene sections (:func:`build_constraints`); a scene without
a section builds nothing for it, so its step holds no constraint code.

Each constraint also answers, for the per-frame measures and the initial
check, which vertices break its rule (:meth:`Skull.forbidden`) or which
triangle pairs intersect (:meth:`SelfIntersection.pairs`), with the same
predicates the step uses.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .errors import CortexwarpError, MeshError
from .kernels import collision as C
from .kernels import measures as M
from .kernels import skull as S
from .kernels.stage import FusedStage, VertexRule, fused_stage

__all__ = [
    "CONSTRAINTS",
    "Constraint",
    "Constraints",
    "IntersectionCorrection",
    "Repulsion",
    "SelfIntersection",
    "Skull",
    "WorldSelfIntersections",
    "WorldSkulls",
    "build_constraints",
    "clearance_for",
    "fit_note",
]

SHRINK_FACTOR = 0.99
"""``skull.fit = "shrink"`` scales the mesh about its centroid by this factor until it fits."""
SHRINK_LIMIT = 0.5
"""... and gives up below this overall factor."""
CLEARANCE_OF_SHORTEST_EDGE = 0.01
"""The default ``self_intersection.clearance``: this fraction of the initial mesh's shortest edge."""
CLEARANCE_ROUNDING_UNITS = 64
"""The clearance is at least this many float32 rounding units (2⁻²⁴ times the largest absolute
coordinate of the initial mesh [mm]): writing a vertex rounds each coordinate by at most one unit,
so a pair at the clearance on the device stays about 60 units apart in the files."""
CLEARANCE_OF_REACH = 0.05
"""The clearance is at most this fraction of the pair list's reach (half the mean edge): the list
holds every pair closer than a tenth of its distance, which is at least the reach."""


def _vec3(values) -> wp.vec3:
    return wp.vec3(*[float(v) for v in values])


def _mat33(matrix: np.ndarray) -> wp.mat33:
    return wp.mat33(*[float(v) for v in np.asarray(matrix, dtype=np.float64).reshape(-1)])


class Constraint:
    """The protocol every constraint implements (the defaults: a constraint with nothing to report).

    Class attributes:
        name: the constraint's name in :attr:`Simulation.terms <cortexwarp.Simulation.terms>`.
        section: the scene section it is built from (:meth:`build`).
        soft: a soft correction (it pushes vertices toward a preferred state and enforces no
            rule) runs before the hard rules, so that they have the last word.

    Attributes:
        rule: the :class:`~cortexwarp.kernels.stage.VertexRule` the explicit step's vertex
            kernel may fuse, or None (the constraint only runs in :meth:`apply`).
        rule_arg: the value of the rule's argument (of type ``rule.data``).
    """

    name = ""
    section = ""
    soft = False
    rule: VertexRule | None = None
    rule_arg = None

    @classmethod
    def build(cls, scene, mesh, *, origin: np.ndarray, device: str, where: str):
        """``(constraint or None, mesh)``: the constraint the scene's section asks for (None
        without it), on ``device`` in device coordinates (relative to ``origin`` [mm]), and the
        mesh the later constraints and the run see (a skull may scale it to fit). An initial
        mesh that breaks the rule raises :class:`~cortexwarp.errors.CortexwarpError`."""
        raise NotImplementedError

    def apply(self, x_prev: wp.array, x: wp.array, v: wp.array, constrained: wp.array, moved: wp.array, *, fused: bool) -> None:
        """Enforce the constraint on the step's new positions ``x`` and velocities ``v`` ((V,)
        vec3 [mm], [mm / time]); ``x_prev``, the positions at the start of the step, satisfy it.
        Set ``constrained[i] = 1`` and ``moved[i] = 1`` for each vertex i it moves or holds
        (``moved`` is the step's: the solver refreshes the rest state around those vertices).
        ``fused``: the step's vertex kernel has run :attr:`rule` on every vertex. No host
        synchronisation (the step may be a captured graph)."""
        raise NotImplementedError

    def measures(self, written: wp.array, back: wp.array) -> dict:
        """The rule's verdict on the positions a run writes (``written``: absolute float32
        coordinates; ``back``: those moved back to device coordinates), e.g. how many vertices
        or pairs break it (0 after every step); a host synchronisation."""
        return {}

    def tallies(self) -> dict:
        """What the constraint did since :meth:`reset` (statistics kept on the device)."""
        return {}

    def reset(self) -> None:
        """Clear what :meth:`tallies` reports (once per frame)."""

    def kernels(self, fused: bool) -> tuple[wp.Kernel, ...]:
        """The kernels the constraint launches itself, with its rule fused or not (to compile ahead of a run)."""
        return ()


class Skull(Constraint):
    """The ``[skull]`` constraint on one device, in device coordinates (relative to ``origin``).

    Args:
        params: the scene's :class:`~cortexwarp.scene.SkullParams`.
        origin: (3,) float64 [mm], the model's origin (device positions are relative to it).
        device: Warp device alias.

    Attributes:
        query: the :class:`~cortexwarp.kernels.skull.SkullQuery` its kernels read.
        skull_rule: the :class:`~cortexwarp.kernels.skull.SkullRule` of its sources (only their code is compiled).
        fit_factor: the scale ``skull.fit = "shrink"`` applied to the mesh about its centroid
            (None: the mesh fits as it is).
    """

    name = section = "skull"

    def __init__(self, params, *, origin: np.ndarray, device: str):
        from .masks import load_mask, load_skull_surface

        self.params = params
        self.device = device
        self.margin = float(params.margin)
        """Distance from the forbidden region a corrected vertex is put at [mm]."""
        self.kind = "mask" if params.mask is not None else "surface" if params.surface is not None else "ellipsoid"
        """Which source holds the region: ``"mask"``, ``"surface"`` or ``"ellipsoid"`` (outer and/or inner)."""
        origin = np.asarray(origin, dtype=np.float64)
        self.query = S.SkullQuery()
        self.query.margin = self.margin
        if self.kind == "mask":
            self._build_mask(load_mask(params.mask, affine=params.affine, labels=params.labels), origin)
        elif self.kind == "surface":
            self._build_surface(load_skull_surface(params.surface), origin)
        ellipsoids = params.inner_ellipsoid is not None or params.ellipsoid is not None
        if ellipsoids:
            self._build_ellipsoids(params.ellipsoid, params.inner_ellipsoid, origin)
        self.skull_rule = S.skull_rule(self.kind if self.kind != "ellipsoid" else "none", ellipsoids)
        self.query.sources = (
            (S.MASK if self.kind == "mask" else S.SURFACE if self.kind == "surface" else 0) | (S.ELLIPSOIDS if ellipsoids else 0)
        )
        self.rule = self.skull_rule.vertex
        self.rule_arg = self.query
        self.fit_factor = None

    @classmethod
    def build(cls, scene, mesh, *, origin: np.ndarray, device: str, where: str):
        """The skull of ``[skull]``; with ``skull.fit = "shrink"`` the mesh is scaled about
        ``origin`` until it fits (:attr:`fit_factor`), else a mesh with forbidden vertices raises."""
        params = getattr(scene, "skull", None)
        if params is None:
            return None, mesh
        skull = cls(params, origin=origin, device=device)
        x = wp.array((mesh.vertices - origin).astype(np.float32), dtype=wp.vec3, device=device)
        bad = np.flatnonzero(skull.forbidden(x))
        if len(bad) and params.fit == "shrink":
            vertices, factor = _shrink_to_fit(skull, mesh.vertices, origin, device)
            if factor == 0.0:
                raise CortexwarpError(
                    f"{where}: skull.fit: the initial mesh does not fit the free region even scaled by "
                    f"{SHRINK_LIMIT:g} about its centroid ({len(bad)} vertices forbidden at scale 1)"
                )
            from .mesh import TriangleMesh

            shrunk = TriangleMesh(vertices, mesh.faces, name=mesh.name)
            shrunk.notes = [*mesh.notes, fit_note(factor)]
            mesh = shrunk
            skull.fit_factor = factor
        elif len(bad):
            first = ", ".join(f"vertex {i} at ({', '.join(f'{c:.4g}' for c in mesh.vertices[i])})" for i in bad[:3])
            raise CortexwarpError(
                f"{where}: skull: {len(bad)} of {mesh.num_vertices} vertices of the initial mesh lie in the forbidden "
                f"region (first: {first} mm); move or scale the mesh, or set skull.fit = \"shrink\""
            )
        return skull, mesh

    def kernels(self, fused: bool) -> tuple[wp.Kernel, ...]:
        """The rule's check, and its projection unless the explicit step fuses the rule."""
        return (self.skull_rule.flag_violations,) if fused else (self.skull_rule.project, self.skull_rule.flag_violations)

    # -- building -----------------------------------------------------------------

    def _build_mask(self, mask, origin: np.ndarray) -> None:
        from scipy.ndimage import distance_transform_edt

        linear, translation = mask.affine[:3, :3], mask.affine[:3, 3]
        inverse = np.linalg.inv(linear)
        spacing = np.linalg.norm(linear, axis=0)
        padded = np.pad(mask.forbidden, 1, constant_values=True)
        outside = distance_transform_edt(~padded, sampling=spacing)
        inside = distance_transform_edt(padded, sampling=spacing)
        half = 0.5 * float(spacing.min())
        phi = np.where(padded, -(inside - half), outside - half)
        q, d = self.query, self.device
        q.forbidden = wp.array(mask.forbidden.astype(np.uint8), dtype=wp.uint8, device=d)
        q.phi = wp.array(phi.astype(np.float32), dtype=wp.float32, device=d)
        q.to_index = _mat33(inverse)
        q.index_offset = _vec3(inverse @ (origin - translation))
        q.gradient_to_world = _mat33(inverse.T)
        q.mask_step_out = 0.1 * float(spacing.min())
        q.sample_spacing = 0.45 * float(spacing.min())
        q.clear_distance = 2.0 * float(spacing.sum())  # the sum of the sides bounds the diagonal

    def _build_surface(self, surface, origin: np.ndarray) -> None:
        d = self.device
        points = wp.array((surface.vertices - origin).astype(np.float32), dtype=wp.vec3, device=d)
        indices = wp.array(surface.faces.reshape(-1).astype(np.int32), dtype=wp.int32, device=d)
        self.surface = wp.Mesh(points=points, indices=indices)
        """The skull's inner surface as a ``wp.Mesh`` (its BVH serves the queries); kept alive here."""
        self.query.mesh = self.surface.id
        self.query.max_distance = 1.0e6
        self.query.surface_step_out = 1.0e-5 * surface.bounding_box_diagonal

    def _build_ellipsoids(self, outer, inner, origin: np.ndarray) -> None:
        q = self.query
        if outer is not None:
            if self.margin >= min(outer.radii):
                raise CortexwarpError(
                    f"skull.margin {self.margin:g} mm must be below the ellipsoid's smallest radius {min(outer.radii):g} mm"
                )
            q.outer_center, q.outer_radii = _vec3(np.asarray(outer.center) - origin), _vec3(outer.radii)
        if inner is not None:
            q.inner_center, q.inner_radii = _vec3(np.asarray(inner.center) - origin), _vec3(inner.radii)

    # -- stepping and checking ----------------------------------------------------

    def apply(self, x_prev: wp.array, x: wp.array, v: wp.array, constrained: wp.array, moved: wp.array, *, fused: bool) -> None:
        """Move the vertices of ``x`` that break the rule back to the free side (see ``kernels/skull.py``);
        nothing if the vertex kernel fused the rule."""
        if not fused:
            wp.launch(
                self.skull_rule.project, dim=len(x), inputs=[self.query, x_prev], outputs=[x, v, constrained, moved],
                device=self.device,
            )

    def measures(self, written: wp.array, back: wp.array) -> dict:
        """``skull_violations``: vertices of ``back`` that break the rule (as a run resumed from the file would see them)."""
        return {"skull_violations": int(self.forbidden(back).sum())}

    def forbidden(self, x: wp.array) -> np.ndarray:
        """(V,) bool: which positions of ``x`` break the rule (a host synchronisation)."""
        out = wp.zeros(len(x), dtype=wp.int32, device=self.device)
        wp.launch(self.skull_rule.flag_violations, dim=len(x), inputs=[self.query, x], outputs=[out], device=self.device)
        return out.numpy().astype(bool)


_START_CORRECTION = VertexRule(C.StepStart, start=C.start_correction, complete=False)
"""The self-intersection rule's part of the explicit vertex kernel: the start of its correction."""


class SelfIntersection(Constraint):
    """The ``[self_intersection]`` constraint of one scene on one device: its rule (clearance,
    pass budget), the check of its initial mesh and its measures. The step's correction is an
    :class:`IntersectionCorrection` (:attr:`correction`): the scene's own when it runs alone, its
    batch's when it is a world of a :class:`~cortexwarp.Batch`.

    Args:
        params: the scene's :class:`~cortexwarp.scene.SelfIntersectionParams`.
        mesh: the initial :class:`~cortexwarp.TriangleMesh`.
        x: (V,) vec3 device positions to build the BVH at.
        clearance: the clearance [mm] (:func:`clearance_for`).
    """

    REPORTED_PAIRS = 16
    """Intersecting pairs recorded for messages (all are counted)."""
    name = section = "self_intersection"
    rule = _START_CORRECTION

    def __init__(self, params, *, mesh, x: wp.array, clearance: float):
        self.params = params
        self.clearance = float(clearance)
        """Least distance between triangles that share no vertex [mm] (:func:`clearance_for`)."""
        self.max_passes = int(params.max_passes)
        """Tests a step may run before it falls back (``self_intersection.max_passes``)."""
        d = self.device = x.device
        self.faces = wp.array(mesh.faces.astype(np.int32), dtype=wp.vec3i, device=d)
        T = len(self.faces)
        self.lowers = wp.empty(T, dtype=wp.vec3, device=d)
        """(T,) vec3 lower corners of the triangles' boxes [mm] (the BVH's primitives)."""
        self.uppers = wp.empty(T, dtype=wp.vec3, device=d)
        """(T,) vec3 upper corners [mm]."""
        wp.launch(C.triangle_bounds, dim=T, inputs=[self.faces, x], outputs=[self.lowers, self.uppers], device=d)
        self.bvh = wp.Bvh(self.lowers, self.uppers, constructor="median")
        """The BVH over the boxes, built once with median splits (a balanced tree: its depth,
        about log2 of the triangle count, stays well within the 32 entries of Warp's query
        stack, which is not checked) and refitted as the surface moves (for the direct search
        of :meth:`pairs`, and the step's alone)."""
        self.topology = mesh.topology
        self.pair_count = wp.zeros(1, dtype=wp.int32, device=d)
        """(1,) int32 intersecting pairs found by the last direct search (:meth:`pairs`)."""
        self.found = wp.zeros(self.REPORTED_PAIRS, dtype=wp.vec2i, device=d)
        edges = mesh.topology.edges
        self.reach = 0.5 * float(np.linalg.norm(mesh.vertices[edges[:, 0]] - mesh.vertices[edges[:, 1]], axis=1).mean())
        """Least distance up to which the pair list reaches [mm]: half the mean initial edge length."""
        self.world = 0
        """The rule's world in :attr:`correction`."""
        self._correction = None

    @property
    def correction(self) -> IntersectionCorrection:
        """The :class:`IntersectionCorrection` that steps the rule: its batch's, or (made on first
        use) its own, one world over its mesh alone."""
        if self._correction is None:
            self._correction = IntersectionCorrection.alone(self)
        return self._correction

    def join(self, correction: IntersectionCorrection, world: int) -> None:
        """Be stepped as world ``world`` of ``correction`` (a batch's)."""
        self._correction, self.world = correction, int(world)

    @property
    def rule_arg(self):
        """The :class:`~cortexwarp.kernels.collision.StepStart` of the rule's correction."""
        return self.correction.step_start

    @classmethod
    def build(cls, scene, mesh, *, origin: np.ndarray, device: str, where: str):
        """The rule of an enabled ``[self_intersection]``, with its clearance for ``mesh``; an
        initial mesh that intersects itself, or has pairs closer than the clearance, raises
        :class:`~cortexwarp.errors.MeshError`."""
        params = getattr(scene, "self_intersection", None)
        if params is None or not params.enabled:
            return None, mesh
        x = wp.array((mesh.vertices - origin).astype(np.float32), dtype=wp.vec3, device=device)
        clearance = clearance_for(params, mesh, where)
        rule = cls(params, mesh=mesh, x=x, clearance=clearance)
        count, pairs = rule.pairs(x)
        if count:
            listed = ", ".join(f"({t}, {u})" for t, u in pairs[:5])
            raise MeshError(
                f"{mesh.name}: the initial mesh intersects itself: {count} pairs of triangles that share no vertex "
                f"intersect (first: {listed}); valid: a surface without self-intersections, or set "
                '[self_intersection] initial = "repair" to untangle it locally (cortexwarp check MESH shows them)'
            )
        count, pairs = rule.pairs(x, clearance=clearance)
        if count:
            listed = ", ".join(f"({t}, {u})" for t, u in pairs[:5])
            raise MeshError(
                f"{mesh.name}: {count} pairs of triangles of the initial mesh that share no vertex lie closer than "
                f"self_intersection.clearance = {clearance:.4g} mm (first: {listed}); valid: a surface whose "
                "triangles that share no vertex are at least the clearance apart (or set a smaller clearance)"
            )
        return rule, mesh

    def kernels(self, fused: bool) -> tuple[wp.Kernel, ...]:
        """The direct search's, and the correction's (:meth:`IntersectionCorrection.kernels`)."""
        return (C.triangle_bounds, C.find_intersections) + IntersectionCorrection.kernels(fused)

    def apply(self, x_prev: wp.array, x: wp.array, v: wp.array, constrained: wp.array, moved: wp.array, *, fused: bool) -> None:
        """Put vertices back until no pair intersects (:meth:`IntersectionCorrection.apply`)."""
        self.correction.apply(x_prev, x, v, constrained, moved, fused=fused)

    def measures(self, written: wp.array, back: wp.array) -> dict:
        """``self_intersections``: pairs of ``written`` that intersect, by the exact test."""
        return {"self_intersections": self.count(written)}

    def tallies(self) -> dict:
        """``correction_passes`` and ``fallback_steps`` since :meth:`reset`."""
        return self.correction.tallies(self.world)

    def reset(self) -> None:
        """Clear the counts of correction passes and fallbacks (the pair list needs no reset: each
        step checks it against the positions it starts from)."""
        self.correction.frame_counts[self.world].zero_()

    def _search(self, x: wp.array, clearance: float, found: wp.array) -> None:
        """A direct BVH search at ``x`` of the pairs that intersect or lie closer than ``clearance``
        (for measures and checks): their count into :attr:`pair_count`, the first ``len(found)``
        to arrive into ``found``. It refits the BVH, which the list does not need (only a step
        whose build overflowed searches the BVH, and the step after it builds again)."""
        d = self.device
        T = len(self.faces)
        self.pair_count.zero_()
        wp.launch(C.triangle_bounds, dim=T, inputs=[self.faces, x], outputs=[self.lowers, self.uppers], device=d)
        self.bvh.refit()
        wp.launch(
            C.find_intersections, dim=T, inputs=[self.bvh.id, self.faces, clearance, x, self.lowers, self.uppers],
            outputs=[self.pair_count, found], device=d,
        )

    def count(self, x: wp.array, *, clearance: float = 0.0) -> int:
        """The number of pairs at ``x`` that intersect (or lie closer than ``clearance`` [mm]); a
        host synchronisation. ``x`` may be device or absolute positions (the test depends only on
        differences)."""
        self._search(x, clearance, self.found)
        return int(self.pair_count.numpy()[0])

    def pairs(self, x: wp.array, *, clearance: float = 0.0) -> tuple[int, np.ndarray]:
        """:meth:`count`, and the first :attr:`REPORTED_PAIRS` of all those pairs in lexicographic
        order ((P, 2) int array), the same on every run: where there are more, a second search
        gathers them all, since the first ones a GPU finds differ from run to run."""
        count = self.count(x, clearance=clearance)
        found = self.found
        if count > len(found):
            found = wp.empty(count, dtype=wp.vec2i, device=self.device)
            self._search(x, clearance, found)
        return count, _sorted_pairs(found.numpy()[:count])[: self.REPORTED_PAIRS]


class IntersectionCorrection:
    """The step's self-intersection correction of B worlds in one launch sequence: one BVH over
    every world's triangles (one group per world, so a query meets the triangles of its own world
    only), one list of the near pairs of every world, one set of correction passes and one
    conditional loop, which runs while any world has pairs in contact (a world without makes a
    pass a no-op for it). A scene alone is one world.

    Each world keeps what its correction alone depends on: its rule (clearance, pass budget), its
    list distance, anchors and rebuild decision, its rooms in the buffers (those it has alone, so
    that its overflows and its fallback are its own) and its counts. The passes' results do not
    depend on which valid list a world has nor on the order of the list or of the hits
    (``kernels/collision.py``), so each world's frames are those it gives alone.

    Args:
        rules: each world's :class:`SelfIntersection`, or None (a world without the rule).
        faces: (T,) vec3i device array of every world's triangles (global vertex indices).
        vertex_start, triangle_start: (B + 1,) prefix sums of the worlds' vertex and triangle counts.
        vertex_triangle_start, vertex_triangles: (V + 1,) and (3T,) int32 device arrays, the
            triangles of each vertex (global indices).
        vertex_world: (V,) int32 device array, the world of each vertex.
        x: (V,) vec3 device positions to build the BVH at (only without ``bvh``).
        bvh: ``(lowers, uppers, wp.Bvh)`` to use (one world's own), or None: built here at ``x``, one group per world.
    """

    PAIRS_PER_TRIANGLE = 8
    """Default capacity of the pair list, per triangle (a surface pressed against its skull and itself lists about 3.5)."""
    CANDIDATES_PER_TRIANGLE = 32
    """Capacity of a build's candidate pairs (boxes within delta), per triangle (about 16 in such contact)."""
    ROW_LENGTH = 24
    """Partners a triangle's row holds (:func:`~cortexwarp.kernels.collision.index_pairs`; beyond it the
    later passes of the world's list scan the whole list)."""
    CANDIDATE_ROW = 16
    """Partners a build's thread gathers before it appends them all with one reservation."""
    HITS_PER_TRIANGLE = 1
    """Capacity of a step's list of intersecting pairs, per triangle (beyond it the world's step puts every moved vertex back)."""
    GPU_THREADS_PER_SM = 512
    """The flat kernels (tests, put-backs) run this many threads per multiprocessor of a GPU, in grid-stride loops."""
    CPU_THREADS = 64
    """... and this many on the CPU (one core runs them one after another)."""
    FIRST_TEST = wp.vec4i(1, 0, 0, 1)
    """The ring of the step's first test (:func:`~cortexwarp.kernels.collision.correction_pass`):
    (first, slot in, slot out, slot cleared)."""
    LOOP_PASSES = (wp.vec4i(0, 0, 1, 2), wp.vec4i(0, 1, 2, 0), wp.vec4i(0, 2, 0, 1))
    """The rings of the three passes of one iteration of the correction loop: the last writes
    slot 0, the loop's condition, as the first test does."""

    def __init__(
        self, rules, *, faces: wp.array, vertex_start, triangle_start, vertex_triangle_start: wp.array,
        vertex_triangles: wp.array, vertex_world: wp.array, x: wp.array | None = None, bvh=None,
    ):
        self.rules = list(rules)
        d = self.device = faces.device
        B, T, V = len(self.rules), len(faces), int(np.asarray(vertex_start)[-1])
        sizes = np.diff(np.asarray(triangle_start, dtype=np.int64))
        has = np.array([r is not None for r in self.rules], dtype=np.int32)
        per_world = lambda values, dtype: wp.array(np.asarray(values), dtype=dtype, device=d)  # noqa: E731
        room = lambda per_triangle: np.where(has, np.maximum(1, per_triangle * sizes), 0).astype(np.int32)  # noqa: E731
        rooms = {
            "hit_room": room(self.HITS_PER_TRIANGLE),
            "pair_room": room(self.PAIRS_PER_TRIANGLE),
            "candidate_room": room(self.CANDIDATES_PER_TRIANGLE),
        }
        w = C.Worlds()
        w.faces = faces
        w.triangle_world = per_world(np.repeat(np.arange(B, dtype=np.int32), sizes), wp.int32)
        w.vertex_world = vertex_world
        w.vertex_triangle_start = vertex_triangle_start
        w.vertex_triangles = vertex_triangles
        w.has = per_world(has, wp.int32)
        w.rules = int(has.sum())
        w.clearance = per_world([r.clearance if r is not None else 0.0 for r in self.rules], wp.float32)
        w.max_passes = per_world([r.max_passes if r is not None else 0 for r in self.rules], wp.int32)
        w.reach = per_world([r.reach if r is not None else 0.0 for r in self.rules], wp.float32)
        for name, values in rooms.items():
            setattr(w, name, per_world(values, wp.int32))
        self.worlds = w
        """The :class:`~cortexwarp.kernels.collision.Worlds` the kernels read."""
        self.threads = d.sm_count * self.GPU_THREADS_PER_SM if d.is_cuda else self.CPU_THREADS
        """Threads of the flat kernels' grid-stride loops."""
        if bvh is None:
            lowers, uppers = wp.empty(T, dtype=wp.vec3, device=d), wp.empty(T, dtype=wp.vec3, device=d)
            wp.launch(C.triangle_bounds, dim=T, inputs=[faces, x], outputs=[lowers, uppers], device=d)
            bvh = (lowers, uppers, wp.Bvh(lowers, uppers, constructor="median", groups=w.triangle_world))
        self.lowers, self.uppers, self.bvh = bvh
        """(T,) vec3 the triangles' boxes at the last build [mm], and the BVH over them (one group
        per world, or one world's own BVH), built with median splits (see :class:`SelfIntersection`)."""
        w.root = wp.empty(B, dtype=wp.int32, device=d)
        wp.launch(C.group_roots, dim=B, inputs=[self.bvh.id], outputs=[w.root], device=d)

        zeros = lambda shape, dtype=wp.int32: wp.zeros(shape, dtype=dtype, device=d)  # noqa: E731
        self.anchor = zeros(V, wp.vec3)
        """(V,) vec3 positions at the last build of each world's list [mm]."""
        self.delta = zeros(B, wp.float32)
        """(B,) float32 each world's list distance delta [mm]."""
        self.rebuild = per_world(has, wp.int32)
        """(B,) int32, 1: the world's next step rebuilds its list (every world's first step does)."""
        self.stale = per_world([w.rules], wp.int32)
        """(1,) int32 the worlds whose :attr:`rebuild` is set (the build's condition)."""
        self.rebuild_every_step = False
        """Rebuild every list in every step (to measure the worst case); set before the first step."""
        self.near_pairs = zeros(max(1, int(rooms["pair_room"].sum())), wp.vec2i)
        """(P,) vec2i the listed pairs (t, u), t < u, of every world, in no fixed order; the first
        ``listed[0]`` are valid."""
        self.listed = zeros(2)
        """(2,) int32 pairs in the list, and in a build's new one."""
        self.pair_total = zeros(B)
        """(B,) int32 pairs found by each world's last build (the first up to its room are listed)."""
        self.candidates = zeros(max(1, int(rooms["candidate_room"].sum())), wp.vec2i)
        """(C,) vec2i scratch of a build: the pairs whose boxes are within delta."""
        self.candidate_count = zeros(B)
        """(B,) int32 candidates each world's last build found."""
        self.overflow = zeros(B)
        """(B,) int32, 1 if the world's last build did not fit its room (its steps search the BVH directly)."""
        self.row_overflow = zeros(B)
        """(B,) int32, 1 if a row of the world's last build did not hold its partners."""
        self.rows = zeros((T, self.ROW_LENGTH))
        """(T, R) int32 row t: the partners of triangle t in the listed pairs, either side."""
        self.row_count = zeros(T)
        """(T,) int32 partners of each triangle in the list."""
        self.builds = zeros(B)
        """(B,) int32 builds of each world's list (a statistic)."""
        pl = self.pair_list = C.PairList()
        """The :class:`~cortexwarp.kernels.collision.PairList` of the arrays above."""
        pl.bvh = self.bvh.id
        pl.pairs, pl.next, pl.row = self.near_pairs, zeros(len(self.near_pairs), wp.vec2i), zeros((T, self.CANDIDATE_ROW))
        pl.candidate_total, pl.motion = zeros(1), zeros(B, wp.float32)
        pl.overflowed, pl.row_overflowed = zeros(1), zeros(1)
        for name in ("listed", "pair_total", "candidates", "candidate_count", "overflow", "delta", "rows", "row_count",
                     "row_overflow", "rebuild", "stale", "builds"):
            setattr(pl, name, getattr(self, name))

        self.hits = zeros(max(1, int(rooms["hit_room"].sum())), wp.vec2i)
        """(H,) vec2i the intersecting pairs (t, u) found by the tests of the current step, in no fixed order."""
        self.put_back = zeros(V)
        """(V,) int32 vertices put back in the last step (non-zero: the stamp of the pass that did);
        the next step's rule clears them."""
        self.passes = zeros(B)
        """(B,) int32 tests run by each world's last step (1 when nothing intersected)."""
        self.tests = zeros(B)
        """(B,) int32 tests of each world's list run, one per step and one per correction pass (a statistic)."""
        self.fallbacks = zeros(B)
        """(B,) int32 each world's steps that ended with the fallback, every moved vertex back (a statistic)."""
        self.frame_counts = zeros((B, 2))
        """(B, 2) int32 each world's correction passes and fallback steps since :meth:`reset` (the
        ``correction_passes`` and ``fallback_steps`` measures)."""
        self.counts = zeros(0, wp.int64)
        """(0,), or (COUNTS,) int64 once :meth:`count_work` is on: the passes' work over every world
        (``kernels/collision.py``, :data:`~cortexwarp.kernels.collision.COUNT_NAMES`)."""
        self._retired = []
        """Earlier :attr:`counts` arrays, which graphs captured with them still write to."""
        self.ring = {
            "pass_found": zeros(3), "pass_stored": zeros(3), "pass_first": zeros(3), "pass_stamp": zeros(3),
            "pass_fallback": zeros(3), "pass_pending": zeros(3), "world_found": zeros((3, B)), "world_first": zeros((3, B)),
            "world_number": zeros((3, B)), "world_fallback": zeros((3, B)), "touched": zeros((3, T)), "clock": zeros(1),
        }
        self.again = self.ring["pass_found"][0:1]
        """(1,) int32 the correction loop's condition: 1 if the last pass of the loop's body (or the
        step's first test) found pairs in some world, or left a world's first test to the loop."""
        self.correction = self._correction()
        s = self.step_start = C.StepStart()
        """The :class:`~cortexwarp.kernels.collision.StepStart` of the arrays above, for
        :func:`~cortexwarp.kernels.collision.start_correction`."""
        s.has, s.vertex_start = w.has, per_world(np.asarray(vertex_start, dtype=np.int32), wp.int32)
        for name in ("anchor", "delta", "overflow", "rebuild", "stale", "tests", "passes", "put_back"):
            setattr(s, name, getattr(self, name))

    @classmethod
    def alone(cls, rule: SelfIntersection) -> IntersectionCorrection:
        """The correction of one scene's rule, one world over its mesh, on the rule's own BVH."""
        t, d = rule.topology, rule.device
        V, T = t.num_vertices, len(rule.faces)
        return cls(
            [rule], faces=rule.faces, vertex_start=[0, V], triangle_start=[0, T],
            vertex_triangle_start=wp.array(t.vertex_triangle_start, dtype=wp.int32, device=d),
            vertex_triangles=wp.array(t.vertex_triangles, dtype=wp.int32, device=d),
            vertex_world=wp.zeros(V, dtype=wp.int32, device=d), bvh=(rule.lowers, rule.uppers, rule.bvh),
        )

    def _correction(self) -> C.Correction:
        """The :class:`~cortexwarp.kernels.collision.Correction` of the arrays above, with its
        :class:`~cortexwarp.kernels.collision.Hits` (their fields are named after them)."""
        value = lambda name: self.ring[name] if name in self.ring else getattr(self, name)  # noqa: E731
        h = C.Hits()
        for name in C.Hits.vars:
            setattr(h, name, value(name))
        n = C.Correction()
        n.h = h
        for name in C.Correction.vars:
            if name != "h":
                setattr(n, name, value(name))
        return n

    @staticmethod
    def kernels(fused: bool) -> tuple[wp.Kernel, ...]:
        """The lists' build, tests and put-backs (and the start of a step, unless the vertex kernel fuses it)."""
        own = (
            C.group_roots, C.triangle_bounds, C.correction_pass, C.step_motion, C.set_list_distance, C.keep_listed,
            C.find_candidates, C.keep_near_pairs, C.index_pairs, C.count_build,
        )
        return own if fused else own + (C.list_motion,)

    def tallies(self, w: int) -> dict:
        """World w's ``correction_passes`` and ``fallback_steps`` since :meth:`reset`."""
        passes, fallbacks = (int(c) for c in self.frame_counts.numpy()[w])
        return {"correction_passes": passes, "fallback_steps": fallbacks}

    def reset(self) -> None:
        """Clear every world's counts of correction passes and fallbacks."""
        self.frame_counts.zero_()

    def count_work(self, on: bool = True) -> None:
        """Count the correction passes' work in :attr:`counts` (zeroed), or stop; for benchmarks
        (it adds atomics to every test). Graphs captured before keep counting or not as they were,
        into the arrays they were captured with (kept, since a graph holds their addresses only)."""
        self._retired.append(self.counts)
        self.counts = wp.zeros(C.COUNTS if on else 0, dtype=wp.int64, device=self.device)
        self.correction = self._correction()

    def work_counts(self) -> dict:
        """:attr:`counts` by name (a host synchronisation): the totals of
        :data:`~cortexwarp.kernels.collision.COUNT_NAMES`, and ``hits_by_pass`` and
        ``tested_by_pass``, lists over the step's tests 1 to 8 (the last: 8 and later)."""
        c = self.counts.numpy()
        if not len(c):
            return {}
        out = {name: int(c[k]) for k, name in enumerate(C.COUNT_NAMES)}
        out["hits_by_pass"] = [int(v) for v in c[C.COUNT_HITS_BY_PASS : C.COUNT_HITS_BY_PASS + 8]]
        out["tested_by_pass"] = [int(v) for v in c[C.COUNT_TESTED_BY_PASS : C.COUNT_TESTED_BY_PASS + 8]]
        return out

    def arrays(self):
        """Every device array the correction holds (its share of :attr:`Batch.device_bytes <cortexwarp.Batch.device_bytes>`)."""
        structs = ((self.worlds, C.Worlds), (self.pair_list, C.PairList), (self.correction, C.Correction),
                   (self.correction.h, C.Hits), (self.step_start, C.StepStart))
        for value in (*vars(self).values(), *self.ring.values(), *(getattr(s, f) for s, kind in structs for f in kind.vars)):
            if isinstance(value, wp.array):
                yield value

    def listed_pairs(self) -> np.ndarray:
        """(P, 2) int32 the listed pairs (t, u) of every world, sorted (a host synchronisation).

        The list's own order is the order its builder threads reserved their slots in, which a
        GPU does not repeat; its tests do not depend on it."""
        return _sorted_pairs(self.near_pairs.numpy()[: int(self.listed.numpy()[0])])

    def _build_list(self, x_prev: wp.array, x: wp.array) -> None:
        """List the pairs within delta at ``x`` of each world whose list is stale (see ``kernels/collision.py``)."""
        d, w, pl = self.device, self.worlds, self.pair_list
        T, V, B = len(w.faces), len(x), len(self.rules)
        wp.launch(C.step_motion, dim=V, inputs=[w, self.rebuild, x_prev, x], outputs=[pl.motion, self.anchor], device=d)
        wp.launch(C.set_list_distance, dim=B, inputs=[w], outputs=[pl], device=d)
        wp.launch(C.keep_listed, dim=self.threads, inputs=[self.threads, w, pl], device=d)
        wp.launch(C.triangle_bounds, dim=T, inputs=[w.faces, x], outputs=[self.lowers, self.uppers], device=d)
        self.bvh.refit()
        wp.launch(C.find_candidates, dim=T, inputs=[w, self.lowers, self.uppers], outputs=[pl], device=d)
        wp.launch(C.keep_near_pairs, dim=self.threads, inputs=[self.threads, w, x], outputs=[pl], device=d)
        wp.launch(C.index_pairs, dim=self.threads, inputs=[self.threads, w], outputs=[pl], device=d)
        wp.launch(C.count_build, dim=B, inputs=[], outputs=[pl], device=d)

    def _pass(self, x_prev: wp.array, x: wp.array, v: wp.array, constrained: wp.array, moved: wp.array, ring: wp.vec4i) -> None:
        """One correction pass of every world: put back the last test's hits and test the pairs
        they moved (the step's first test: every listed pair) at ``x`` (``kernels/collision.py``,
        :func:`correction_pass`)."""
        wp.launch(
            C.correction_pass, dim=self.threads, inputs=[self.threads, ring, self.worlds, x_prev, self.pair_list],
            outputs=[x, v, constrained, moved, self.correction], device=self.device,
        )

    def apply(self, x_prev: wp.array, x: wp.array, v: wp.array, constrained: wp.array, moved: wp.array, *, fused: bool) -> None:
        """Put vertices back until no pair of any world intersects (see ``kernels/collision.py``);
        no host synchronisation.

        A world's list is rebuilt when one of its vertices, at the start of the step or at its
        end, is too far from where it was at the world's last build; the vertices put back are
        flagged in ``constrained`` and ``moved``. ``fused``: the step's vertex kernel has run
        :func:`~cortexwarp.kernels.collision.start_correction` on every vertex at ``x``.

        One conditional node a step: the first test is a launch of its own, which only asks the
        loop to run if some world found pairs or must rebuild its list; the loop runs while the
        last pass found pairs in some world, each iteration a build of the stale lists if any (a
        conditional node that only steps in contact or with a build meet) and three passes, each
        a put-back fused into the next test (the first, after a build, also the first test of the
        worlds just built): a step in contact, two or three correction passes, pays for one iteration.
        """
        d = self.device
        if not fused:
            wp.launch(C.list_motion, dim=len(x), inputs=[self.worlds.vertex_world, self.step_start, x_prev, x], device=d)
        if self.rebuild_every_step:
            wp.copy(self.rebuild, self.worlds.has)
            self.stale.fill_(self.worlds.rules)

        def loop_body():
            wp.capture_if(self.stale, lambda: self._build_list(x_prev, x))
            for ring in self.LOOP_PASSES:
                self._pass(x_prev, x, v, constrained, moved, ring)

        self._pass(x_prev, x, v, constrained, moved, self.FIRST_TEST)
        wp.capture_while(self.again, loop_body)

    LIST_STATE = ("anchor", "delta", "near_pairs", "pair_total", "overflow", "rebuild")
    """The arrays of a scene's pair list that persist from one step to the next (:meth:`list_state`)."""

    def list_state(self) -> dict:
        """A host copy of a scene's pair list (one world), for :meth:`Simulation.state
        <cortexwarp.Simulation.state>`, the same on every run of the same step: the pairs sorted,
        and where the list's last build overflowed (its next step builds again, and no test
        reads it), no pairs and a zero count, since which pairs found room is a race."""
        state = {name: getattr(self, name).numpy().copy() for name in self.LIST_STATE}
        state["near_pairs"] = _sorted_pairs(state["near_pairs"][: int(self.listed.numpy()[0])])
        if state["overflow"].any():
            state["near_pairs"] = state["near_pairs"][:0]
            state["pair_total"][:] = 0
        return state

    def invalidate(self) -> None:
        """Have the next step rebuild every world's list (the positions were set from outside)."""
        wp.copy(self.rebuild, self.worlds.has)
        self.stale.fill_(self.worlds.rules)

    def restored(self, listed: int) -> None:
        """The arrays of :attr:`LIST_STATE` were put back, with ``listed`` pairs: recount what
        derives from them. The triangles' rows are not kept: the list's later tests read it whole."""
        self.listed.fill_(int(listed))
        for flags, raised in ((self.overflow, self.pair_list.overflowed), (self.rebuild, self.stale)):
            raised.fill_(int(flags.numpy().sum()))
        wp.copy(self.row_overflow, self.worlds.has)
        self.pair_list.row_overflowed.fill_(self.worlds.rules)


class Repulsion(Constraint):
    """The thickness repulsion of ``[self_intersection]`` (``thickness`` > 0) on one device: a soft
    correction that pushes each vertex off facing surface parts nearer than the thickness
    (``kernels/collision.py``, :func:`~cortexwarp.kernels.collision.repel`).

    Args:
        params: the scene's :class:`~cortexwarp.scene.SelfIntersectionParams`.
        mesh: the initial :class:`~cortexwarp.TriangleMesh`.
        x: (V,) vec3 device positions to build its BVH at.
    """

    name = "repulsion"
    section = "self_intersection"
    soft = True

    def __init__(self, params, *, mesh, x: wp.array):
        self.thickness = float(params.thickness)
        """Repulsion range [mm]."""
        d = self.device = x.device
        self.faces = wp.array(mesh.faces.astype(np.int32), dtype=wp.vec3i, device=d)
        T, V = len(self.faces), len(x)
        topology = mesh.topology
        self._vertex_triangle_start = wp.array(topology.vertex_triangle_start, dtype=wp.int32, device=d)
        self._vertex_triangles = wp.array(topology.vertex_triangles, dtype=wp.int32, device=d)
        self._normals = wp.zeros(V, dtype=wp.vec3, device=d)
        self._x_copy = wp.zeros(V, dtype=wp.vec3, device=d)
        self._lowers = wp.empty(T, dtype=wp.vec3, device=d)
        self._uppers = wp.empty(T, dtype=wp.vec3, device=d)
        wp.launch(C.triangle_bounds, dim=T, inputs=[self.faces, x], outputs=[self._lowers, self._uppers], device=d)
        self._bvh = wp.Bvh(self._lowers, self._uppers, constructor="median")
        """The repulsion's own BVH over the triangles' boxes, refitted every step."""

    @classmethod
    def build(cls, scene, mesh, *, origin: np.ndarray, device: str, where: str):
        """The repulsion of an enabled ``[self_intersection]`` with ``thickness`` > 0."""
        params = getattr(scene, "self_intersection", None)
        if params is None or not params.enabled or float(params.thickness) <= 0.0:
            return None, mesh
        x = wp.array((mesh.vertices - origin).astype(np.float32), dtype=wp.vec3, device=device)
        return cls(params, mesh=mesh, x=x), mesh

    def kernels(self, fused: bool) -> tuple[wp.Kernel, ...]:
        return (C.triangle_bounds, C.vertex_normals, C.repel)

    def apply(self, x_prev: wp.array, x: wp.array, v: wp.array, constrained: wp.array, moved: wp.array, *, fused: bool) -> None:
        """Push vertices off facing surface parts nearer than the thickness (it reads a copy of ``x``)."""
        d = self.device
        wp.copy(self._x_copy, x)
        T, V = len(self.faces), len(x)
        wp.launch(C.triangle_bounds, dim=T, inputs=[self.faces, self._x_copy], outputs=[self._lowers, self._uppers], device=d)
        self._bvh.refit()
        wp.launch(
            C.vertex_normals, dim=V, inputs=[self.faces, self._vertex_triangle_start, self._vertex_triangles, self._x_copy],
            outputs=[self._normals], device=d,
        )
        wp.launch(
            C.repel, dim=V, inputs=[self._bvh.id, self.faces, self.thickness, self._x_copy, self._normals],
            outputs=[x, v, constrained, moved], device=d,
        )


class WorldSkulls(Constraint):
    """The skulls of a batch's worlds, as the fused explicit step reads them: one
    :class:`~cortexwarp.kernels.skull.SkullQuery` per world (an empty one, no sources, for a
    world without a skull) and one rule compiled for the sources they have between them.
    Only fused: the explicit vertex kernel applies it (:attr:`rule`), the implicit step's last
    kernel its ``skull_rule`` (``kernels/implicit.py``). Each world's measures come from its own
    :class:`Skull`.

    Args:
        skulls: each world's :class:`Skull`, or None.
        device: Warp device alias.
    """

    name = section = "skull"

    def __init__(self, skulls, *, device: str):
        self.skulls = list(skulls)
        sources = 0
        for skull in self.skulls:
            sources |= skull.query.sources if skull is not None else 0
        self.skull_rule = S.worlds_skull_rule(bool(sources & S.MASK), bool(sources & S.SURFACE), bool(sources & S.ELLIPSOIDS))
        """The batch's :class:`~cortexwarp.kernels.skull.SkullRule` (its ``constrain`` only)."""
        self.query = wp.array([s.query if s is not None else S.SkullQuery() for s in self.skulls], dtype=S.SkullQuery, device=device)
        """(B,) the worlds' :class:`~cortexwarp.kernels.skull.SkullQuery` structs."""
        self.rule = self.skull_rule.vertex
        self.rule_arg = self.query

    def apply(self, x_prev: wp.array, x: wp.array, v: wp.array, constrained: wp.array, moved: wp.array, *, fused: bool) -> None:
        if not fused:
            raise ValueError("a batch's skulls run inside the step's kernels only")


class WorldSelfIntersections(Constraint):
    """The self-intersection rules of a batch's worlds, stepped as one
    :class:`IntersectionCorrection` over the batch's triangles: one BVH, one pair list, one set of
    passes and one conditional loop for every world, with each world's own rule, list state,
    overflows, fallback and counts (its :class:`SelfIntersection` reads its measures from it).
    Triangles of different worlds are never paired, and each world's corrections are those it
    makes alone. The explicit vertex kernel starts every world's correction
    (:func:`~cortexwarp.kernels.collision.start_correction`).

    Args:
        rules: each world's :class:`SelfIntersection`, or None.
        model: the batch's :class:`~cortexwarp.model.Model` (its ``worlds`` layout, triangles and incidence).
        x: (V,) vec3 the batch's device positions to build the BVH at.
    """

    name = section = "self_intersection"
    rule = _START_CORRECTION

    def __init__(self, rules, *, model, x: wp.array):
        self.rules = list(rules)
        layout = model.worlds
        self.correction = IntersectionCorrection(
            self.rules, faces=model.faces, vertex_start=layout.vertex_start, triangle_start=layout.triangle_start,
            vertex_triangle_start=model.vertex_triangle_start, vertex_triangles=model.vertex_triangles,
            vertex_world=layout.vertex_world, x=x,
        )
        """The batch's :class:`IntersectionCorrection`."""
        for w, rule in enumerate(self.rules):
            if rule is not None:
                rule.join(self.correction, w)
        self.rule_arg = self.correction.step_start

    def apply(self, x_prev: wp.array, x: wp.array, v: wp.array, constrained: wp.array, moved: wp.array, *, fused: bool) -> None:
        """Every world's correction at once (:meth:`IntersectionCorrection.apply`)."""
        self.correction.apply(x_prev, x, v, constrained, moved, fused=fused)

    def kernels(self, fused: bool) -> tuple[wp.Kernel, ...]:
        return IntersectionCorrection.kernels(fused)

    def reset(self) -> None:
        self.correction.reset()


CONSTRAINTS = (Skull, SelfIntersection, Repulsion)
"""The constraint types a scene may have, in the order :func:`build_constraints` builds them (a
skull may scale the mesh to fit, which the others then see). The step runs the soft ones first,
then the hard rules in this order (docs/model.md, *The step*)."""


class Constraints:
    """The constraint stage of a step: a scene's constraints in step order, and the marks they share.

    The soft constraints (the thickness repulsion) run first, so that the hard rules (skull,
    then self-intersection) have the last word.

    Args:
        items: the :class:`Constraint` objects, in any order of :data:`CONSTRAINTS`.
        num_vertices: V, the vertices they constrain.
        device: Warp device alias.

    Attributes:
        items: the constraints in step order.
        constrained: (V,) int32 device flags, 1 for each vertex a constraint moved or held since
            :meth:`reset` (the ``constrained_vertices`` measure counts them).
        moved: (V,) int32 device flags of the last step: 1 for each vertex a constraint moved or
            held in it, else 0; the solver refreshes the rest state around them.
    """

    def __init__(self, items, *, num_vertices: int, device: str):
        items = list(items)
        self.items = tuple([c for c in items if c.soft] + [c for c in items if not c.soft])
        self.constrained = wp.zeros(num_vertices, dtype=wp.int32, device=device)
        self.moved = wp.zeros(num_vertices, dtype=wp.int32, device=device)
        self._written_arrays = None

    def find(self, name: str) -> Constraint | None:
        """The constraint named ``name`` (:attr:`Constraint.name`), or None."""
        return next((c for c in self.items if c.name == name), None)

    @property
    def skull(self) -> Constraint | None:
        """The skull, or None."""
        return self.find("skull")

    @property
    def self_intersection(self) -> SelfIntersection | None:
        """The self-intersection rule, or None."""
        return self.find("self_intersection")

    def names(self) -> tuple[str, ...]:
        """The constraint terms the step runs, in step order."""
        return tuple(c.name for c in self.items)

    def fusable(self) -> int:
        """How many leading constraints the explicit vertex kernel can fuse: those with a rule, up
        to the first whose rule is not :attr:`~cortexwarp.kernels.stage.VertexRule.complete` (its
        ``apply`` must run before any later constraint)."""
        n = 0
        for c in self.items:
            if c.rule is None:
                break
            n += 1
            if not c.rule.complete:
                break
        return n

    def stage(self, fused: int) -> FusedStage:
        """The vertex kernel's :class:`~cortexwarp.kernels.stage.FusedStage` with the rules of
        the first ``fused`` constraints: where a constraint moves vertices after it, it marks
        every vertex (the later constraints and the rest-state refresh read the marks); where
        none does, it redoes the plastic rest lengths itself and writes no marks."""
        rules = tuple(c.rule for c in self.items[:fused])
        after = self.moves_after(fused)
        return fused_stage(rules, marks=after, redo_rest=not after)

    def stage_arg(self, stage: FusedStage):
        """The value of the vertex kernel's argument for ``stage``."""
        return stage.arg(self.constrained, self.moved, tuple(c.rule_arg for c in self.items[: len(stage.rules)]))

    def moves_after(self, fused: int) -> bool:
        """Whether a constraint moves vertices after a vertex kernel that fused the first ``fused``:
        one not fused, or a fused one whose rule is not complete."""
        return fused < len(self.items) or any(not c.rule.complete for c in self.items[:fused])

    def kernels(self, fused: int = 0) -> tuple[wp.Kernel, ...]:
        """Every kernel the constraints launch themselves, the first ``fused`` fused in the vertex kernel."""
        own = (M.written_positions,)
        return own + tuple(k for j, c in enumerate(self.items) for k in c.kernels(j < fused))

    def reset(self) -> None:
        """Clear the ``constrained`` flags and each constraint's counts (once per frame)."""
        self.constrained.zero_()
        for c in self.items:
            c.reset()

    def _written(self, x: wp.array, origin: np.ndarray) -> tuple[wp.array, wp.array]:
        """(V,) vec3 the absolute float32 coordinates a run writes for ``x``, and those moved back
        to device coordinates (float32(float64(written) - origin))."""
        if self._written_arrays is None or len(self._written_arrays[0]) != len(x):
            self._written_arrays = (wp.empty_like(x), wp.empty_like(x))
        written, back = self._written_arrays
        o = wp.vec3d(*[float(c) for c in origin])
        wp.launch(M.written_positions, dim=len(x), inputs=[x, o], outputs=[written, back], device=x.device)
        return written, back

    def apply(self, x_prev: wp.array, x: wp.array, v: wp.array, *, fused: int | None = None) -> None:
        """Enforce every constraint, in step order, on the step's new positions ``x`` and
        velocities ``v``; ``x_prev``, the positions at the start of the step, satisfy them all.

        ``fused``: the step's vertex kernel has run the rules of the first ``fused`` constraints
        (and written :attr:`moved` for every vertex if a constraint moves vertices after them);
        None: no kernel of the step has (the marks are cleared first).
        """
        if fused is None:
            self.moved.zero_()
        n = fused or 0
        for j, c in enumerate(self.items):
            c.apply(x_prev, x, v, self.constrained, self.moved, fused=j < n)

    def measures(self, x: wp.array, origin: np.ndarray) -> dict:
        """Each constraint's :meth:`~Constraint.measures` of the positions ``x`` (device positions,
        relative to ``origin`` [mm]) as a run writes them (``skull_violations`` and
        ``self_intersections``, both 0 after every step), ``constrained_vertices``, then each
        constraint's :meth:`~Constraint.tallies` since :meth:`reset` (``correction_passes`` and
        ``fallback_steps`` of the self-intersection rule).

        The written coordinates are float32(float64(x) + origin), computed on the device with the
        rounding NumPy applies when the writer stores them, so the two are the same bits. The
        exact test counts the intersecting pairs among those (it depends only on differences of
        coordinates); the skull's rule sees them moved back to device coordinates, as a run
        resumed from the file would."""
        written, back = self._written(x, origin)
        out = {}
        for c in self.items:
            out.update(c.measures(written, back))
        out["constrained_vertices"] = int(self.constrained.numpy().sum())
        for c in self.items:
            out.update(c.tallies())
        return out


def _shrink_to_fit(skull: Skull, vertices: np.ndarray, origin: np.ndarray, device: str) -> tuple[np.ndarray, float]:
    """Scale (V, 3) ``vertices`` about ``origin`` by powers of SHRINK_FACTOR until none is forbidden."""
    factor = 1.0
    while factor >= SHRINK_LIMIT:
        x = wp.array(((vertices - origin) * factor).astype(np.float32), dtype=wp.vec3, device=device)
        if not skull.forbidden(x).any():
            return origin + (vertices - origin) * factor, factor
        factor *= SHRINK_FACTOR
    return vertices, 0.0


def fit_note(factor: float) -> str:
    """The note recorded (and printed by the command) when ``skull.fit = "shrink"`` scaled the mesh."""
    return f"scaled by {factor:.4g} about its centroid to fit the skull (skull.fit = \"shrink\")"


def clearance_for(params, mesh, where: str) -> float:
    """The clearance [mm] of ``[self_intersection]`` for ``mesh`` (absolute vertices): the key's
    value, or CLEARANCE_OF_SHORTEST_EDGE of the shortest edge, raised to the rounding floor.

    Raises :class:`~cortexwarp.errors.CortexwarpError` for a clearance outside its range: 0, or
    between CLEARANCE_ROUNDING_UNITS float32 rounding units of the largest absolute coordinate
    (below, the written coordinates could cross) and CLEARANCE_OF_REACH of the pair list's reach
    (above, the list could miss a pair within it).
    """
    edges = mesh.topology.edges
    lengths = np.linalg.norm(mesh.vertices[edges[:, 0]] - mesh.vertices[edges[:, 1]], axis=1)
    floor = CLEARANCE_ROUNDING_UNITS * 2.0**-24 * float(np.abs(mesh.vertices).max())
    ceiling = CLEARANCE_OF_REACH * 0.5 * float(lengths.mean())
    given = params.clearance
    clearance = max(CLEARANCE_OF_SHORTEST_EDGE * float(lengths.min()), floor) if given is None else float(given)
    if clearance == 0.0 or floor <= clearance <= ceiling:
        return clearance
    what = f"self_intersection.clearance: {clearance:.4g} mm" + (" (the default, derived from the mesh)" if given is None else "")
    raise CortexwarpError(
        f"{where}: {what} must be 0 or in [{floor:.3g}, {ceiling:.3g}] mm for {mesh.name}: at least "
        f"{CLEARANCE_ROUNDING_UNITS} float32 rounding units of its largest coordinate (so that written coordinates "
        f"cannot cross) and at most {CLEARANCE_OF_REACH:g} of half its mean edge (the reach of the pair list)"
    )


def _where(scene) -> str:
    return scene.path.name if scene.path is not None else "<scene>"


def build_constraints(scene, mesh, *, origin: np.ndarray, device: str):
    """The scene's constraints for ``mesh``, and the mesh to simulate (shrunk with ``skull.fit = "shrink"``).

    Returns ``(constraints or None, mesh, fit factor or None)``: a :class:`Constraints` of each
    type of :data:`CONSTRAINTS` whose section the scene has (None without any); the factor is
    the scale ``skull.fit = "shrink"`` applied about the centroid (None: the mesh is unchanged).
    An initial mesh that breaks a rule raises :class:`~cortexwarp.errors.CortexwarpError`
    (skull) or :class:`~cortexwarp.errors.MeshError` (self-intersection) naming how many
    vertices or pairs, and the first ones.
    """
    where = _where(scene)
    items = []
    for kind in CONSTRAINTS:
        constraint, mesh = kind.build(scene, mesh, origin=origin, device=device, where=where)
        if constraint is not None:
            items.append(constraint)
    if not items:
        return None, mesh, None
    constraints = Constraints(items, num_vertices=mesh.num_vertices, device=device)
    skull = constraints.skull
    return constraints, mesh, skull.fit_factor if skull is not None else None


def _sorted_pairs(pairs: np.ndarray) -> np.ndarray:
    """(P, 2) pairs (t, u) in lexicographic order."""
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else pairs
