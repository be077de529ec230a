"""The library's simulation object: a scene on a device, stepped from Python."""

from __future__ import annotations

import dataclasses
import numbers
import time

import numpy as np
import warp as wp

from . import stability
from .checkpoint import SimulationState, restart_of
from .constraints import build_constraints
from .device import load_kernels, resolve_device
from .errors import CortexwarpError, NumericalError
from .kernels.measures import vertex_curvature
from .kernels.monitor import flag_non_finite, monitor_partials, monitor_totals
from .measure import MeasureEvaluator
from .model import Model, State
from .solver import make_solver

MAX_SUBSTEP_LEVEL = 6
"""Adaptive sub-stepping halves dt at most this many times (to dt / 64)."""

GRAPH_CHUNK = 128
"""Steps one captured graph holds at most. A frame replays whole chunks and one graph of the
rest, so capture memory (about 10 KB per recorded step on the CPU) is bounded, whatever
``steps_per_frame`` is."""


__all__ = ["FrameStepper", "Simulation", "SimulationState", "Frame", "PendingSteps"]

_DEVICE_FIELDS = ("x", "v", "a", "rest_length", "bending_rest_length", "rest_area")
_PARAMETERS = ("growth_rate", "carrying_capacity")


@dataclasses.dataclass(frozen=True)
class Frame:
    """What :meth:`Simulation.frames` yields after each frame's steps.

    Attributes:
        index: the frame reached (steps done / steps_per_frame; 0 is the initial mesh).
        step: steps done.
        time: model time reached.
    """

    index: int
    step: int
    time: float


@dataclasses.dataclass(frozen=True)
class PendingSteps:
    """Steps :meth:`Simulation.begin_step` launched, for :meth:`Simulation.end_step`: ``n`` steps
    at sub-step level ``level``, from the device copy ``state`` at parity ``parity``."""

    n: int
    level: int
    state: State
    parity: int


def _whole_steps(n) -> int:
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
        raise CortexwarpError(f"step: n must be a whole number of steps >= 0, got {n!r}")
    return int(n)


def surface_measures(
    evaluator: MeasureEvaluator, constraints, x: wp.array, origin: np.ndarray, *, per_vertex: bool, hull=None
) -> dict:
    """The measures of device positions ``x`` (relative to ``origin`` [mm]): the surface's from
    ``evaluator`` (``hull``: see :meth:`Simulation.measures`), and with ``constraints`` theirs,
    with ``per_vertex`` also the (V,) float64 ``constrained`` flags (1.0 for each vertex a
    constraint moved or held since their reset)."""
    result = evaluator(x, per_vertex=per_vertex, hull=hull)
    if constraints is not None:
        result.update(constraints.measures(x, origin))
        if per_vertex:
            result["constrained"] = constraints.constrained.numpy().astype(np.float64)
    return result


