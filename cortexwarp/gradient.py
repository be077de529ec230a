"""Gradients of a whole run: the derivative of a loss of the positions at one or several times
with respect to the per-triangle growth rate m, the carrying capacity k, or the initial positions.

The step is the explicit Newmark step in kernels Warp differentiates (``kernels/adjoint.py``),
equal bit for bit to the production step on the CPU (a GPU compiler may fuse multiply-adds
differently). The gradient is reverse-mode (adjoint): one forward
run that keeps a checkpoint of the state every ``checkpoint_every`` steps (about sqrt(N) of
them), then, segment by segment from the last, the segment's steps recomputed on a ``wp.Tape``
and its adjoint run back to the checkpoint. Memory holds O(sqrt(N)) states: the checkpoints
and one recorded segment.

Constraints, in the backward pass (``docs/inverse.md`` says what this means for the gradient):

- the skull counts as the projection it is: a vertex it moved keeps the gradient of its
  tangential components, none through the normal component the wall fixes; a vertex it held
  passes its gradient to its start position;
- the self-intersection rule's correction is a fixed displacement (the identity);
- the thickness repulsion and the implicit integrator are not differentiated (an error says so).

Example::

    from cortexwarp.gradient import VertexDistance
    g = cw.grad(scene, VertexDistance(target_vertices), wrt=("growth_rate",), time=500.0)
    g.loss, g.numpy()["growth_rate"]          # float, (T,) float32
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping

import numpy as np
import warp as wp

from .device import load_kernels
from .errors import CortexwarpError, NumericalError
from .kernels import adjoint as A
from .kernels import terms as T
from .kernels.worlds import ModelArrays
from .model import State

__all__ = ["Gradient", "RunGradient", "SurfaceDistance", "VertexDistance", "WRT", "grad", "gradient_memory"]

WRT = ("growth_rate", "carrying_capacity", "initial_positions")
"""What a gradient can be taken with respect to: (T,) m [1 / time], (T,) k [mm^2], (V, 3) x_0 [mm]."""

_FIELDS = tuple(f.name for f in dataclasses.fields(State))


# --------------------------------------------------------------------------- losses


class VertexDistance:
    """Mean squared distance [mm^2] between vertex i and the target's vertex i (same connectivity).

    Args:
        target: (V, 3) target positions [mm], in the mesh's coordinates.
    """

    def __init__(self, target):
        self.target_host = np.asarray(target, dtype=np.float64).reshape(-1, 3)
        self._target = None

    def __call__(self, x: wp.array) -> wp.array:
        """(1,) float32 loss of the (V,) vec3 positions ``x`` [mm], recorded on the active tape."""
        if len(x) != len(self.target_host):
            raise CortexwarpError(f"vertex-wise loss: the target has {len(self.target_host)} vertices, the surface {len(x)}")
        if self._target is None or self._target.device != x.device:
            self._target = wp.array(self.target_host.astype(np.float32), dtype=wp.vec3, device=x.device)
        out = wp.zeros(1, dtype=wp.float32, device=x.device, requires_grad=True)
        wp.launch(A.vertex_distance, dim=len(x), inputs=[x, self._target, 1.0 / len(x)], outputs=[out], device=x.device)
        return out


class SurfaceDistance:
    """Symmetric point-to-surface distance [mm^2] to a target of any connectivity:
    (mean over the surface's vertices of the squared distance to the target surface + mean over
    the target's vertices of the squared distance to the surface) / 2, both ways through
    ``wp.Mesh`` closest-point queries.

    The closest points are found anew at every call and held at their faces and barycentric
    coordinates for the derivative, which is then the derivative of the distance itself.

    Args:
        target_vertices: (W, 3) [mm], in the mesh's coordinates.
        target_faces: (S, 3) int triangles of the target.
        faces: (T, 3) int triangles of the simulated surface.
    """

    def __init__(self, target_vertices, target_faces, faces):
        self.target_vertices = np.asarray(target_vertices, dtype=np.float64).reshape(-1, 3)
        self.target_faces = np.asarray(target_faces, dtype=np.int32).reshape(-1, 3)
        self.faces = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        self._device = None

    def _build(self, x: wp.array) -> None:
        d = self._device = x.device
        arr = lambda data, dtype: wp.array(data, dtype=dtype, device=d)  # noqa: E731
        self._target_points = arr(self.target_vertices.astype(np.float32), wp.vec3)
        self._target_faces = arr(self.target_faces, wp.vec3i)
        self._target_mesh = wp.Mesh(points=self._target_points, indices=arr(self.target_faces.reshape(-1), wp.int32))
        self._points = wp.clone(x, requires_grad=False)
        self._faces = arr(self.faces, wp.vec3i)
        self._mesh = wp.Mesh(points=self._points, indices=arr(self.faces.reshape(-1), wp.int32))
        V, W = len(x), len(self.target_vertices)
        self._face_a, self._bary_a = wp.empty(V, dtype=wp.int32, device=d), wp.empty(V, dtype=wp.vec2, device=d)
        self._face_b, self._bary_b = wp.empty(W, dtype=wp.int32, device=d), wp.empty(W, dtype=wp.vec2, device=d)
        extent = np.ptp(np.vstack([self.target_vertices, x.numpy()]), axis=0)
        self._range = float(10.0 * np.linalg.norm(extent) + 1.0)

    def __call__(self, x: wp.array) -> wp.array:
        """(1,) float32 loss of the (V,) vec3 positions ``x`` [mm], recorded on the active tape."""
        if self._device != x.device:
            self._build(x)
        d = x.device
        wp.copy(self._points, x)
        self._mesh.refit()
        wp.launch(A.closest_points, dim=len(x), inputs=[self._target_mesh.id, x, self._range],
                  outputs=[self._face_a, self._bary_a], device=d, record_tape=False)
        wp.launch(A.closest_points, dim=len(self._target_points), inputs=[self._mesh.id, self._target_points, self._range],
                  outputs=[self._face_b, self._bary_b], device=d, record_tape=False)
        out = wp.zeros(1, dtype=wp.float32, device=d, requires_grad=True)
        wp.launch(A.point_to_surface, dim=len(x),
                  inputs=[x, self._target_points, self._target_faces, self._face_a, self._bary_a, 0.5 / len(x)],
                  outputs=[out], device=d)
        wp.launch(A.point_to_surface, dim=len(self._target_points),
                  inputs=[self._target_points, x, self._faces, self._face_b, self._bary_b, 0.5 / len(self._target_points)],
                  outputs=[out], device=d)
        return out


# --------------------------------------------------------------------------- results


@dataclasses.dataclass
class Gradient:
    """The loss of a run and its gradient.

    Attributes:
        loss: the total loss (the sum over its times).
        losses: {time: loss at that time}.
        arrays: {name: device array}: ``growth_rate`` and ``carrying_capacity`` (T,) float32
            [loss / (1 / time)] and [loss / mm^2], ``initial_positions`` (V,) vec3 [loss / mm],
            for each name asked for.
        positions: {time: (V, 3) float64 positions [mm], mesh coordinates}, at each loss time.
        checkpoint_every: steps between two checkpoints.
        memory: bytes of device memory the checkpoints and the recorded segment hold.
    """

    loss: float
    losses: dict[float, float]
    arrays: dict[str, wp.array]
    positions: dict[float, np.ndarray]
    checkpoint_every: int
    memory: int

    def numpy(self) -> dict[str, np.ndarray]:
        """{name: gradient as a NumPy array}: (T,) per triangle, (V, 3) for initial positions."""
        return {k: v.numpy().copy() for k, v in self.arrays.items()}

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name].numpy().copy()


# --------------------------------------------------------------------------- the engine


def _state(model, *, rows: int | None = None, requires_grad: bool = False) -> State:
    """An uninitialised State (or, with ``rows``, a (rows, n) block of them), on the model's device."""
    d = model.device
    V, E, T = model.num_vertices, model.num_edges, model.num_triangles
    shape = lambda n: n if rows is None else (rows, n)  # noqa: E731
    make = lambda n, dtype: wp.zeros(shape(n), dtype=dtype, device=d, requires_grad=requires_grad)  # noqa: E731
    return State(
        x=make(V, wp.vec3), v=make(V, wp.vec3), a=make(V, wp.vec3),
        rest_length=make(E, wp.float32), bending_rest_length=make(E, wp.float32), rest_area=make(T, wp.float32),
    )


def gradient_memory(num_vertices: int, num_edges: int, num_triangles: int, steps: int, *,
                    checkpoint_every: int | None = None, constrained: bool = False) -> int:
    """Bytes of device memory a gradient of ``steps`` steps holds in checkpoints and its recorded
    segment (what :attr:`RunGradient.memory` reports, without building one).

    A state is 36 V + 8 E + 4 T bytes; the segment holds checkpoint_every + 2 states with their
    adjoints and, per step, a force and an area per vertex (and, with constraints, the prediction
    and the velocity before them, and one V-vector more), with adjoints; the checkpoints are
    ceil(steps / checkpoint_every) states. With checkpoint_every = sqrt(steps) both grow as sqrt(steps).
    """
    K = int(checkpoint_every or max(1, round(math.sqrt(max(steps, 1)))))
    V, E, T = num_vertices, num_edges, num_triangles
    state = 36 * V + 8 * E + 4 * T
    per_step = 2 * (12 * V + 4 * V) + (2 * 2 * 12 * V if constrained else 0)
    extra = 2 * 2 * 12 * V if constrained else 0  # the last prediction row and the unused v, a outputs
    return 2 * (K + 2) * state + K * per_step + extra + max(1, math.ceil(steps / K)) * state


def _row(block: State, j: int) -> State:
    return State(**{name: getattr(block, name)[j] for name in _FIELDS})


def _bytes(*arrays) -> int:
    return sum(a.capacity * (2 if a.requires_grad else 1) for a in arrays if a is not None)


class RunGradient:
    """Forward and adjoint passes of one scene's explicit run on one device, reusable for many
    parameter values (a fit evaluates one gradient per call of :meth:`__call__`).

    Args:
        scene: a :class:`~cortexwarp.Scene` with the explicit integrator and without the
            thickness repulsion.
        steps: steps of the longest run asked for (its checkpoints are laid out for it).
        wrt: names from :data:`WRT`.
        device: "cpu", "cuda" or "cuda:N"; None: CUDA if available, else the CPU.
        checkpoint_every: steps per checkpoint; None: round(sqrt(steps)).
        graph: replay each segment's forward and adjoint as captured graphs (CUDA graphs on a
            GPU); the values are the same.
    """

    def __init__(self, scene, *, steps: int, wrt=("growth_rate",), device: str | None = None,
                 checkpoint_every: int | None = None, graph: bool = True):
        from .simulation import Simulation

        wrt = (wrt,) if isinstance(wrt, str) else tuple(wrt)
        unknown = [w for w in wrt if w not in WRT]
        if unknown or not wrt:
            raise CortexwarpError(f"grad: wrt {unknown or list(wrt)} is not valid; valid: {', '.join(WRT)}")
        self.wrt = wrt
        if scene.solver.integrator != "newmark-explicit":
            raise CortexwarpError(
                f"grad: solver.integrator = {scene.solver.integrator!r} is not differentiated; use \"newmark-explicit\""
            )
        if scene.self_intersection is not None and float(scene.self_intersection.thickness) > 0.0:
            raise CortexwarpError("grad: self_intersection.thickness > 0 (the repulsion) is not differentiated; set it to 0")
        self.sim = Simulation(scene, device=device, graph=False)
        missing = self.sim.solver.terms.missing(T.ADJOINT)
        if missing:
            raise CortexwarpError(
                f"grad: the term {', '.join(missing)} is not differentiated (kernels/terms.py, ADJOINT); turn it off in [model]"
            )
        self.model = m = self.sim.model
        self.device = d = m.device
        self.dt = self.sim.dt
        self.steps = int(steps)
        if self.steps < 0:
            raise CortexwarpError("grad: the run must have at least 0 steps")
        self.checkpoint_every = int(checkpoint_every or max(1, round(math.sqrt(max(self.steps, 1)))))
        terms = self.sim.solver.terms
        if "growth_rate" in wrt or "carrying_capacity" in wrt:
            terms = terms._replace(growth=True)
        self.terms = terms
        c = self.sim.constraints
        self.skull = c.skull if c is not None else None
        self.self_intersection = c.self_intersection if c is not None else None
        self._constrained = c.constrained if c is not None else None
        self._moved = c.moved if c is not None else None
        self._forces = A.force_kernel(terms)
        self._finish = A.finish_kernel(terms, newmark=c is None)
        self._skull_kernels = A.skull_kernels(self.skull.skull_rule) if self.skull is not None else None
        self._params = self.sim.solver.params(self.dt)
        """The step's :class:`~cortexwarp.kernels.worlds.WorldParams`, as the production step's."""
        K = self.checkpoint_every
        self._pool = _state(m, rows=K + 2, requires_grad=True)
        """The recorded segment's K + 1 states, with their adjoints, and one more: without constraints
        x_{n+1} is the prediction x~_n, which step n - 1 writes into row n + 1."""
        constrained = c is not None
        V = m.num_vertices
        self._x_pred = wp.zeros((K + 1, V), dtype=wp.vec3, device=d, requires_grad=True) if constrained else None
        self._v_pred = wp.zeros((K, V), dtype=wp.vec3, device=d, requires_grad=True) if constrained else None
        """(K + 1, V) and (K, V): each step's prediction x~ and its velocity before the constraints (with constraints)."""
        self._unused = wp.zeros(V, dtype=wp.vec3, device=d, requires_grad=True) if constrained else None
        """The finishing kernel's v and a outputs, which only a step without constraints writes."""
        self._force = wp.zeros((K, V), dtype=wp.vec3, device=d, requires_grad=True)
        self._area = wp.zeros((K, V), dtype=wp.float32, device=d, requires_grad=True)
        """(K, V) each step's spring force per vertex and the vertex's rest area (sums the adjoint reads)."""
        segments = max(1, math.ceil(self.steps / K))
        self._checkpoints = _state(m, rows=segments)
        """(segments, n) blocks: the state at the start of each segment."""
        self.growth_rate = wp.zeros(m.num_triangles, dtype=wp.float32, device=d, requires_grad=True)
        self.carrying_capacity = wp.zeros(m.num_triangles, dtype=wp.float32, device=d, requires_grad=True)
        self._arrays = _with_parameters(m.arrays, self.growth_rate, self.carrying_capacity)
        """The model's arrays with the differentiated growth rate and carrying capacity."""
        self._carry = _state(m)
        self._x_world = wp.zeros(V, dtype=wp.vec3, device=d, requires_grad=True)
        self._x0 = wp.zeros(V, dtype=wp.vec3, device=d, requires_grad=True)
        self._init_rest = _state(m, requires_grad=True)
        self._use_graph = bool(graph)
        kernels = [A.predict_kernel, self._forces, A.newmark_kernel, self._finish, A.accumulate, A.copy_state, A.copy_motion,
                   A.shift_positions,
                   A.initial_rest_lengths, A.initial_rest_areas, *(self._skull_kernels or ())]
        load_kernels(kernels, d)  # before any graph capture
        self._tapes: dict[int, wp.Tape] = {}
        self._graphs: dict[tuple[str, int], object] = {}
        pool = self._pool
        self.memory = _bytes(*[getattr(pool, f) for f in _FIELDS], self._x_pred, self._v_pred, self._unused, self._force,
                             self._area) + sum(
            _bytes(getattr(self._checkpoints, f)) for f in _FIELDS
        )
        """Bytes of device memory the checkpoints and the recorded segment hold (with adjoints)."""

    # -- one step ---------------------------------------------------------------------

    def _launch(self, tape, kernel, dim, inputs, outputs) -> None:
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=self.device)
        if tape is not None:
            tape.record_launch(kernel, dim, 0, inputs, outputs, self.device)

    def _pred(self, j: int) -> wp.array:
        """Step j's prediction x~_j: its own row with constraints, else row j + 1 of the states (x_{j+1} = x~_j)."""
        return self._x_pred[j] if self._x_pred is not None else self._pool.x[j + 1]

    def _step(self, src: State, dst: State, j: int, tape) -> None:
        """One step from ``src`` into ``dst`` (``j``: the step's row in the segment), recorded on ``tape`` if given."""
        m, dt = self.model, self.dt
        V = m.num_vertices
        constrained = self._x_pred is not None
        x_pred = self._pred(j)
        if j == 0:
            self._launch(tape, A.predict_kernel, V, [dt, src.x, src.v, src.a], [x_pred])
        force, area = self._force[j], self._area[j]
        self._launch(
            tape, self._forces, V, [self._arrays, self._params, src.rest_length, src.bending_rest_length, src.rest_area, x_pred],
            [force, area],
        )
        v_in, a_in, v_out, a_out = src.v, src.a, dst.v, dst.a
        if constrained:
            v_pred = self._v_pred[j]
            self._launch(tape, A.newmark_kernel, V, [self._params, src.v, src.a, force, area], [v_pred, dst.a])
            if self.skull is not None:
                forward, adjoint = self._skull_kernels
                q = self.skull.query
                wp.launch(forward, dim=V, inputs=[q, src.x, x_pred, v_pred], outputs=[dst.x, dst.v, self._constrained],
                          device=self.device)
                if tape is not None:
                    tape.record_func(
                        lambda: wp.launch(adjoint, dim=V, inputs=[q, src.x, x_pred, v_pred, dst.x.grad, dst.v.grad],
                                          outputs=[src.x.grad, x_pred.grad, v_pred.grad], device=self.device),
                        arrays=[],
                    )
            else:
                wp.launch(A.copy_motion, dim=V, inputs=[x_pred, v_pred], outputs=[dst.x, dst.v], device=self.device)
                if tape is not None:
                    tape.record_func(lambda: (_add(dst.x.grad, x_pred.grad), _add(dst.v.grad, v_pred.grad)), arrays=[])
            if self.self_intersection is not None:
                self.self_intersection.apply(src.x, dst.x, dst.v, self._constrained, self._moved, fused=False)
            v_in, a_in, v_out, a_out = dst.v, dst.a, self._unused, self._unused
        self._launch(
            tape, self._finish, max(V, m.num_edges),
            [V, m.num_edges, self._arrays, self._params, dst.x, v_in, a_in, force,
             area, src.rest_length, src.bending_rest_length, src.rest_area],
            [v_out, a_out, dst.rest_length, dst.bending_rest_length, dst.rest_area, self._pred(j + 1)],
        )

    def _segment(self, length: int, tape=None) -> None:
        for j in range(length):
            self._step(_row(self._pool, j), _row(self._pool, j + 1), j, tape)

    def _replay(self, kind: str, length: int, body: Callable[[], None]) -> None:
        """Run ``body`` (launches on fixed arrays), through a captured graph when graphs are on."""
        if not self._use_graph:
            body()
            return
        key = (kind, length)
        graph = self._graphs.get(key)
        if graph is None:
            wp.capture_begin(device=self.device)
            try:
                body()
            finally:
                graph = wp.capture_end(device=self.device)
            self._graphs[key] = graph
        wp.capture_launch(graph)

    def _copy(self, src: State, dst: State) -> None:
        m = self.model
        wp.launch(A.copy_state, dim=max(m.num_vertices, m.num_edges, m.num_triangles),
                  inputs=[m.num_vertices, m.num_edges, m.num_triangles, *(getattr(src, f) for f in _FIELDS)],
                  outputs=[getattr(dst, f) for f in _FIELDS], device=self.device)

    def _grads(self, j: int) -> State:
        """Row j of the recorded segment's adjoints."""
        return State(**{name: getattr(self._pool, name).grad[j] for name in _FIELDS})

    def _zero_grads(self) -> None:
        for name in _FIELDS:
            getattr(self._pool, name).grad.zero_()
        for scratch in (self._x_pred, self._v_pred, self._unused, self._force, self._area):
            if scratch is not None:
                scratch.grad.zero_()

    def _forward(self, length: int) -> None:
        """The segment's steps from row 0 (the recomputation before its adjoint)."""
        self._replay("forward", length, lambda: self._segment(length))

    def _advance(self, length: int) -> None:
        """The segment's steps, then its last state into row 0 (the checkpointing forward pass)."""

        def body():
            self._segment(length)
            self._copy(_row(self._pool, length), _row(self._pool, 0))

        self._replay("advance", length, body)

    def _backward(self, length: int) -> None:
        """The segment's adjoint, its start's adjoint into the carry, and the next (earlier, whole)
        segment's adjoints cleared and seeded with it."""

        def body():
            self._tapes[length].backward()
            self._copy(self._grads(0), self._carry)
            self._zero_grads()
            self._copy(self._carry, self._grads(self.checkpoint_every))

        self._replay("backward", length, body)

    # -- the passes ---------------------------------------------------------------------

    def _initial(self, initial_positions) -> State:
        m = self.model
        if initial_positions is None:
            return m.state()
        x = np.asarray(initial_positions, dtype=np.float64).reshape(-1, 3)
        if x.shape != (m.num_vertices, 3):
            raise CortexwarpError(f"grad: initial_positions must be ({m.num_vertices}, 3), got {x.shape}")
        state = _state(m)
        state.x.assign((x - m.origin).astype(np.float32))
        wp.launch(A.initial_rest_lengths, dim=m.num_edges, inputs=[m.edges, m.flaps, state.x],
                  outputs=[state.rest_length, state.bending_rest_length], device=self.device)
        wp.launch(A.initial_rest_areas, dim=m.num_triangles, inputs=[m.faces, state.x], outputs=[state.rest_area],
                  device=self.device)
        return state

    def _set_parameters(self, growth_rate, carrying_capacity) -> None:
        m = self.model
        for name, value, host in (
            ("growth_rate", growth_rate, m.growth_rate_host), ("carrying_capacity", carrying_capacity, m.carrying_capacity_host)
        ):
            field = host if value is None else np.broadcast_to(np.asarray(value, dtype=np.float64), (m.num_triangles,))
            if not np.all(np.isfinite(field)):
                raise CortexwarpError(f"grad: {name} has values that are not finite")
            getattr(self, name).assign(np.asarray(field, dtype=np.float32))

    def _loss_at(self, loss, x: wp.array, adjoint: bool) -> tuple[float, wp.array | None]:
        """The loss at device positions ``x`` and, with ``adjoint``, its adjoint with respect to them (a copy)."""
        wp.launch(A.shift_positions, dim=len(x), inputs=[x, wp.vec3(*self.model.origin)], outputs=[self._x_world],
                  device=self.device)
        self._x_world.grad.zero_()
        tape = wp.Tape()
        with tape:
            value = loss(self._x_world)
        if not adjoint:
            return float(value.numpy()[0]), None
        tape.backward(loss=value)
        return float(value.numpy()[0]), wp.clone(self._x_world.grad, requires_grad=False)

    def _steps(self, losses: Mapping[int, Callable]) -> dict[int, Callable]:
        steps = {int(s): f for s, f in losses.items()}
        if not steps or min(steps) < 0 or max(steps) > self.steps:
            raise CortexwarpError(f"grad: loss steps {sorted(steps)} must lie in [0, {self.steps}]")
        return steps

    def _forward_pass(self, steps, growth_rate, carrying_capacity, initial_positions, *, adjoints: bool):
        """The run from the initial state, checkpointed; the loss (and its adjoint) at each loss step."""
        m, K = self.model, self.checkpoint_every
        self._set_parameters(growth_rate, carrying_capacity)
        initial = self._initial(initial_positions)
        total = max(steps)
        pool = self._pool
        _row(pool, 0).assign(initial)
        values, adjoint, positions = {}, {}, {}

        def evaluate(step: int, x: wp.array) -> None:
            values[step], adjoint[step] = self._loss_at(steps[step], x, adjoints)
            positions[step] = x.numpy().astype(np.float64) + m.origin

        if 0 in steps:
            evaluate(0, pool.x[0])
        for s in range(math.ceil(total / K)):
            start, length = s * K, min(K, total - s * K)
            self._copy(_row(pool, 0), _row(self._checkpoints, s))
            inside = [step for step in steps if start < step < start + length]
            if inside:  # the states inside the segment are read before row 0 is overwritten
                self._forward(length)
                for step in inside:
                    evaluate(step, pool.x[step - start])
                self._copy(_row(pool, length), _row(pool, 0))
            else:
                self._advance(length)
            if start + length in steps:
                evaluate(start + length, pool.x[0])
        if not np.all(np.isfinite([values[s] for s in steps])):
            raise NumericalError("grad: the loss is not finite; the run became unstable", step=total)
        return initial, values, adjoint, positions

    def value(self, losses: Mapping[int, Callable], *, growth_rate=None, carrying_capacity=None,
              initial_positions=None) -> float:
        """The loss alone (the forward run, no adjoint), with the arguments of :meth:`__call__`."""
        steps = self._steps(losses)
        _, values, _, _ = self._forward_pass(steps, growth_rate, carrying_capacity, initial_positions, adjoints=False)
        return float(sum(values.values()))

    def __call__(self, losses: Mapping[int, Callable], *, growth_rate=None, carrying_capacity=None,
                 initial_positions=None) -> Gradient:
        """The gradient of the sum of ``losses`` ({step: loss callable}, steps in [0, steps]).

        ``growth_rate``, ``carrying_capacity``: a number or (T,) per triangle instead of the
        scene's; ``initial_positions``: (V, 3) [mm] instead of the scene's mesh (its rest state is
        measured on it, in float32 on the device).
        """
        K = self.checkpoint_every
        steps = self._steps(losses)
        initial, values, adjoints, positions = self._forward_pass(
            steps, growth_rate, carrying_capacity, initial_positions, adjoints=True
        )
        pool = self._pool
        total = max(steps)
        segments = math.ceil(total / K)
        # Backward, segment by segment from the last.
        for name in ("growth_rate", "carrying_capacity"):
            getattr(self, name).grad.zero_()
        carry = self._carry
        for name in _FIELDS:
            getattr(carry, name).zero_()
        self._zero_grads()
        for s in reversed(range(segments)):
            start, length = s * K, min(K, total - s * K)
            self._copy(_row(self._checkpoints, s), _row(pool, 0))
            if length in self._tapes:
                self._forward(length)
            else:
                # Record the segment's launches once, running them (the arrays are the pool's, whatever the segment).
                self._tapes[length] = wp.Tape()
                self._segment(length, self._tapes[length])
            for step, adjoint in adjoints.items():
                if start < step <= start + length:
                    _add(adjoint, pool.x.grad[step - start])
            self._backward(length)
        if 0 in adjoints:
            _add(adjoints[0], carry.x)
        arrays = {}
        if "growth_rate" in self.wrt:
            arrays["growth_rate"] = wp.clone(self.growth_rate.grad, requires_grad=False)
        if "carrying_capacity" in self.wrt:
            arrays["carrying_capacity"] = wp.clone(self.carrying_capacity.grad, requires_grad=False)
        if "initial_positions" in self.wrt:
            arrays["initial_positions"] = self._initial_adjoint(initial, carry)
        dt = self.dt
        return Gradient(
            loss=float(sum(values.values())),
            losses={s * dt: values[s] for s in sorted(values)},
            arrays=arrays,
            positions={s * dt: positions[s] for s in sorted(positions)},
            checkpoint_every=K,
            memory=self.memory,
        )

    def _initial_adjoint(self, initial: State, carry: State) -> wp.array:
        """dL/dx_0 [loss / mm]: directly, and through the rest state measured on x_0."""
        m, r = self.model, self._init_rest
        wp.copy(self._x0, initial.x)
        self._x0.grad.zero_()
        tape = wp.Tape()
        with tape:
            wp.launch(A.initial_rest_lengths, dim=m.num_edges, inputs=[m.edges, m.flaps, self._x0],
                      outputs=[r.rest_length, r.bending_rest_length], device=self.device)
            wp.launch(A.initial_rest_areas, dim=m.num_triangles, inputs=[m.faces, self._x0], outputs=[r.rest_area],
                      device=self.device)
        tape.backward(grads={r.rest_length: carry.rest_length, r.bending_rest_length: carry.bending_rest_length,
                             r.rest_area: carry.rest_area})
        out = wp.clone(self._x0.grad, requires_grad=False)
        _add(carry.x, out)
        return out


