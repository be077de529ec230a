"""The library's simulation object: a scene on a device, stepped from Python."""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from . import stability
from .constraints import build_constraints
from .device import resolve_device
from .errors import CortexwarpError, NumericalError
from .kernels.energy import edge_spring_energy, vertex_kinetic_energy
from .kernels.measures import vertex_curvature
from .kernels.monitor import flag_non_finite
from .measure import MeasureEvaluator
from .model import Model, State
from .solver import make_solver

MAX_SUBSTEP_LEVEL = 6
"""Adaptive sub-stepping halves dt at most this many times (to dt / 64)."""

__all__ = ["Simulation"]


class Simulation:
    """A scene's model and state on one device.

    Args:
        scene: a :class:`~cortexwarp.Scene`.
        device: "cpu", "cuda" or "cuda:N"; None: CUDA if available, else the CPU.
        graph: replay whole frames (``steps_per_frame`` steps) as one captured graph
            (a CUDA graph on a GPU, Warp's recorded launch stream on the CPU). The
            result is bit for bit the same as with plain launches.

    A run on one device is repeatable bit for bit: no step uses atomics or any
    other order-dependent reduction.
    """

    def __init__(self, scene, *, device: str | None = None, graph: bool = True):
        self.device = resolve_device(device)
        self.device_name = wp.get_device(self.device).name
        self.scene = scene
        self.mesh = scene.build_mesh()
        solver = scene.solver
        self.dt = float(solver.dt)
        self.steps_per_frame = int(solver.steps_per_frame)
        started = time.perf_counter()
        self.constraints, self.mesh, self.fit_factor = build_constraints(
            scene, self.mesh, origin=self.mesh.vertices.mean(axis=0), device=self.device
        )
        """The scene's :class:`~cortexwarp.constraints.Constraints` (None without [skull] and
        [self_intersection]); ``mesh`` is the initial mesh, shrunk if ``skull.fit = "shrink"`` had to."""
        # fit_factor: the scale ``skull.fit = "shrink"`` applied about the centroid, or None.
        self.model = Model.from_mesh(self.mesh, scene.model, self.device)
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
        self._graphs: dict[tuple[int, int], object] = {}
        self.step_count = 0
        self.max_energy_growth = float(solver.max_energy_growth)
        self.adaptive = bool(solver.adaptive)
        self._level = 0  # sub-steps of dt / 2**level
        self.dt_history: list[tuple[int, float]] = []
        """(step count after a checked call, sub-step size it used) for every ``step(check=True)``."""
        compile_started = time.perf_counter()
        monitor_kernels = (flag_non_finite, vertex_curvature, vertex_kinetic_energy, edge_spring_energy)
        for kernel in self.solver.kernels + monitor_kernels:
            wp.load_module(kernel.module, device=self.device)
        self.compile_time = time.perf_counter() - compile_started
        """Seconds spent compiling or loading kernels and capturing graphs so far."""
        self._energy = stability.energy(self.model, initial)["kinetic"]
        self._checked_energy = self._energy
        self.stable_dt = stability.estimate_stable_dt(self.model, initial, gamma=self.solver.gamma)
        """Estimated stability limit of the explicit integrator at the initial state [time]."""
        self.setup_time = time.perf_counter() - started - self.compile_time
        """Seconds spent building the model and moving it to the device."""

    # -- stepping -----------------------------------------------------------------

    @property
    def state(self) -> State:
        """The current :class:`~cortexwarp.model.State` (device arrays; read, don't keep)."""
        return self._states[self._current]

    @property
    def terms(self) -> tuple[str, ...]:
        """Names of the physics terms and constraints the step runs, in step order."""
        return self.solver.terms.names() + (self.constraints.names() if self.constraints else ())

    @property
    def time(self) -> float:
        """Model time [time units] reached: step_count * dt."""
        return self.step_count * self.dt

    def _launch_steps(self, n: int, dt: float) -> None:
        for _ in range(n):
            src, dst = self._states[self._current], self._states[1 - self._current]
            self.solver.step(src, dst, dt)
            self._current = 1 - self._current

    def _frame_graph(self, level: int):
        key = (level, self._current)
        graph = self._graphs.get(key)
        if graph is None:
            started = time.perf_counter()
            start = self._current
            wp.capture_begin(device=self.device)
            try:
                self._launch_steps(self.steps_per_frame * 2**level, self.dt / 2**level)
            finally:
                graph = wp.capture_end(device=self.device)
            self._current = start  # capture recorded the launches without running them
            self._graphs[key] = graph
            self.compile_time += time.perf_counter() - started
        return graph

    def _advance(self, n: int, level: int = 0) -> None:
        """n steps of dt, each as 2**level sub-steps of dt / 2**level."""
        substeps = 2**level
        while self._use_graph and n >= self.steps_per_frame:
            wp.capture_launch(self._frame_graph(level))
            if (self.steps_per_frame * substeps) % 2:
                self._current = 1 - self._current
            n -= self.steps_per_frame
        self._launch_steps(n * substeps, self.dt / substeps)

    def _problem(self, *, energy: bool = True) -> tuple[str, str] | None:
        """The first monitor check that fails for the current state, as (check, detail), or None.

        The energy of a state that passes is kept as ``_checked_energy``; the caller makes
        it the reference of the next check once it accepts the state.
        """
        self._flag.zero_()
        s = self.state
        wp.launch(flag_non_finite, dim=self.model.num_vertices, inputs=[s.x, s.v], outputs=[self._flag], device=self.device)
        if int(self._flag.numpy()[0]):
            return "non-finite", "positions or velocities became NaN or infinite"
        if int(self.solver.moved_too_far.numpy()[0]):
            limit = self.solver.displacement_limit
            return "displacement", f"more than {limit:.3g} mm, solver.max_step_displacement of the shortest edge"
        if not energy:
            return None
        kinetic = stability.energy(self.model, s)["kinetic"]
        bound = self.max_energy_growth * max(self._energy, stability.energy_floor(self.model, s))
        if not kinetic <= bound:
            return "energy", (
                f"kinetic energy {kinetic:.4g} against a bound of {bound:.4g}: solver.max_energy_growth times "
                "the larger of its value at the last check and the energy floor"
            )
        self._checked_energy = kinetic
        return None

    def _restore(self, state: State, parity: int) -> None:
        self._current = parity
        self.state.assign(state)
        self.solver.moved_too_far.zero_()
        if self.constraints is not None:
            self.constraints.reset()
        self.solver.stats()

    def _locate(self, start: State, parity: int, n: int, level: int) -> tuple[int, State]:
        """Replay from ``start`` one step at a time; the number of good steps and the last good state."""
        self._restore(start, parity)
        for k in range(n):
            good = self.state.clone()
            self._advance(1, level)
            if self._problem(energy=False) is not None:
                return k, good
        return n, self.state.clone()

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
        n = int(n)
        if n < 0:
            raise ValueError("n must be >= 0")
        if self.constraints is not None:
            self.constraints.reset()
        if not check:
            self._advance(n, self._level)
            self.step_count += n
            return
        start_state, start_parity = self.state.clone(), self._current
        level = self._level
        while True:
            self.solver.moved_too_far.zero_()
            self._advance(n, level)
            problem = self._problem()
            if problem is None:
                stats = self.solver.stats()
                if not (self.adaptive and stats.get("newton_failed_steps") and level < MAX_SUBSTEP_LEVEL):
                    break
            elif not (self.adaptive and level < MAX_SUBSTEP_LEVEL):
                self._fail(problem, start_state, start_parity, n, level)
            self._restore(start_state, start_parity)
            level += 1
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

    # -- reading the state ------------------------------------------------------------

    def positions(self) -> np.ndarray:
        """(V, 3) float64 current positions [mm], in the mesh's coordinates."""
        return self.state.x.numpy().astype(np.float64) + self.model.origin

    def velocities(self) -> np.ndarray:
        """(V, 3) float64 current velocities [mm / time]."""
        return self.state.v.numpy().astype(np.float64)

    def accelerations(self) -> np.ndarray:
        """(V, 3) float64 current accelerations [mm / time^2]."""
        return self.state.a.numpy().astype(np.float64)

    def rest_lengths(self) -> np.ndarray:
        """(E,) float64 elastic rest lengths L_e [mm], edges as in ``mesh.topology.edges``.

        With ``elastic_stiffness = 0`` the spring is not simulated and these stay at the initial lengths.
        """
        return self.state.rest_length.numpy().astype(np.float64)

    def bending_rest_lengths(self) -> np.ndarray:
        """(E,) float64 bending rest lengths B_e [mm] (0 on boundary edges).

        With ``bending_stiffness = 0`` the spring is not simulated and these stay at the initial lengths.
        """
        return self.state.bending_rest_length.numpy().astype(np.float64)

    def rest_areas(self) -> np.ndarray:
        """(T,) float64 triangle rest areas A_t [mm^2]."""
        return self.state.rest_area.numpy().astype(np.float64)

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
        return self.solver.spring_forces(self.state)

    def measures(self, *, per_vertex: bool = False) -> dict:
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
        every moved vertex back).
        """
        result = self._measure(self.state.x, per_vertex=per_vertex)
        if self.constraints is not None:
            result.update(self.constraints.measures(self.state.x))
        result.update({k: v for k, v in self._solver_stats.items() if k != "steps"})
        if self.adaptive:
            result["dt"] = self.dt_history[-1][1] if self.dt_history else self.dt
        return result