class FrameStepper:
    """Two alternating states stepped by a solver, in plain launches or in captured graphs of
    at most :data:`GRAPH_CHUNK` steps; the base of :class:`Simulation` and :class:`~cortexwarp.Batch`.

    Needs ``solver``, ``device``, ``steps_per_frame``, ``_states``, ``_current`` (the parity),
    ``_graphs`` (a dict), ``_use_graph`` and ``compile_time``, and :meth:`_schedule`.
    """

    def _schedule(self, level) -> list:
        """The solver's dt argument for each sub-step of one step at sub-step level ``level``
        (a hashable key: dt / 2**level alone, one level per world in a batch)."""
        raise NotImplementedError

    def _launch_steps(self, n: int, schedule: list) -> None:
        """``n`` sub-steps, sub-step k with the solver argument ``schedule[k % len(schedule)]``."""
        for k in range(n):
            src, dst = self._states[self._current], self._states[1 - self._current]
            self.solver.step(src, dst, schedule[k % len(schedule)])
            self._current = 1 - self._current

    def _graph(self, count: int, level):
        """The captured graph of ``count`` sub-steps at ``level`` from the current parity."""
        key = (level, self._current, count)
        graph = self._graphs.get(key)
        if graph is None:
            started = time.perf_counter()
            start = self._current
            schedule = self._schedule(level)
            for dt in schedule:  # a batch's parameter arrays exist before the capture reads them
                self.solver.prepare(dt)
            wp.capture_begin(device=self.device)
            try:
                self._launch_steps(count, schedule)
            finally:
                graph = wp.capture_end(device=self.device)
            self._current = start  # capture recorded the launches without running them
            self._graphs[key] = graph
            self.compile_time += time.perf_counter() - started
        return graph

    def _advance(self, n: int, level=0) -> None:
        """n steps, each as the sub-steps of :meth:`_schedule` at ``level``."""
        schedule = self._schedule(level)
        substeps = len(schedule)
        if self._use_graph and n >= self.steps_per_frame:
            chunks, rest = divmod(self.steps_per_frame * substeps, GRAPH_CHUNK)
            for _ in range(n // self.steps_per_frame):
                for count in (GRAPH_CHUNK,) * chunks + ((rest,) if rest else ()):
                    wp.capture_launch(self._graph(count, level))
                    self._current = (self._current + count) % 2
            n %= self.steps_per_frame
        self._launch_steps(n * substeps, schedule)


class Simulation(FrameStepper):
    """A scene's model and state on one device.

    Args:
        scene: a :class:`~cortexwarp.Scene`.
        device: "cpu", "cuda" or "cuda:N"; None: CUDA if available, else the CPU.
        graph: replay whole frames (``steps_per_frame`` steps) as captured graphs of at
            most :data:`GRAPH_CHUNK` steps each (CUDA graphs on a GPU, Warp's recorded
            launch stream on the CPU). The result is bit for bit the same as with plain
            launches.

    ``dt``, ``steps_per_frame`` and the model's parameters are read-only: the kernels and
    graphs are built for them. Change them in the scene and build a new Simulation; only
    the growth rate and the carrying capacity, device arrays the step reads, change between
    frames (:meth:`set_parameters`).

    A run on one device is repeatable bit for bit: no step has an order-dependent reduction
    (docs/model.md, *Repeatability*).
    """

    def __init__(self, scene, *, device: str | None = None, graph: bool = True):
        self.device = resolve_device(device)
        self.device_name = wp.get_device(self.device).name
        self.scene = scene
        self.mesh = scene.build_mesh()
        fields = scene.model_fields(self.mesh)  # per-triangle fields on the mesh as built, before any shrink
        self.repair = None
        """The :class:`~cortexwarp.repair.RepairResult` of ``[self_intersection] initial = "repair"``, or None."""
        si = scene.self_intersection
        if si is not None and si.enabled and si.initial == "repair":
            from .repair import default_clearance, repair_self_intersections

            self.repair = repair_self_intersections(self.mesh, clearance=default_clearance(si), device=self.device)
            self.mesh = self.repair.mesh
        solver = scene.solver
        self._dt = float(solver.dt)
        self._steps_per_frame = int(solver.steps_per_frame)
        started = time.perf_counter()
        self.constraints, self.mesh, self.fit_factor = build_constraints(
            scene, self.mesh, origin=self.mesh.vertices.mean(axis=0), device=self.device
        )
        """The scene's :class:`~cortexwarp.constraints.Constraints` (None without [skull] and
        [self_intersection]); ``mesh`` is the initial mesh, shrunk if ``skull.fit = "shrink"`` had to."""
        # fit_factor: the scale ``skull.fit = "shrink"`` applied about the centroid, or None.
        self.model = Model.from_mesh(self.mesh, scene.model, self.device, fields=fields)
        initial = self.model.state()
        shortest_edge = float(np.min(initial.rest_length.numpy())) if self.model.num_edges else 0.0
        self.solver = make_solver(
            self.model,
            solver,
            displacement_limit=float(solver.max_step_displacement) * shortest_edge,
            constraints=self.constraints,
        )
        self._solver_stats = {k: 0 for k in self.solver.stats()}
        self._states = [initial, initial.clone(share=self.solver.constant_fields)]
        self._current = 0
        self._measure = MeasureEvaluator(self.model)
        self._flag = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._use_graph = graph
        self._graphs: dict[tuple[int, int, int], object] = {}
        """Captured graphs by (sub-step level, starting parity, sub-steps recorded)."""
        self.step_count = 0
        self.max_energy_growth = float(solver.max_energy_growth)
        self.adaptive = bool(solver.adaptive)
        self._level = 0  # sub-steps of dt / 2**level
        self.dt_history: list[tuple[int, float]] = []
        """(step count after a checked call, sub-step size it used) for every ``step(check=True)``."""
        compile_started = time.perf_counter()
        monitor_kernels = (flag_non_finite, vertex_curvature, monitor_partials, monitor_totals)
        load_kernels(self.solver.kernels + monitor_kernels, self.device)
        self.compile_time = time.perf_counter() - compile_started
        """Seconds spent compiling or loading kernels and capturing graphs so far."""
        self._sums = stability.MonitorSums.alone(self.model)
        self._energy = float(self._sums(initial)[0][0])
        self._checked_energy = self._energy
        self.stable_dt = stability.estimate_stable_dt(self.model, initial, gamma=self.solver.gamma)
        """Estimated stability limit of the explicit integrator at the initial state [time]."""
        self.restart = restart_of(scene, self.mesh, exact=self.fit_factor is None and getattr(scene.mesh, "scale", 1.0) == 1.0)
        """Where a scene whose mesh is another run's frame starts from (:class:`~cortexwarp.checkpoint.Restart`),
        else None; with that frame's checkpoint the state starts as it was there (velocities,
        accelerations, rest state), at step 0 and with this scene's parameters."""
        if self.restart is not None and self.restart.checkpoint is not None:
            saved = self.restart.checkpoint.state
            own = {name: getattr(self.model, f"{name}_host").copy() for name in _PARAMETERS}
            self.set_state(dataclasses.replace(saved, step=0, last_dt=None, solver_stats={}, **own))
        self.setup_time = time.perf_counter() - started - self.compile_time
        """Seconds spent building the model and moving it to the device."""

    # -- stepping -----------------------------------------------------------------

    @property
    def dt(self) -> float:
        """Step size [time] (``solver.dt``; read-only)."""
        return self._dt

    @property
    def steps_per_frame(self) -> int:
        """Steps per output frame (``solver.steps_per_frame``; read-only)."""
        return self._steps_per_frame

    @property
    def device_state(self) -> State:
        """The current :class:`~cortexwarp.model.State` (device arrays; read, don't keep);
        :meth:`state` is a host copy."""
        return self._states[self._current]

    @property
    def terms(self) -> tuple[str, ...]:
        """Names of the physics terms and constraints the step runs, in step order."""
        return self.solver.terms.names() + (self.constraints.names() if self.constraints else ())

    @property
    def time(self) -> float:
        """Model time [time units] reached: step_count * dt."""
        return self.step_count * self.dt

    def _schedule(self, level: int) -> list[float]:
        return [self.dt / 2**level] * 2**level

    def _problem(self, *, energy: bool = True) -> tuple[str, str] | None:
        """The first monitor check that fails for the current state, as (check, detail), or None.

        The energy of a state that passes is kept as ``_checked_energy``; the caller makes
        it the reference of the next check once it accepts the state.
        """
        self._flag.zero_()
        s = self.device_state
        wp.launch(flag_non_finite, dim=self.model.num_vertices, inputs=[s.x, s.v], outputs=[self._flag], device=self.device)
        if int(self._flag.numpy()[0]):
            return "non-finite", "positions or velocities became NaN or infinite"
        if int(self.solver.moved_too_far.numpy()[0]):
            limit = self.solver.displacement_limit
            return "displacement", f"more than {limit:.3g} mm, solver.max_step_displacement of the shortest edge"
        if not energy:
            return None
        kinetics, floors = self._sums(s)
        kinetic = float(kinetics[0])
        bound = self.max_energy_growth * max(self._energy, float(floors[0]))
        if not kinetic <= bound:
            return "energy", (
                f"kinetic energy {kinetic:.4g} against a bound of {bound:.4g}: solver.max_energy_growth times "
                "the larger of its value at the last check and the energy floor"
            )
        self._checked_energy = kinetic
        return None

    def _restore(self, state: State, parity: int) -> None:
        self._current = parity
        self.device_state.assign(state)
        self.solver.moved_too_far.zero_()
        if self.constraints is not None:
            self.constraints.reset()
        self.solver.stats()

    def _locate(self, start: State, parity: int, n: int, level: int) -> tuple[int, State]:
        """Replay from ``start`` one step at a time; the number of good steps and the last good state."""
        self._restore(start, parity)
        for k in range(n):
            good = self.device_state.clone()
            self._advance(1, level)
            if self._problem(energy=False) is not None:
                return k, good
        return n, self.device_state.clone()

    def step(self, n: int = 1, *, check: bool = False) -> None:
        """Advance ``n`` steps of size dt.

        With ``check``, the stability monitor runs afterwards (one host synchronisation):
        NaN or infinity, a vertex that moved more than ``solver.max_step_displacement`` of
        the shortest edge in one step, and the kinetic energy against
        ``solver.max_energy_growth`` times the larger of its value at the last check and
        the energy floor (:mod:`cortexwarp.stability`). Kinetic, not total: growth and
        plasticity legitimately pump spring energy into the surface, while an unstable
        step shows as runaway motion. If a check fails, or an implicit
        Newton solve stops above its tolerance, and ``solver.adaptive`` is on, the ``n``
        steps are redone from a copy as sub-steps of half the size (down to dt / 64;
        there, unconverged Newton solves are accepted and counted); each checked call
        that succeeds lets the next one try a sub-step twice as large. Otherwise the state is left after the last good
        step and :class:`~cortexwarp.errors.NumericalError` is raised, naming the step,
        the check, the estimated stable dt and the options.
        """
        if not check:
            n = _whole_steps(n)
            if self.constraints is not None:
                self.constraints.reset()
            self._advance(n, self._level)
            self.step_count += n
            return
        self.end_step(self.begin_step(n))

    def begin_step(self, n: int) -> "PendingSteps":
        """The first half of ``step(n, check=True)``: launch the steps from a copy of the state,
        with no host synchronisation on a GPU, so that the host can work (write the last frame)
        while the device steps. :meth:`end_step` with what it returns checks them; call
        nothing else on the simulation in between."""
        n = _whole_steps(n)
        if self.constraints is not None:
            self.constraints.reset()
        pending = PendingSteps(n, self._level, self.device_state.clone(), self._current)
        self.solver.moved_too_far.zero_()
        self._advance(n, pending.level)
        return pending

    def end_step(self, pending: "PendingSteps") -> None:
        """The second half of ``step(n, check=True)``: wait for the steps :meth:`begin_step`
        launched and run the stability monitor on them (redone as sub-steps, or
        :class:`~cortexwarp.errors.NumericalError`, as :meth:`step` says)."""
        n, level = pending.n, pending.level
        while True:
            problem = self._problem()
            if problem is None:
                stats = self.solver.stats()
                if not (self.adaptive and stats.get("newton_failed_steps") and level < MAX_SUBSTEP_LEVEL):
                    break
            elif not (self.adaptive and level < MAX_SUBSTEP_LEVEL):
                self._fail(problem, pending.state, pending.parity, n, level)
            self._restore(pending.state, pending.parity)
            level += 1
            self.solver.moved_too_far.zero_()
            self._advance(n, level)
        self.step_count += n
        self._energy = self._checked_energy
        self._solver_stats = stats
        self.dt_history.append((self.step_count, self.dt / 2**level))
        self._level = max(level - 1, 0)

    def _fail(self, problem: tuple[str, str], start: State, parity: int, n: int, level: int):
        check, detail = problem
        if check == "energy":
            good, bad_step = start, self.step_count + n  # checked once per call: the call's last step
            self._restore(start, parity)
        else:
            done, good = self._locate(start, parity, n, level)
            if done == n:
                raise CortexwarpError(f"internal: a {check} failure did not reproduce when replayed step by step")
            bad_step = self.step_count + done + 1
            self._restore(good, self._current)
            self.step_count += done
        frame = (bad_step - 1) // self.steps_per_frame + 1
        message = stability.instability_message(
            check=check,
            step=bad_step,
            frame=frame,
            dt=self.dt,
            stable_dt=stability.estimate_stable_dt(self.model, good, gamma=self.solver.gamma),
            integrator=self.solver.name,
            detail=detail,
            adaptive=self.adaptive,
        )
        raise NumericalError(message, step=bad_step, frame=frame, check=check)

    # -- control between frames --------------------------------------------------------

    def frames(self, n: int, *, check: bool = True):
        """Advance ``n`` frames of ``steps_per_frame`` steps, yielding a :class:`Frame` after each.

        Between two frames the loop body may read the state (:meth:`positions`,
        :meth:`measures`, :meth:`state`), change it (:meth:`set_state`) or change the growth
        parameters (:meth:`set_parameters`); the next frame starts from what it left.
        ``check``: run the stability monitor once per frame, as a run does (:meth:`step`).

        >>> for frame in sim.frames(200):
        ...     if frame.index == 100:
        ...         sim.set_parameters(growth_rate=0.004)
        """
        for _ in range(int(n)):
            self.step(self.steps_per_frame, check=check)
            yield Frame(self.step_count // self.steps_per_frame, self.step_count, self.time)

    def state(self) -> SimulationState:
        """A host copy of the whole state (a host synchronisation); see :class:`SimulationState`."""
        s = self.device_state
        si = self.constraints.self_intersection if self.constraints is not None else None
        pair_list = si.correction.list_state() if si is not None else {}  # only the listed pairs are kept
        return SimulationState(
            step=self.step_count,
            **{name: getattr(s, name).numpy().copy() for name in _DEVICE_FIELDS},
            **{name: getattr(self.model, name).numpy().copy() for name in _PARAMETERS},
            origin=np.array(self.model.origin, dtype=np.float64),
            level=self._level,
            energy=float(self._energy),
            last_dt=self.dt_history[-1][1] if self.dt_history else None,
            solver_stats=dict(self._solver_stats),
            pair_list=pair_list,
        )

    def set_state(
        self,
        state: SimulationState | None = None,
        *,
        positions: np.ndarray | None = None,
        velocities: np.ndarray | None = None,
        accelerations: np.ndarray | None = None,
    ) -> None:
        """Put a :meth:`state` copy back (bit for bit: the next steps are those the
        simulation took from it), then apply any of ``positions`` [mm, mesh coordinates],
        ``velocities`` and ``accelerations``, each (V, 3).

        A state of another simulation of the same mesh may be put back; where its origin
        differs, its positions are moved to this one's (to float32 rounding). A pair list is
        put back only where the scene has ``[self_intersection]``; without one the next step
        builds its own. Raises ValueError for arrays of the wrong shape or not finite.
        """
        s = self.device_state
        if state is not None:
            x = state.x
            if not np.array_equal(state.origin, self.model.origin):
                x = state.positions - self.model.origin
            for name in _DEVICE_FIELDS:
                _assign(getattr(s, name), x if name == "x" else getattr(state, name), name)
            for name in _PARAMETERS:
                _assign(getattr(self.model, name), getattr(state, name), name)
                getattr(self.model, f"{name}_host")[:] = getattr(state, name)
            self.step_count = int(state.step)
            self._level = int(state.level)
            self._energy = self._checked_energy = float(state.energy)
            if state.last_dt is not None:
                self.dt_history.append((self.step_count, float(state.last_dt)))
            self._solver_stats = dict(state.solver_stats) or {k: 0 for k in self._solver_stats}
            si = self.constraints.self_intersection if self.constraints is not None else None
            if si is not None:
                if state.pair_list:
                    for name in si.correction.LIST_STATE:
                        array = getattr(si.correction, name)
                        if name == "near_pairs":
                            array = array[: len(state.pair_list[name])]
                        _assign(array, state.pair_list[name], f"pair_list.{name}")
                    si.correction.restored(len(state.pair_list["near_pairs"]))
                else:
                    si.correction.invalidate()
        if positions is not None:
            _assign(s.x, np.asarray(positions, dtype=np.float64) - self.model.origin, "positions")
        if velocities is not None:
            _assign(s.v, velocities, "velocities")
        if accelerations is not None:
            _assign(s.a, accelerations, "accelerations")
        if state is None and positions is not None and self.constraints is not None and self.constraints.self_intersection:
            self.constraints.self_intersection.correction.invalidate()

    def set_parameters(self, *, growth_rate=None, carrying_capacity=None) -> None:
        """Change the growth rate m [1 / time] and the carrying capacity k [mm^2] for the next
        steps: a number or (T,) values per triangle. Both are device arrays that the compiled
        step and its captured graphs read, so nothing is recompiled.

        Raises ValueError for a wrong shape, a negative growth rate, a carrying capacity that
        is not positive, or growth asked of a step compiled without it (a scene with
        ``growth_rate = 0``: give it a nonzero growth rate to change it later).
        """
        for name, value, ok, valid in (
            ("growth_rate", growth_rate, lambda a: a >= 0, ">= 0"),
            ("carrying_capacity", carrying_capacity, lambda a: a > 0, "> 0"),
        ):
            if value is None:
                continue
            values = np.asarray(value, dtype=np.float64)
            if values.ndim == 0:
                values = np.full(self.model.num_triangles, float(values))
            if values.shape != (self.model.num_triangles,):
                raise ValueError(f"{name} must be a number or {self.model.num_triangles} values, one per triangle; got shape {values.shape}")
            if not np.all(np.isfinite(values) & ok(values)):
                raise ValueError(f"{name} must be finite and {valid}")
            if name == "growth_rate" and not self.solver.terms.growth and np.any(values != 0):
                raise ValueError(
                    "the step was compiled without growth (growth_rate = 0 in the scene); "
                    "give the scene a nonzero growth_rate to change it between frames"
                )
            values = values.astype(np.float32)
            getattr(self.model, name).assign(values)
            getattr(self.model, f"{name}_host")[:] = values

    # -- reading the state ------------------------------------------------------------

    def positions(self) -> np.ndarray:
        """(V, 3) float64 current positions [mm], in the mesh's coordinates."""
        return self.device_state.x.numpy().astype(np.float64) + self.model.origin

    def velocities(self) -> np.ndarray:
        """(V, 3) float64 current velocities [mm / time]."""
        return self.device_state.v.numpy().astype(np.float64)

    def accelerations(self) -> np.ndarray:
        """(V, 3) float64 current accelerations [mm / time^2]."""
        return self.device_state.a.numpy().astype(np.float64)

    def rest_lengths(self) -> np.ndarray:
        """(E,) float64 elastic rest lengths L_e [mm], edges as in ``mesh.topology.edges``.

        With ``elastic_stiffness = 0`` the spring is not simulated and these stay at the initial lengths.
        """
        return self.device_state.rest_length.numpy().astype(np.float64)

    def bending_rest_lengths(self) -> np.ndarray:
        """(E,) float64 bending rest lengths B_e [mm] (0 on boundary edges).

        With ``bending_stiffness = 0`` the spring is not simulated and these stay at the initial lengths.
        """
        return self.device_state.bending_rest_length.numpy().astype(np.float64)

    def rest_areas(self) -> np.ndarray:
        """(T,) float64 triangle rest areas A_t [mm^2]."""
        return self.device_state.rest_area.numpy().astype(np.float64)

    def masses(self) -> np.ndarray:
        """(V,) float64 vertex masses rho * A_i from the current rest areas."""
        area = np.zeros(self.model.num_vertices)
        np.add.at(area, self.mesh.faces.reshape(-1), np.repeat(self.rest_areas() / 3.0, 3))
        return self.model.density * area

    @property
    def faces(self) -> np.ndarray:
        """(T, 3) int32 triangle vertex indices."""
        return self.mesh.faces

    def spring_forces(self) -> np.ndarray:
        """(V, 3) float64 elastic plus bending spring forces at the current positions."""
        return self.solver.spring_forces(self.device_state)

    def measures(self, *, per_vertex: bool = False, hull=None) -> dict:
        """The measures of the current surface (see :func:`cortexwarp.measures`).

        With the implicit integrator they also hold the solver's statistics over the steps
        of the last ``step(..., check=True)`` call (0 before the first): ``newton_residual``
        (the largest final relative residual of a step), ``newton_failed_steps`` (steps whose
        Newton solve stopped above its tolerance), ``newton_iterations`` (the most of a step)
        and ``cg_iterations`` (all of them). With ``solver.adaptive`` they hold ``dt``, the
        sub-step size the last checked call used. With constraints they hold
        ``skull_violations`` (vertices in the forbidden region, with ``[skull]``),
        ``self_intersections`` (intersecting pairs of triangles that share no vertex, with
        ``[self_intersection]``), both 0 after every step, ``constrained_vertices``
        (vertices a constraint moved or held during the last ``step`` call), and with
        ``[self_intersection]`` ``correction_passes`` (correction passes run during that call)
        and ``fallback_steps`` (its steps that ran out of passes, or of room for their hits, and put
        every moved vertex back). ``skull_violations`` and ``self_intersections`` are those of the
        float32 coordinates a run writes (docs/constraints.md, *Measures*). With constraints and
        ``per_vertex``, ``constrained`` is the (V,) flag, 1.0 for each vertex a constraint moved or
        held during the last ``step`` call.

        ``hull``: a :class:`concurrent.futures.Executor`; the gyrification index is then a Future
        of its value, its convex hull computed there (the run overlaps it with the next frame's steps).
        """
        result = surface_measures(
            self._measure, self.constraints, self.device_state.x, self.model.origin, per_vertex=per_vertex, hull=hull
        )
        result.update({k: v for k, v in self._solver_stats.items() if k != "steps"})
        if self.adaptive:
            result["dt"] = self.dt_history[-1][1] if self.dt_history else self.dt
        return result


def _assign(array: wp.array, values, name: str) -> None:
    """Copy host ``values`` into the device ``array`` of the same shape (ValueError otherwise)."""
    values = np.asarray(values)
    shape = array.shape + tuple(getattr(array.dtype, "_shape_", ()))
    if values.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {values.shape}")
    if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
        raise ValueError(f"{name} must be finite")
    array.assign(values.astype(wp.dtype_to_numpy(getattr(array.dtype, "_wp_scalar_type_", array.dtype))))
