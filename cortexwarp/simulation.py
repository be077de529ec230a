"""The library's simulation object: a scene on a device, stepped from Python."""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from .errors import CortexwarpError, NumericalError
from .kernels.monitor import flag_non_finite
from .measure import MeasureEvaluator
from .model import Model, State
from .solver import make_solver

__all__ = ["Simulation", "resolve_device"]


_warp_ready = False


def _init_warp() -> None:
    global _warp_ready
    if not _warp_ready:
        wp.config.log_level = wp.LOG_WARNING
        wp.init()
        _warp_ready = True


def resolve_device(device: str | None) -> str:
    """A Warp device alias for ``device``: None means CUDA if available, else the CPU.

    Accepts "cpu", "cuda" (the first GPU) and "cuda:N"; anything else, or a GPU that is
    not there, raises :class:`CortexwarpError` naming the valid choices.
    """
    _init_warp()
    available = ["cpu"] + [d.alias for d in wp.get_cuda_devices()]
    if device is None:
        return available[1] if len(available) > 1 else "cpu"
    name = str(device)
    if name == "cuda":
        name = "cuda:0"
    if name not in available:
        raise CortexwarpError(f"device {device!r} is not available; valid: {', '.join(available)}")
    return name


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
        params = scene.model
        solver = scene.solver
        self.dt = float(solver.dt)
        self.steps_per_frame = int(solver.steps_per_frame)
        started = time.perf_counter()
        self.model = Model(
            self.mesh.vertices,
            self.mesh.topology,
            elastic_stiffness=params.elastic_stiffness,
            elastic_relaxation_time=params.elastic_relaxation_time,
            bending_stiffness=params.bending_stiffness,
            bending_relaxation_time=params.bending_relaxation_time,
            growth_rate=params.growth_rate,
            carrying_capacity=params.carrying_capacity,
            density=params.density,
            damping=params.damping,
            device=self.device,
        )
        self.solver = make_solver(self.model, solver)
        self._solver_stats = {k: 0 for k in self.solver.stats()}
        self._states = [self.model.state()]
        self._states.append(self._states[0].clone(share=self.solver.constant_fields))
        self._current = 0
        self._measure = MeasureEvaluator(self.model)
        self._flag = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._use_graph = graph
        self._graphs: dict[int, object] = {}
        self.step_count = 0
        compile_started = time.perf_counter()
        for kernel in self.solver.kernels + (flag_non_finite,):
            wp.load_module(kernel.module, device=self.device)
        from .kernels.measures import vertex_curvature

        wp.load_module(vertex_curvature.module, device=self.device)
        self.compile_time = time.perf_counter() - compile_started
        """Seconds spent compiling or loading kernels and capturing graphs so far."""
        self.setup_time = time.perf_counter() - started - self.compile_time
        """Seconds spent building the model and moving it to the device."""

    # -- stepping -----------------------------------------------------------------

    @property
    def state(self) -> State:
        """The current :class:`~cortexwarp.model.State` (device arrays; read, don't keep)."""
        return self._states[self._current]

    @property
    def terms(self) -> tuple[str, ...]:
        """Names of the physics terms the step runs, in step order."""
        return self.solver.terms.names()

    @property
    def time(self) -> float:
        """Model time [time units] reached: step_count * dt."""
        return self.step_count * self.dt

    def _launch_steps(self, n: int) -> None:
        for _ in range(n):
            src, dst = self._states[self._current], self._states[1 - self._current]
            self.solver.step(src, dst, self.dt)
            self._current = 1 - self._current

    def _frame_graph(self):
        graph = self._graphs.get(self._current)
        if graph is None:
            started = time.perf_counter()
            start = self._current
            wp.capture_begin(device=self.device)
            try:
                self._launch_steps(self.steps_per_frame)
            finally:
                graph = wp.capture_end(device=self.device)
            self._current = start  # capture recorded the launches without running them
            self._graphs[start] = graph
            self.compile_time += time.perf_counter() - started
        return graph

    def _advance(self, n: int) -> None:
        while self._use_graph and n >= self.steps_per_frame:
            graph = self._frame_graph()
            wp.capture_launch(graph)
            if self.steps_per_frame % 2:
                self._current = 1 - self._current
            n -= self.steps_per_frame
        self._launch_steps(n)

    def _is_finite(self) -> bool:
        self._flag.zero_()
        s = self.state
        wp.launch(flag_non_finite, dim=self.model.num_vertices, inputs=[s.x, s.v], outputs=[self._flag], device=self.device)
        return int(self._flag.numpy()[0]) == 0

    def step(self, n: int = 1, *, check: bool = False) -> None:
        """Advance ``n`` steps of size dt.

        With ``check``, the state is tested for NaN and infinity afterwards (one
        host synchronisation); on failure the steps are replayed one by one from a
        copy to find the first bad step, the state is left after the last good
        one, and :class:`~cortexwarp.errors.NumericalError` is raised.
        """
        n = int(n)
        if n < 0:
            raise ValueError("n must be >= 0")
        if not check:
            self._advance(n)
            self.step_count += n
            return
        start_state = self.state.clone()
        start_parity, start_count = self._current, self.step_count
        self._advance(n)
        if self._is_finite():
            self.step_count += n
            self._solver_stats = self.solver.stats()
            return
        self._current = start_parity
        self.state.assign(start_state)
        for k in range(1, n + 1):
            good = self.state.clone()
            self._launch_steps(1)
            if not self._is_finite():
                self._current = 1 - self._current
                self.state.assign(good)
                self.step_count = start_count + k - 1
                raise NumericalError(
                    f"positions or velocities became NaN or infinite at step {self.step_count + 1} "
                    f"(t = {(self.step_count + 1) * self.dt:g})",
                    step=self.step_count + 1,
                )
        raise CortexwarpError("internal: a non-finite state did not reproduce on replay")

    # -- reading the state ------------------------------------------------------------

    def positions(self) -> np.ndarray:
        """(V, 3) float64 current positions [mm]."""
        return self.state.x.numpy().astype(np.float64)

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
        and ``cg_iterations`` (all of them).
        """
        result = self._measure(self.state.x, per_vertex=per_vertex)
        result.update({k: v for k, v in self._solver_stats.items() if k != "steps"})
        return result
