"""Many worlds in one launch: B scenes stepped by the same kernels on one device.

The worlds are concatenated into one model (:meth:`Model.concatenate`): world w
owns a contiguous range of the batch's vertices, edges and triangles, found
through the prefix sums ``world_start``; one kernel thread serves one vertex
or edge of the whole batch, and one captured graph replays a frame of every
world. Each world keeps its own parameters, skull, measures and stability monitor
(with the implicit integrator its own Newton and CG iterations, with ``solver.adaptive``
its own sub-step): a world that fails stops alone, at its last good state, and the
others go on.
A world in a batch gives bit for bit the frames its scene gives alone on the
same device.
"""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from . import stability
from .device import load_kernels, resolve_device
from .constraints import Constraints, WorldSelfIntersections, WorldSkulls, build_constraints
from .errors import CortexwarpError, NumericalError, SceneError
from .kernels.measures import vertex_curvature
from .kernels.monitor import flag_non_finite_worlds, monitor_partials, monitor_totals
from .measure import MeasureEvaluator
from .model import Model, State
from .simulation import MAX_SUBSTEP_LEVEL, FrameStepper, surface_measures
from .solver import make_solver

__all__ = ["Batch", "RUNNING", "SHARED_KEYS"]

RUNNING = "running"
""":meth:`Batch.status` of a world that is still stepped."""

SHARED_KEYS = ("solver.integrator", "solver.steps_per_frame")
"""Keys every scene of a batch must give the same value: one launch sequence steps every world."""


def _scene_label(scene, w: int) -> str:
    return f"scene {w} ({scene.path})" if scene.path is not None else f"scene {w}"


_WORLD_FORMS = {
    "skull": lambda skulls, *, model, x, device: WorldSkulls(skulls, device=device),
    "self_intersection": lambda rules, *, model, x, device: WorldSelfIntersections(rules, model=model, x=x),
}
"""The batch form of each constraint a batch steps (by :attr:`~cortexwarp.constraints.Constraint.name`,
in step order), built from the worlds' own constraints (None where a world has none)."""


def _unsupported(scene) -> list[str]:
    """What a scene has that a batch cannot step yet, as ``"key: why"`` lines."""
    from .scene import MeshParams
    from .scene_mesh import _is_run_frames

    found = []
    si = scene.self_intersection
    if si is not None and si.enabled and float(si.thickness) > 0.0:
        found.append("self_intersection.thickness: a batch has no thickness repulsion yet; set it to 0 or run the scene alone")
    if isinstance(scene.mesh, MeshParams) and _is_run_frames(scene.mesh.source):
        found.append("mesh.source: a batch does not restart from a run's frames.h5 yet; run such scenes alone")
    return found


def check_scenes(scenes) -> None:
    """Raise :class:`SceneError` if ``scenes`` cannot make one batch: none given, the
    :data:`SHARED_KEYS` differ, or a scene needs what a batch does not step."""
    if not scenes:
        raise SceneError(["a batch needs at least one scene"])
    problems = []
    for key in SHARED_KEYS:
        section, name = key.split(".")
        values = [getattr(getattr(s, section), name) for s in scenes]
        if len(set(values)) > 1:
            listed = ", ".join(f"{_scene_label(s, w)}: {v!r}" for w, (s, v) in enumerate(zip(scenes, values)))
            problems.append(f"{key}: every scene of a batch must have the same value; got {listed}")
    for w, scene in enumerate(scenes):
        problems += [f"{_scene_label(scene, w)}: {line}" for line in _unsupported(scene)]
    if problems:
        raise SceneError(problems)


