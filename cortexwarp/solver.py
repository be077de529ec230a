"""Time integrators: ``solver.step(state_in, state_out, dt)`` advances one step.

A step never writes its input state, so two states alternate (ping-pong) and
no kernel reads what another thread of the same launch writes.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels import implicit as K
from .kernels import reduce as R
from .kernels.reduce import Dot
from .constraints import Constraints
from .kernels import plasticity
from .kernels import terms as T
from .kernels.explicit import EMPTY_STAGE, edge_kernel, force_gather_kernel, vertex_kernel
from .kernels.terms import StepTerms
from .kernels.worlds import PairForces, WorldParams
from .kernels.rest_state import refresh_kernel
from .model import Model, State

__all__ = ["ExplicitNewmarkSolver", "ImplicitNewmarkSolver", "make_solver"]


class _NewmarkSolver:
    """What both Newmark variants share: the compiled terms, the state layout, spring forces.

    Attributes:
        terms: the :class:`~cortexwarp.kernels.explicit.StepTerms` the step is compiled with;
            a term whose constant makes it vanish (stiffness 0, relaxation time inf,
            growth rate 0, damping 0) is left out of the kernels. In a batch: every term
            some world has, ``mixed`` naming those the worlds differ on.
        constant_fields: State fields the step never changes; two alternating states may share them.

    A model of several worlds (:meth:`Model.concatenate`) is stepped in the same launches:
    ``gamma`` and ``displacement_limit`` are then one value per world, and :meth:`step`
    takes one dt per world.
    """

    name = ""

    def __init__(
        self,
        model: Model,
        *,
        gamma: float | tuple[float, ...],
        displacement_limit: float | tuple[float, ...],
        constraints: Constraints | None,
        fuse: bool = False,
    ):
        self.model = model
        self.batched = model.worlds is not None
        """Whether the model is a batch of worlds (kernels indexed by world, one monitor flag per world)."""
        worlds = model.worlds.models if self.batched else (model,)
        self._world_terms = tuple(StepTerms.of(m) for m in worlds)
        self._world_gamma = _per_world(gamma, len(worlds))
        self.displacement_limits = _per_world(displacement_limit, len(worlds))
        """Each world's bound on one step's motion of a vertex [mm]."""
        self._active = [1] * len(worlds)
        self._params_cache: dict = {}
        self.constraints = constraints
        """The scene's constraint stage (:class:`~cortexwarp.constraints.Constraints`), run after
        the update and before the rest-state update; None: an unconstrained step."""
        self._runs_stage = bool(fuse)
        """Whether the step's vertex kernel runs the constraint stage: the rules it fuses, and the
        marks (``constraints.moved``) of every vertex where a constraint moves vertices after it."""
        self._fused = constraints.fusable() if constraints is not None and fuse else 0
        """How many leading constraints' rules the explicit vertex kernel applies itself."""
        self.fused = constraints.names()[: self._fused] if constraints is not None else ()
        """The names of the constraints whose rules the step's vertex kernel fuses, in step order."""
        self._stage = constraints.stage(self._fused) if constraints is not None else EMPTY_STAGE
        """The vertex kernel's :class:`~cortexwarp.kernels.stage.FusedStage`."""
        self._rest_in_step = fuse and (constraints is None or self._fused > 0)
        """Whether the step's edge kernel updates the rest state (at the unconstrained positions);
        otherwise the step updates it once the constraints are done."""
        self.gamma = self._world_gamma[0]
        """Newmark gamma (the first world's in a batch)."""
        self.displacement_limit = self.displacement_limits[0]
        """A vertex moving further than this in one step [mm] raises :attr:`moved_too_far` (the first world's in a batch)."""
        self.moved_too_far = wp.zeros(len(worlds), dtype=wp.int32, device=model.device)
        """(B,) int32 monitor flags, one per world (B = 1 alone): 1 once some step moved a vertex
        of the world further than its limit; reset by the caller."""
        self.terms = StepTerms.union(self._world_terms) if self.batched else self._world_terms[0]
        changes = {
            "x": True,
            "v": True,
            "a": True,
            "rest_length": self.terms.rest_length_changes,
            "bending_rest_length": self.terms.bending_rest_length_changes,
            "rest_area": self.terms.growth,
        }
        self.constant_fields = tuple(name for name, changed in changes.items() if not changed)
        self._updates_rest_state = self.terms.growth or self.terms.rest_length_changes or self.terms.bending_rest_length_changes
        self._rest_update = refresh_kernel(self.terms, batched=self.batched)
        self.refreshes_rest_state = (
            self._rest_in_step
            and constraints is not None
            and constraints.moves_after(self._fused)
            and (self.terms.elastic_plasticity or self.terms.bending_plasticity)
        )
        """Whether the step, having updated the rest state in its edge kernel, redoes the plastic
        rest lengths around the vertices the constraints marked in ``constraints.moved`` once they
        are done (a constraint moves vertices after the vertex kernel)."""
        self._rest_refresh = refresh_kernel(self.terms, moved=True, batched=self.batched) if self.refreshes_rest_state else None
        self._edge_kernel = edge_kernel(
            self.terms, rest_update=constraints is None or self._fused > 0, batched=self.batched
        )
        self._gather_kernel = force_gather_kernel(self.terms)
        d = model.device
        self._elastic_force = wp.empty(model.num_edges if self.terms.elastic else 0, dtype=wp.vec3, device=d)
        self._bending_force = wp.empty(model.num_edges if self.terms.bending else 0, dtype=wp.vec3, device=d)
        self._pair_forces = _pairs(self._elastic_force, self._bending_force)
        """The spring forces the edge kernel writes, as the vertex pass reads them."""

    @property
    def kernels(self) -> tuple[wp.Kernel, ...]:
        """Every kernel the step launches (to compile ahead of a run)."""
        raise NotImplementedError

    def stats(self) -> dict:
        """Solver statistics since the last call (and reset them); empty for a direct step.
        In a batch, the first world's (and every world's are reset): see :meth:`world_stats`."""
        return self.world_stats()[0]

    def world_stats(self) -> list[dict]:
        """:meth:`stats` of each world (one for a single scene), all reset."""
        return [{} for _ in self._active]

    @staticmethod
    def _decay(dt: float, tau: float) -> float:
        return plasticity.decay(dt, tau)

    def _world_params(self, w: int, dt: float | None) -> WorldParams:
        """World w's :class:`WorldParams` for a step of ``dt``; None: the world is not stepped."""
        m = self.model.worlds.models[w] if self.batched else self.model
        t = 0.0 if dt is None else dt
        p = WorldParams()
        for term in T.ALL:
            for name, value in term.params(m, t).items():
                setattr(p, name, value)
        p.dt = t
        p.gamma = self._world_gamma[w]
        p.displacement_limit = self.displacement_limits[w]
        p.terms = self._world_terms[w].bits()
        p.active = self._active[w] if dt is not None else 0
        return p

    def _per_world_params(self, make, dtype, dt):
        """``make(w, dt)`` for the step: by value alone, a device array of one per world in a
        batch (``dt`` then one per world, None for a world this step leaves as it is), kept per
        ``dt``: a captured graph reads the same array on every replay."""
        if not self.batched:
            return make(0, float(dt))
        key = (make.__name__, tuple(None if t is None else float(t) for t in dt))
        hit = self._params_cache.get(key)
        if hit is None:
            hit = wp.array([make(w, t) for w, t in enumerate(key[1])], dtype=dtype, device=self.model.device)
            self._params_cache[key] = hit
        return hit

    def params(self, dt: float | tuple[float | None, ...]):
        """The step's :class:`~cortexwarp.kernels.worlds.WorldParams` for a step of ``dt``: by value
        alone (from the model's constants as they are now), a device array of one per world in a
        batch (``dt`` then one per world; None: the world is not stepped, its state is copied),
        kept per ``dt``: a captured graph reads the same array on every replay, and
        :meth:`set_active` updates it in place."""
        return self._per_world_params(self._world_params, WorldParams, dt)

    def prepare(self, dt) -> None:
        """Make the parameter arrays of a step of ``dt`` (before a graph capture records the step)."""
        self.params(dt)

    def set_active(self, w: int, active: bool) -> None:
        """Run (True) or stop (False) world ``w`` of a batch: a stopped world's state stays as it is."""
        self._active[w] = int(active)
        for (kind, key), array in self._params_cache.items():
            if kind == self._world_params.__name__:
                fresh = wp.array(
                    [self._world_params(v, t) for v, t in enumerate(key)], dtype=WorldParams, device=self.model.device
                )
                wp.copy(array, fresh)

    def _constrain_and_update_rest_state(self, state_in: State, state_out: State, dt: float) -> None:
        """The step's end after the update: the constraint stage (if any), then the rest state at
        the final positions: updated, or, where the edge kernel updated it, refreshed around the
        vertices the constraints moved."""
        c = self.constraints
        if c is not None:
            c.apply(state_in.x, state_out.x, state_out.v, fused=self._fused if self._runs_stage else None)
        if self.refreshes_rest_state:
            self._refresh_rest_state(state_in, state_out, dt)
        elif not self._rest_in_step:
            self._update_rest_state(state_in, state_out, dt)

    def _refresh_rest_state(self, state_in: State, state_out: State, dt: float) -> None:
        """The plastic rest lengths of the springs and flaps with a vertex the constraints moved
        (``constraints.moved``), at the final positions (``kernels/rest_state.py``, :func:`refresh_kernel`)."""
        m = self.model
        wp.launch(
            self._rest_refresh,
            dim=m.num_edges,
            inputs=[
                m.arrays,
                self.params(dt),
                state_out.x,
                state_in.rest_length,
                state_in.bending_rest_length,
                state_in.rest_area,
                self.constraints.moved,
            ],
            outputs=[state_out.rest_length, state_out.bending_rest_length, state_out.rest_area],
            device=m.device,
        )

    def _update_rest_state(self, state_in: State, state_out: State, dt: float) -> None:
        """The rest-state update at ``state_out.x`` (``kernels/rest_state.py``)."""
        m = self.model
        if not self._updates_rest_state:
            return
        wp.launch(
            self._rest_update,
            dim=m.num_edges,
            inputs=[
                m.arrays,
                self.params(dt),
                state_out.x,
                state_in.rest_length,
                state_in.bending_rest_length,
                state_in.rest_area,
                None,
            ],
            outputs=[state_out.rest_length, state_out.bending_rest_length, state_out.rest_area],
            device=m.device,
        )

    def _end_kernels(self) -> tuple[wp.Kernel, ...]:
        """The kernels of the step's end (:meth:`_constrain_and_update_rest_state`)."""
        rest = (self._rest_refresh,) if self.refreshes_rest_state else () if self._rest_in_step else (self._rest_update,)
        return rest + (self.constraints.kernels(self._fused) if self.constraints is not None else ())

    def _launch_edges(self, state_in: State, rest_out: State, dt: float) -> None:
        m = self.model
        wp.launch(
            self._edge_kernel,
            dim=m.num_edges,
            inputs=[
                m.arrays,
                self.params(dt),
                state_in.x,
                state_in.v,
                state_in.a,
                state_in.rest_length,
                state_in.bending_rest_length,
                state_in.rest_area,
            ],
            outputs=[
                rest_out.rest_length,
                rest_out.bending_rest_length,
                rest_out.rest_area,
                self._elastic_force,
                self._bending_force,
            ],
            device=m.device,
        )

    def spring_forces(self, state: State) -> np.ndarray:
        """(V, 3) float64 elastic plus bending spring forces at ``state.x`` (no damping).

        Evaluated by the explicit step's own edge kernel with dt = 0 (so x~ = x), its
        rest-state output going to a scratch copy, then gathered like the step does.
        """
        m = self.model
        self._launch_edges(state, state.clone(), 0.0)
        out = wp.empty(m.num_vertices, dtype=wp.vec3, device=m.device)
        wp.launch(
            self._gather_kernel,
            dim=m.num_vertices,
            inputs=[
                m.vertex_edge_start,
                m.vertex_edges,
                m.vertex_flap_start,
                m.vertex_flaps,
                self._elastic_force,
                self._bending_force,
            ],
            outputs=[out],
            device=m.device,
        )
        return out.numpy().astype(np.float64)


