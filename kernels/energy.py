"""Per-element energies of a state (``cortexwarp.stability.energy``): one kernel per term with an
energy. The stability monitor sums only the kinetic one, per world on the device
(``kernels/monitor.py``).

A term module with an energy declares its name (``ENERGY``), the elements it is summed over
(``ENERGY_OVER``: ``"vertices"``, ``"edges"`` or ``"triangles"``), its float64 constant
(``energy_constant(model)``) and the ``wp.func``

    energy(model, constant, state, n) -> float64

of element n (``model`` the ``ModelArrays``, ``state`` the ``StateArrays``). Every value is computed in float64 from the float32 state and written to its own
slot (one thread per element, no atomics); the sums are taken on the host
(``cortexwarp/stability.py``), so the totals are repeatable bit for bit on every device.
"""

import warp as wp

from .terms import ALL
from .worlds import ModelArrays, StateArrays


def _kernel(term) -> wp.Kernel:
    energy = term.energy

    @wp.kernel(enable_backward=False, name=f"{term.ENERGY}_energy")
    def term_energy(
        # Model:
        model: ModelArrays,
        constant: wp.float64,
        # State in:
        state: StateArrays,
        # Out:
        out: wp.array(dtype=wp.float64),
    ):
        n = wp.tid()
        out[n] = wp.static(energy)(model, constant, state, n)

    return term_energy


KERNELS = {term: _kernel(term) for term in ALL if hasattr(term, "energy")}
"""Each term module with an energy, in step order, and its per-element energy kernel."""

COUNT = {"vertices": "num_vertices", "edges": "num_edges", "triangles": "num_triangles"}
"""The model attribute that counts each kind of element."""


def state_arrays(state) -> StateArrays:
    """The :class:`StateArrays` of a ``cortexwarp.model.State``."""
    arrays = StateArrays()
    for name in StateArrays.vars:
        setattr(arrays, name, getattr(state, name))
    return arrays
