"""Time integrators: ``solver.step(state_in, state_out, dt)`` advances one step.

A step never writes its input state, so two states alternate (ping-pong) and
no kernel reads what another thread of the same launch writes.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .kernels.explicit import StepTerms, edge_kernel, force_gather_kernel, vertex_kernel
from .model import Model, State

__all__ = ["ExplicitNewmarkSolver"]


class ExplicitNewmarkSolver:
    """Explicit Newmark (beta = 0), the spec's default integrator.

    Args:
        model: the :class:`~cortexwarp.model.Model` to integrate.
        gamma: Newmark gamma in [1/2, 1]; 1/2 (the default) is the central-difference scheme.

    Attributes:
        terms: the :class:`~cortexwarp.kernels.explicit.StepTerms` the step is compiled with;
            a term whose constant makes it vanish (stiffness 0, relaxation time inf,
            growth rate 0, damping 0) is left out of the kernels.
        constant_fields: State fields the step never changes; two alternating states may share them.
    """

    name = "newmark-explicit"

    def __init__(self, model: Model, *, gamma: float = 0.5):
        self.model = model
        self.gamma = float(gamma)
        self.terms = StepTerms(
            elastic=model.elastic_stiffness != 0.0,
            bending=model.bending_stiffness != 0.0,
            growth=model.has_growth,
            elastic_plasticity=model.elastic_stiffness != 0.0 and model.has_elastic_plasticity,
            bending_plasticity=model.bending_stiffness != 0.0 and model.has_bending_plasticity,
            damping=model.damping != 0.0,
        )
        changes = {
            "x": True,
            "v": True,
            "a": True,
            "rest_length": self.terms.rest_length_changes,
            "bending_rest_length": self.terms.bending_rest_length_changes,
            "rest_area": self.terms.growth,
        }
        self.constant_fields = tuple(name for name, changed in changes.items() if not changed)
        self._edge_kernel = edge_kernel(self.terms)
        self._vertex_kernel = vertex_kernel(self.terms)
        self._gather_kernel = force_gather_kernel(self.terms)
        d = model.device
        self._elastic_force = wp.empty(model.num_edges if self.terms.elastic else 0, dtype=wp.vec3, device=d)
        self._bending_force = wp.empty(model.num_edges if self.terms.bending else 0, dtype=wp.vec3, device=d)

    @property
    def kernels(self) -> tuple[wp.Kernel, ...]:
        """Every kernel the solver launches."""
        return (self._edge_kernel, self._vertex_kernel, self._gather_kernel)

    @staticmethod
    def _decay(dt: float, tau: float) -> float:
        return math.exp(-dt / tau) if math.isfinite(tau) else 1.0

    def _launch_edges(self, state_in: State, rest_out: State, dt: float) -> None:
        m = self.model
        wp.launch(
            self._edge_kernel,
            dim=m.num_edges,
            inputs=[
                m.edges,
                m.flaps,
                m.edge_triangles,
                m.edge_owns,
                m.growth_rate,
                m.carrying_capacity,
                m.elastic_stiffness,
                m.bending_stiffness,
                self._decay(dt, m.elastic_relaxation_time),
                self._decay(dt, m.bending_relaxation_time),
                dt,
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

    def step(self, state_in: State, state_out: State, dt: float) -> None:
        """Advance ``state_in`` by ``dt`` into ``state_out`` (two launches, no host synchronisation)."""
        m = self.model
        self._launch_edges(state_in, state_out, dt)
        wp.launch(
            self._vertex_kernel,
            dim=m.num_vertices,
            inputs=[
                m.vertex_edge_start,
                m.vertex_edges,
                m.vertex_flap_start,
                m.vertex_flaps,
                m.vertex_triangle_start,
                m.vertex_triangles,
                m.density,
                m.damping,
                dt,
                self.gamma,
                state_in.x,
                state_in.v,
                state_in.a,
                state_in.rest_area,
                self._elastic_force,
                self._bending_force,
            ],
            outputs=[state_out.x, state_out.v, state_out.a],
            device=m.device,
        )

    def spring_forces(self, state: State) -> np.ndarray:
        """(V, 3) float64 elastic plus bending spring forces at ``state.x`` (no damping).

        Evaluated by the step's own edge kernel with dt = 0 (so x~ = x), its rest-state
        output going to a scratch copy, then gathered like the step does.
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