class ExplicitNewmarkSolver(_NewmarkSolver):
    """Explicit Newmark (beta = 0), the default integrator: two fused launches a step.

    Args:
        model: the :class:`~cortexwarp.model.Model` to integrate.
        gamma: Newmark gamma in [1/2, 1]; 1/2 (the default) is the central-difference scheme.
    """

    name = "newmark-explicit"

    def __init__(self, model: Model, *, gamma: float, displacement_limit: float, constraints: Constraints | None = None):
        super().__init__(model, gamma=gamma, displacement_limit=displacement_limit, constraints=constraints, fuse=True)
        self._vertex_kernel = vertex_kernel(self.terms, stage=self._stage, batched=self.batched)
        self._stage_arg = constraints.stage_arg(self._stage) if constraints is not None else self._stage.arg(None, None)
        """The vertex kernel's constraint argument (the fused rules' arguments and the marks)."""

    @property
    def kernels(self) -> tuple[wp.Kernel, ...]:
        return (self._edge_kernel, self._vertex_kernel, *self._end_kernels())

    def step(self, state_in: State, state_out: State, dt: float) -> None:
        """Advance ``state_in`` by ``dt`` (one per world in a batch) into ``state_out`` (two
        launches, and those of the constraints that run after the vertex kernel and of the
        rest-state refresh or update after them; no host synchronisation)."""
        m = self.model
        self._launch_edges(state_in, state_out, dt)
        wp.launch(
            self._vertex_kernel,
            dim=m.num_vertices,
            inputs=[
                m.arrays,
                self.params(dt),
                state_in.x,
                state_in.v,
                state_in.a,
                state_in.rest_area,
                state_in.rest_length,
                state_in.bending_rest_length,
                self._pair_forces,
            ],
            outputs=[
                state_out.x,
                state_out.v,
                state_out.a,
                state_out.rest_area,
                state_out.rest_length,
                state_out.bending_rest_length,
                self.moved_too_far,
                self._stage_arg,
            ],
            device=m.device,
        )
        if self.constraints is not None:
            self._constrain_and_update_rest_state(state_in, state_out, dt)