def _with_parameters(arrays, growth_rate: wp.array, carrying_capacity: wp.array):
    """A copy of a :class:`~cortexwarp.kernels.worlds.ModelArrays` with other per-triangle
    parameters, and an empty array for each field a scene alone leaves unset (a tape's backward
    pass reads every array field of a struct)."""
    out = ModelArrays()
    for name, var in ModelArrays.vars.items():
        value = getattr(arrays, name)
        if value is None:
            value = wp.empty(0, dtype=var.type.dtype, device=growth_rate.device)
        setattr(out, name, value)
    out.growth_rate, out.carrying_capacity = growth_rate, carrying_capacity
    return out


def _add(src: wp.array, dst: wp.array) -> None:
    """dst += src, elementwise (adjoints)."""
    wp.launch(A.accumulate, dim=len(dst), inputs=[src], outputs=[dst], device=dst.device)


def grad(scene, loss, wrt=("growth_rate",), *, time: float | None = None, device: str | None = None,
         checkpoint_every: int | None = None, growth_rate=None, carrying_capacity=None, initial_positions=None,
         graph: bool = True) -> Gradient:
    """The gradient of a loss of a run's positions.

    Args:
        scene: a :class:`~cortexwarp.Scene` (explicit integrator; skull and self-intersection allowed).
        loss: a callable ``loss(x) -> (1,) float32 wp.array`` of the (V,) vec3 positions [mm, the
            mesh's coordinates] built from Warp launches (:class:`VertexDistance`,
            :class:`SurfaceDistance`, or your own kernels), evaluated at ``time``; or a mapping
            {time: such a callable} for several times (the loss is their sum).
        wrt: names from :data:`WRT`.
        time: model time of a single loss [time units]; default: the scene's end
            (``frames * steps_per_frame * dt``). Times are rounded to whole steps.
        device: "cpu", "cuda" or "cuda:N"; None: CUDA if available, else the CPU.
        checkpoint_every: steps per checkpoint (default round(sqrt(steps))).
        growth_rate, carrying_capacity, initial_positions: values instead of the scene's (see
            :meth:`RunGradient.__call__`).
        graph: replay segments as captured graphs.

    Returns:
        a :class:`Gradient` (device arrays, and NumPy through :meth:`Gradient.numpy`).
    """
    dt = float(scene.solver.dt)
    if isinstance(loss, Mapping):
        timed = dict(loss)
    else:
        end = scene.solver.frames * scene.solver.steps_per_frame * dt
        timed = {end if time is None else float(time): loss}
    steps = {}
    for t, f in timed.items():
        if not callable(f):
            raise CortexwarpError(f"grad: the loss at time {t} is not callable")
        step = round(float(t) / dt)
        if step < 0 or abs(step * dt - float(t)) > 1e-6 * max(abs(float(t)), dt):
            raise CortexwarpError(f"grad: time {t} is not a whole number of steps of dt = {dt:g} at or after 0")
        steps[step] = f
    engine = RunGradient(scene, steps=max(steps), wrt=wrt, device=device, checkpoint_every=checkpoint_every, graph=graph)
    return engine(steps, growth_rate=growth_rate, carrying_capacity=carrying_capacity, initial_positions=initial_positions)