class Batch(FrameStepper):
    """B scenes on one device, stepped in the same kernel launches.

    Args:
        scenes: :class:`~cortexwarp.Scene` objects. They may differ in ``[mesh]`` (topology
            and size included), ``[model]`` and every ``[solver]`` key but
            :data:`SHARED_KEYS`, and ``[skull]`` (each world its own mask, surface or
            ellipsoids, or none) and ``[self_intersection]`` (each world its own rule, with its
            own clearance, pass budget and measures, or none). Not yet in a batch: the
            thickness repulsion (``self_intersection.thickness`` > 0) and a restart from a
            run's ``frames.h5`` (a :class:`SceneError` names them).
        device: "cpu", "cuda" or "cuda:N"; None: CUDA if available, else the CPU.
        graph: replay whole frames as one captured graph, as :class:`~cortexwarp.Simulation` does.

    World w of the batch gives bit for bit the positions, velocities and measures that
    ``Simulation(scenes[w])`` gives on the same device after the same calls.
    """

    def __init__(self, scenes, *, device: str | None = None, graph: bool = True):
        self.scenes = list(scenes)
        check_scenes(self.scenes)
        self.device = resolve_device(device)
        self.device_name = wp.get_device(self.device).name
        started = time.perf_counter()
        self.meshes, self._constraints, self.fit_factors, fields = [], [], [], []
        for scene in self.scenes:
            mesh = scene.build_mesh()
            fields.append(scene.model_fields(mesh))  # on the mesh as built, before any shrink
            constraints, mesh, fit = build_constraints(scene, mesh, origin=mesh.vertices.mean(axis=0), device=self.device)
            self.meshes.append(mesh)
            self._constraints.append(constraints)
            self.fit_factors.append(fit)
        """``meshes``: each world's initial :class:`~cortexwarp.TriangleMesh` (shrunk where
        ``skull.fit = "shrink"`` had to); ``fit_factors``: the scale that applied, or None."""
        worlds = [
            Model.from_mesh(mesh, scene.model, self.device, fields=f) for mesh, scene, f in zip(self.meshes, self.scenes, fields)
        ]
        self.model = Model.concatenate(worlds)
        """The batch's :class:`~cortexwarp.model.Model`; ``model.worlds`` its layout and the worlds' own models."""
        self.constraints = None
        """The worlds' constraints as the step runs them (a :class:`~cortexwarp.constraints.Constraints`
        of :class:`~cortexwarp.constraints.WorldSkulls` and
        :class:`~cortexwarp.constraints.WorldSelfIntersections`), or None when no world has one."""
        initial = self.model.state()
        items = []
        for name, form in _WORLD_FORMS.items():
            own = [c.find(name) if c is not None else None for c in self._constraints]
            if any(o is not None for o in own):
                items.append(form(own, model=self.model, x=initial.x, device=self.device))
        for w, c in enumerate(self._constraints):
            for item in c.items if c is not None else ():
                if item.name not in _WORLD_FORMS:
                    raise SceneError([f"{_scene_label(self.scenes[w], w)}: {item.name} ([{item.section}]): a batch does not step it yet; run the scene alone"])
        if items:
            self.constraints = Constraints(items, num_vertices=self.model.num_vertices, device=self.device)
            for w, c in enumerate(self._constraints):
                if c is not None:
                    c.constrained = self.constraints.constrained[self.model.worlds.vertices(w)]
                    c.moved = self.constraints.moved[self.model.worlds.vertices(w)]
        self.steps_per_frame = int(self.scenes[0].solver.steps_per_frame)
        self.dt = tuple(float(s.solver.dt) for s in self.scenes)
        """Each world's step [time]."""
        self._views = [[self.model.world_state(initial, w) for w in range(self.num_worlds)]]
        limits = []
        for w, scene in enumerate(self.scenes):
            rest = self._views[0][w].rest_length
            shortest = float(np.min(rest.numpy())) if rest.shape[0] else 0.0
            limits.append(float(scene.solver.max_step_displacement) * shortest)
        self.solver = make_solver(
            self.model, [s.solver for s in self.scenes], displacement_limit=tuple(limits), constraints=self.constraints
        )
        self._states = [initial, initial.clone(share=self.solver.constant_fields)]
        self._views.append([self.model.world_state(self._states[1], w) for w in range(self.num_worlds)])
        self._current = 0
        self._measure = [MeasureEvaluator(m) for m in worlds]
        self._flags = wp.zeros(self.num_worlds, dtype=wp.int32, device=self.device)
        self._use_graph = graph
        self._graphs: dict[tuple[int, int, int], object] = {}
        self.step_counts = [0] * self.num_worlds
        """Steps each world has done (a world that failed: up to its last good state)."""
        self._level = [0] * self.num_worlds  # each world's sub-steps: dt / 2**level (solver.adaptive)
        self._last_dt: list[float | None] = [None] * self.num_worlds  # the sub-step of each world's last checked call
        self._solver_stats = [{k: 0 for k in stats} for stats in self.solver.world_stats()]
        self._status = [RUNNING] * self.num_worlds
        self._errors: list[NumericalError | None] = [None] * self.num_worlds
        compile_started = time.perf_counter()
        monitor_kernels = (flag_non_finite_worlds, vertex_curvature, monitor_partials, monitor_totals)
        load_kernels(self.solver.kernels + monitor_kernels, self.device)
        self.compile_time = time.perf_counter() - compile_started
        """Seconds spent compiling or loading kernels and capturing graphs so far."""
        self._sums = stability.MonitorSums(
            self.model.arrays, self.model.worlds.vertex_start, self.model.worlds.edge_start, worlds, self.device
        )
        self._energy = [float(k) for k in self._sums(initial)[0]]
        self._checked_energy = list(self._energy)
        self.stable_dt = [
            stability.estimate_stable_dt(m, self._view(w), gamma=s.solver.gamma)
            for w, (m, s) in enumerate(zip(worlds, self.scenes))
        ]
        """Each world's estimated stability limit of the explicit integrator at its initial state [time]."""
        self.setup_time = time.perf_counter() - started - self.compile_time
        """Seconds spent building the worlds and moving them to the device."""

    # -- the layout -------------------------------------------------------------------

    @property
    def num_worlds(self) -> int:
        """B, the number of worlds."""
        return len(self.scenes)

    @property
    def world_start(self) -> np.ndarray:
        """(B + 1,) int64 prefix sums of the worlds' vertex counts: world w's vertices are
        ``world_start[w]:world_start[w + 1]`` of the batch."""
        return self.model.worlds.vertex_start

    def _view(self, w: int) -> State:
        """World w's part of the current state, laid out as its own model's state."""
        return self._views[self._current][w]

    def _world_model(self, w: int) -> Model:
        return self.model.worlds.models[w]

    # -- stepping -----------------------------------------------------------------

    def _running(self) -> list[int]:
        return [w for w in range(self.num_worlds) if self._status[w] == RUNNING]

    def _schedule(self, levels: tuple) -> list[tuple]:
        """The solver's dt argument (one per world) of each sub-step of one step where world w
        takes 2**levels[w] sub-steps of dt_w / 2**levels[w] (None: it is not stepped): with L the
        largest level, a step is 2**L sub-steps, and world w steps in every 2**(L - levels[w])-th
        of them and is copied unchanged in the others."""
        top = max((level for level in levels if level is not None), default=0)
        return [
            tuple(
                None if level is None or k % 2 ** (top - level) else dt / 2**level
                for dt, level in zip(self.dt, levels)
            )
            for k in range(2**top)
        ]

    def _levels(self, levels: dict[int, int]) -> tuple:
        """The :meth:`_schedule` key that steps the worlds of ``levels`` (world: level) and no other."""
        return tuple(levels.get(w) for w in range(self.num_worlds))

    def _motion_problems(self, worlds) -> dict[int, tuple[str, str]]:
        """The worlds among ``worlds`` whose state is non-finite or moved too far, with (check, detail)."""
        self._flags.zero_()
        s = self._states[self._current]
        wp.launch(
            flag_non_finite_worlds,
            dim=self.model.num_vertices,
            inputs=[self.model.worlds.vertex_world, s.x, s.v],
            outputs=[self._flags],
            device=self.device,
        )
        non_finite, moved = self._flags.numpy().copy(), self.solver.moved_too_far.numpy().copy()
        found = {}
        for w in worlds:
            if non_finite[w]:
                found[w] = ("non-finite", "positions or velocities became NaN or infinite")
            elif moved[w]:
                limit = self.solver.displacement_limits[w]
                found[w] = ("displacement", f"more than {limit:.3g} mm, solver.max_step_displacement of the shortest edge")
        return found

    def _energy_problem(self, w: int, kinetic: float, floor: float) -> tuple[str, str] | None:
        """The energy check of world w (its kinetic energy and energy floor now), as
        :class:`~cortexwarp.Simulation` runs it."""
        bound = float(self.scenes[w].solver.max_energy_growth) * max(self._energy[w], floor)
        if not kinetic <= bound:
            return "energy", (
                f"kinetic energy {kinetic:.4g} against a bound of {bound:.4g}: solver.max_energy_growth times "
                "the larger of its value at the last check and the energy floor"
            )
        self._checked_energy[w] = kinetic
        return None

    def step(self, n: int = 1, *, check: bool = True) -> None:
        """Advance every running world ``n`` steps of its own dt.

        With ``check`` (the default), each world's stability monitor runs afterwards, as
        :meth:`Simulation.step(check=True) <cortexwarp.Simulation.step>` does alone: a world
        that fails stops at its last good state with its own message (:meth:`status`,
        :meth:`error`); the others go on. A stopped world stays as it is in later calls.
        With ``solver.adaptive``, a world whose check fails (or whose Newton solve stopped
        above its tolerance) redoes the ``n`` steps from its start as sub-steps of half the
        size, as it does alone, while the worlds that passed are left as they are.
        """
        n = int(n)
        if n < 0:
            raise ValueError("n must be >= 0")
        running = self._running()
        if not running:
            return
        if self.constraints is not None:
            self.constraints.reset()
        levels = {w: self._level[w] for w in running}
        if not check:
            self._advance(n, self._levels(levels))
            for w in running:
                self.step_counts[w] += n
            return
        start = self._states[self._current].clone()
        todo, failed = running, {}
        while todo:
            self.solver.moved_too_far.zero_()
            self._advance(n, self._levels({w: levels[w] for w in todo}))
            problems = self._motion_problems(todo)
            kinetic, floors = self._sums(self._states[self._current])
            for w in todo:
                if w not in problems:
                    problem = self._energy_problem(w, float(kinetic[w]), float(floors[w]))
                    if problem is not None:
                        problems[w] = problem
            stats = self.solver.world_stats()
            redo = []
            for w in todo:
                finer = self.scenes[w].solver.adaptive and levels[w] < MAX_SUBSTEP_LEVEL
                if w in problems:
                    if finer:
                        redo.append(w)
                    else:
                        failed[w] = problems[w]
                elif finer and stats[w].get("newton_failed_steps"):
                    redo.append(w)
                else:
                    self.step_counts[w] += n
                    self._energy[w] = self._checked_energy[w]
                    self._solver_stats[w] = stats[w]
                    self._last_dt[w] = self.dt[w] / 2 ** levels[w]
                    self._level[w] = max(levels[w] - 1, 0)
            for w in redo:
                self._restore(w, start)
                levels[w] += 1
            todo = redo
        located = self._locate(start, n, {w: levels[w] for w, p in failed.items() if p[0] != "energy"})
        for w, (check_name, detail) in sorted(failed.items()):
            if check_name == "energy":
                good = State(**{k: wp.clone(v) for k, v in vars(self.model.world_state(start, w)).items()})
                bad_step = self.step_counts[w] + n
                self._view(w).assign(good)
            else:
                done, good = located[w]
                bad_step = self.step_counts[w] + done + 1
                self.step_counts[w] += done
            self._stop(w, check_name, detail, bad_step, good)

    def _restore(self, w: int, start: State) -> None:
        """Put world w back to its part of ``start`` (and clear its constraint flags), as a redone call starts alone."""
        self._view(w).assign(self.model.world_state(start, w))
        if self._constraints[w] is not None:
            self._constraints[w].reset()

    def _locate(self, start: State, n: int, levels: dict[int, int]) -> dict[int, tuple[int, State]]:
        """Replay the ``n`` steps of the worlds of ``levels`` (non-finite or moved too far; world:
        its sub-step level) from ``start``, one step at a time, the other worlds left as they are;
        for each, the number of its good steps and a copy of its last good state. Each is stopped
        at that state."""
        for w in levels:
            self._restore(w, start)
        pending, found = set(levels), {}
        for k in range(n):
            if not pending:
                break
            before = self._states[self._current].clone()
            self.solver.moved_too_far.zero_()
            self._advance(1, self._levels({w: levels[w] for w in pending}))
            for w in self._motion_problems(sorted(pending)):
                good = State(**{name: wp.clone(v) for name, v in vars(self.model.world_state(before, w)).items()})
                self._view(w).assign(good)
                self.solver.set_active(w, False)
                found[w] = (k, good)
                pending.discard(w)
        if pending:
            raise CortexwarpError(f"internal: a failure of world(s) {sorted(pending)} did not reproduce when replayed step by step")
        return found

    def _stop(self, w: int, check: str, detail: str, bad_step: int, good: State) -> None:
        solver = self.scenes[w].solver
        frame = (bad_step - 1) // self.steps_per_frame + 1
        message = stability.instability_message(
            check=check,
            step=bad_step,
            frame=frame,
            dt=self.dt[w],
            stable_dt=stability.estimate_stable_dt(self._world_model(w), good, gamma=solver.gamma),
            integrator=self.solver.name,
            detail=detail,
            adaptive=bool(solver.adaptive),
        )
        self.solver.set_active(w, False)
        self._errors[w] = NumericalError(message, step=bad_step, frame=frame, check=check)
        self._status[w] = f"failed: {message}"

    def finish(self, w: int) -> None:
        """Stop world ``w`` where it is (its run is done); :meth:`status` then says ``"completed"``."""
        if self._status[w] == RUNNING:
            self.solver.set_active(w, False)
            self._status[w] = "completed"

    # -- reading the worlds ------------------------------------------------------------

    def status(self) -> list[str]:
        """Per world: ``"running"``, ``"completed"`` (:meth:`finish`) or ``"failed: <message>"``,
        the message naming the step, the check and the options, as a single run's error does."""
        return list(self._status)

    def error(self, w: int) -> NumericalError | None:
        """The :class:`~cortexwarp.errors.NumericalError` that stopped world ``w``, or None."""
        return self._errors[w]

    def time(self, w: int) -> float:
        """Model time world ``w`` has reached [time units]: its step count times its dt."""
        return self.step_counts[w] * self.dt[w]

    def positions(self, w: int) -> np.ndarray:
        """(V_w, 3) float64 world w's current positions [mm], as :meth:`Simulation.positions`."""
        return self._view(w).x.numpy().astype(np.float64) + self._world_model(w).origin

    def velocities(self, w: int) -> np.ndarray:
        """(V_w, 3) float64 world w's current velocities [mm / time]."""
        return self._view(w).v.numpy().astype(np.float64)

    def faces(self, w: int) -> np.ndarray:
        """(T_w, 3) int32 world w's triangles (indices into its own vertices)."""
        return self.meshes[w].faces

    def measures(self, *, per_vertex: bool = False) -> list[dict]:
        """One dict per world: the measures of its current surface, as :meth:`Simulation.measures`."""
        return [self.world_measures(w, per_vertex=per_vertex) for w in range(self.num_worlds)]

    def world_measures(self, w: int, *, per_vertex: bool = False, hull=None) -> dict:
        """World w's measures alone (see :meth:`measures`; ``hull`` as in :meth:`Simulation.measures`),
        with its implicit solver's statistics and its adaptive sub-step as a single run has them."""
        result = surface_measures(
            self._measure[w], self._constraints[w], self._view(w).x, self._world_model(w).origin, per_vertex=per_vertex, hull=hull
        )
        result.update({k: v for k, v in self._solver_stats[w].items() if k != "steps"})
        if self.scenes[w].solver.adaptive:
            result["dt"] = self._last_dt[w] if self._last_dt[w] is not None else self.dt[w]
        return result

    @property
    def device_bytes(self) -> int:
        """Bytes of device memory the batch's model, states and scratch arrays hold."""
        seen, total = set(), 0

        def add(value):
            nonlocal total
            if isinstance(value, wp.array) and value.ptr is not None and value.ptr not in seen:
                seen.add(value.ptr)
                total += value.capacity

        for holder in (self.model, self.solver, *self._states, *self.model.worlds.models, *self._measure):
            for value in vars(holder).values():
                add(value)
        add(self.model.worlds.vertex_world)
        add(self.model.worlds.edge_world)
        add(self._flags)
        if self.constraints is not None:
            add(self.constraints.constrained)
            add(self.constraints.moved)
            skull = self.constraints.skull
            if skull is not None:
                add(skull.query)
            rules = self.constraints.self_intersection
            if rules is not None:
                for value in rules.correction.arrays():
                    add(value)
                for rule in rules.rules:
                    for value in vars(rule).values() if rule is not None else ():
                        add(value)
        return total