class ImplicitNewmarkSolver(_NewmarkSolver):
    """Implicit Newmark (beta > 0): Newton iterations on a_{n+1}, matrix-free PCG for each solve.

    Every argument is required; the defaults live in the scene (``cortexwarp.scene.SolverParams``).
    In a batch (:meth:`Model.concatenate`) each may be one value per world.

    Args:
        model: the :class:`~cortexwarp.model.Model` to integrate.
        beta: Newmark beta in (0, 1/2]; 1/4 with gamma = 1/2 is the average-acceleration
            (trapezoidal) method: unconditionally stable, no numerical damping.
        gamma: Newmark gamma in [1/2, 1].
        newton_tolerance: the Newton solve stops when |R| <= tolerance * (|F_s| + |M a|), or
            when its last correction moved no vertex by more than float32 rounding of its
            coordinates (see ``kernels/implicit.py``).
        newton_max_iterations: Newton iterations at most per step; a step that stops above
            its tolerance is counted in :meth:`stats`.
        cg_tolerance: each linear solve stops when its preconditioned residual has fallen
            by this factor.
        cg_max_iterations: CG iterations at most per linear solve.

    The loops run on the device (``wp.capture_while``): nothing in a step waits for the host.
    In a batch every world iterates to its own tolerance in the same launches; a world that
    has stopped is skipped while the others go on. The method is in ``kernels/implicit.py``.
    """

    name = "newmark-implicit"

    def __init__(
        self,
        model: Model,
        *,
        beta: float | tuple[float, ...],
        gamma: float | tuple[float, ...],
        newton_tolerance: float | tuple[float, ...],
        newton_max_iterations: int | tuple[int, ...],
        cg_tolerance: float | tuple[float, ...],
        cg_max_iterations: int | tuple[int, ...],
        displacement_limit: float | tuple[float, ...],
        constraints: Constraints | None = None,
    ):
        super().__init__(model, gamma=gamma, displacement_limit=displacement_limit, constraints=constraints)
        B = len(self._active)
        self._beta = _per_world(beta, B)
        self._newton_tolerance = _per_world(newton_tolerance, B)
        self._newton_max_iterations = tuple(int(n) for n in _per_world(newton_max_iterations, B))
        self._cg_tolerance = _per_world(cg_tolerance, B)
        self._cg_max_iterations = tuple(int(n) for n in _per_world(cg_max_iterations, B))
        self.beta = self._beta[0]
        """Newmark beta (the first world's in a batch)."""
        skulls = constraints.skull if self.batched and constraints is not None else None
        self._skulls = skulls
        """In a batch with skulls (the first constraint of its stage), the
        :class:`~cortexwarp.constraints.WorldSkulls` whose rules the step's finish applies, marking
        every vertex; the later constraints run after it. None: every constraint runs after the step."""
        self._k = K.implicit_kernels(
            self.terms, batched=self.batched, skull=skulls.skull_rule if skulls is not None else None
        )
        d, V = model.device, model.num_vertices
        vec = lambda: wp.zeros(V, dtype=wp.vec3, device=d)  # noqa: E731
        self._x_pred, self._v_pred = vec(), vec()
        self._residual_vec, self._force, self._inertia = vec(), vec(), vec()
        self._r, self._z, self._p, self._q, self._delta = vec(), vec(), vec(), vec(), vec()
        self._mass = wp.zeros(V, dtype=wp.float32, device=d)
        self._pinv = wp.zeros(V, dtype=wp.mat33, device=d)
        self._elastic_y = wp.zeros_like(self._elastic_force)
        self._bending_y = wp.zeros_like(self._bending_force)
        self._pair_products = _pairs(self._elastic_y, self._bending_y)
        self._direction = vec() if self._k.direction is not None else None
        """The CG direction, for the tangents that read other vertices' (``kernels/implicit.py``, ``cg_direction``)."""
        """The springs' per-edge products H (p_i - p_j), as the tangent kernel gathers them."""
        per_world = lambda dtype: wp.zeros(B, dtype=dtype, device=d)  # noqa: E731
        self._rr, self._ff, self._mm, self._rz, self._pq, self._rz_new = (per_world(wp.float32) for _ in range(6))
        self._dot = Dot(d, model.worlds.vertex_start if self.batched else (0, V))
        loop = K.NewtonLoop()
        loop.scalars = wp.zeros((B, K.NUM_SCALARS), dtype=wp.float32, device=d)
        loop.counters = wp.zeros((B, K.NUM_COUNTERS), dtype=wp.int32, device=d)
        loop.newton_state, loop.cg_active, loop.correction_above_rounding = (per_world(wp.int32) for _ in range(3))
        loop.newton_loop, loop.cg_loop = wp.zeros(1, dtype=wp.int32, device=d), wp.zeros(1, dtype=wp.int32, device=d)
        self._loop = loop
        """The Newton and CG loops' state on the device (:class:`~cortexwarp.kernels.implicit.NewtonLoop`)."""

    def _newton_params(self, w: int, dt: float | None) -> K.NewtonParams:
        """World w's :class:`~cortexwarp.kernels.implicit.NewtonParams` for a step of ``dt`` (None: not stepped)."""
        t = 0.0 if dt is None else dt
        gamma_dt = self._world_gamma[w] * t
        model = self.model.worlds.models[w] if self.batched else self.model
        n = K.NewtonParams()
        n.beta = self._beta[w]
        n.h = self._beta[w] * t * t
        n.gamma_dt = gamma_dt
        n.mass_scale = 1.0
        for term in K.TERMS:  # the mass_scale roles' product, in float64 on the host
            if hasattr(term, "host_mass_scale") and self._world_terms[w].runs(term):
                n.mass_scale *= term.host_mass_scale(model, gamma_dt)
        n.newton_tolerance = self._newton_tolerance[w]
        n.newton_max_iterations = self._newton_max_iterations[w]
        n.cg_tolerance_squared = self._cg_tolerance[w] ** 2
        n.cg_max_iterations = self._cg_max_iterations[w]
        return n

    def newton_params(self, dt):
        """The step's :class:`~cortexwarp.kernels.implicit.NewtonParams`, as :meth:`params` gives its ``WorldParams``."""
        return self._per_world_params(self._newton_params, K.NewtonParams, dt)

    def prepare(self, dt) -> None:
        self.params(dt)
        self.newton_params(dt)

    @property
    def kernels(self) -> tuple[wp.Kernel, ...]:
        return (*(k for k in self._k if k is not None), *self._end_kernels(), R.dot_partials, R.sum_groups, R.sum_final)

    def world_stats(self) -> list[dict]:
        """Since the last call, per world: steps, the largest final relative Newton residual, steps
        whose solve stopped above its tolerance, the most Newton iterations of a step, CG
        iterations. Reading them synchronises with the device; the run does it once per frame."""
        loop = self._loop
        s, c = loop.scalars.numpy().copy(), loop.counters.numpy().copy()  # on the CPU numpy() is a view
        loop.scalars.zero_()
        loop.counters.zero_()
        return [
            {
                "steps": int(c[w, K.STEPS]),
                "newton_residual": float(s[w, K.MAX_RESIDUAL]),
                "newton_failed_steps": int(c[w, K.FAILED_STEPS]),
                "newton_iterations": int(c[w, K.MAX_NEWTON]),
                "cg_iterations": int(c[w, K.CG_TOTAL]),
            }
            for w in range(len(self._active))
        ]

    def step(self, state_in: State, state_out: State, dt) -> None:
        """Advance ``state_in`` by ``dt`` (one per world in a batch, None for a world left as it is)
        into ``state_out``; the Newton and CG loops stay on the device."""
        m, d, k, c, loop = self.model, self.model.device, self._k, self.constraints, self._loop
        B = len(self._active)
        params, newton = self.params(dt), self.newton_params(dt)
        a = state_out.a
        wp.launch(
            k.predict,
            dim=m.num_vertices,
            inputs=[m.arrays, params, newton, loop, state_in.x, state_in.v, state_in.a, state_in.rest_area],
            outputs=[self._x_pred, self._v_pred, self._mass, a],
            device=d,
        )
        lengths = [state_in.rest_length, state_in.bending_rest_length]
        inner = self._dot

        def cg_iteration():
            if k.direction is not None:
                wp.launch(
                    k.direction, dim=m.num_vertices, inputs=[m.arrays, loop, self._z, self._p], outputs=[self._direction], device=d
                )
            wp.launch(
                k.hessian,
                dim=m.num_edges,
                inputs=[m.arrays, params, newton, loop, self._x_pred, a, *lengths, self._z, self._p],
                outputs=[self._elastic_y, self._bending_y],
                device=d,
            )
            wp.launch(
                k.tangent,
                dim=m.num_vertices,
                inputs=[
                    m.arrays, params, newton, loop, self._mass, self._x_pred, a, self._z, self._pair_products,
                    self._direction, self._p,
                ],
                outputs=[self._q],
                device=d,
            )
            inner(self._p, self._q, self._pq, loop.cg_active)
            wp.launch(k.step_length, dim=B, inputs=[loop, self._pq], device=d)
            wp.launch(
                k.cg_update,
                dim=m.num_vertices,
                inputs=[m.arrays, loop, self._pinv, self._p, self._q, self._delta, self._r],
                outputs=[self._z],
                device=d,
            )
            inner(self._r, self._z, self._rz_new, loop.cg_active)
            wp.launch(k.cg_check, dim=B, inputs=[newton, self._rz_new, loop], device=d)

        def newton_iteration():
            wp.launch(
                k.forces,
                dim=m.num_edges,
                inputs=[m.arrays, params, newton, loop, self._x_pred, a, *lengths],
                outputs=[self._elastic_force, self._bending_force],
                device=d,
            )
            wp.launch(
                k.residual,
                dim=m.num_vertices,
                inputs=[
                    m.arrays, params, newton, loop, self._x_pred, self._v_pred, self._mass, a, *lengths, self._pair_forces,
                ],
                outputs=[
                    self._residual_vec, self._force, self._inertia, self._pinv, self._r, self._z, self._p, self._delta,
                ],
                device=d,
            )
            running = loop.newton_state
            inner(self._residual_vec, self._residual_vec, self._rr, running)
            inner(self._force, self._force, self._ff, running)
            inner(self._inertia, self._inertia, self._mm, running)
            inner(self._r, self._z, self._rz, running)
            wp.launch(k.newton_check, dim=B, inputs=[newton, self._rr, self._ff, self._mm, self._rz, loop], device=d)
            wp.capture_while(loop.cg_loop, cg_iteration)
            wp.launch(
                k.newton_apply,
                dim=m.num_vertices,
                inputs=[m.arrays, newton, loop, self._x_pred, self._delta],
                outputs=[a],
                device=d,
            )

        wp.launch(k.newton_start, dim=B, inputs=[params, loop], device=d)
        wp.capture_while(loop.newton_loop, newton_iteration)
        wp.launch(
            k.finish,
            dim=m.num_vertices,
            inputs=[
                m.arrays, params, newton, state_in.x, state_in.v, self._x_pred, self._v_pred, a,
                self._skulls.query if self._skulls is not None else 0,
            ],
            outputs=[
                state_out.x, state_out.v, self.moved_too_far,
                *((c.constrained, c.moved) if self._skulls is not None else (None, None)),
            ],
            device=d,
        )
        if self._skulls is not None:
            c.apply(state_in.x, state_out.x, state_out.v, fused=1)  # the skulls ran in the finish
            self._update_rest_state(state_in, state_out, dt)
        else:
            self._constrain_and_update_rest_state(state_in, state_out, dt)


def _pairs(elastic: wp.array, bending: wp.array) -> PairForces:
    pairs = PairForces()
    pairs.elastic = elastic
    pairs.bending = bending
    return pairs


def _per_world(value, count: int) -> tuple[float, ...]:
    values = tuple(float(v) for v in value) if np.ndim(value) else (float(value),) * count
    if len(values) != count:
        raise ValueError(f"{len(values)} values for {count} worlds")
    return values


def make_solver(model: Model, solver, *, displacement_limit, constraints: Constraints | None = None) -> _NewmarkSolver:
    """The solver a scene's ``[solver]`` section asks for (``solver`` has its keys as attributes).

    ``displacement_limit`` [mm] is the step monitor's bound on how far a vertex may move in one step;
    ``constraints`` the scene's :class:`~cortexwarp.constraints.Constraints` (None: none). For a
    batch (:meth:`Model.concatenate`), ``solver`` is a list of each world's section and
    ``displacement_limit`` one bound per world; the worlds share ``integrator``.
    """
    sections = list(solver) if model.worlds is not None else [solver]
    values = lambda key: tuple(getattr(s, key) for s in sections) if model.worlds is not None else getattr(solver, key)  # noqa: E731
    if sections[0].integrator == "newmark-implicit":
        return ImplicitNewmarkSolver(
            model,
            beta=values("beta"),
            gamma=values("gamma"),
            newton_tolerance=values("newton_tolerance"),
            newton_max_iterations=values("newton_max_iterations"),
            cg_tolerance=values("cg_tolerance"),
            cg_max_iterations=values("cg_max_iterations"),
            displacement_limit=displacement_limit,
            constraints=constraints,
        )
    return ExplicitNewmarkSolver(model, gamma=values("gamma"), displacement_limit=displacement_limit, constraints=constraints)
