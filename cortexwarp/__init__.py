"""cortexwarp: a GPU/CPU simulator of cerebral cortex folding on NVIDIA Warp.

A growing triangulated surface with plastic edge springs, bending springs and
logistic growth, integrated with Newmark's method (see ``docs/model.md``).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

__all__ = [
    "MEASURE_NAMES",
    "Batch",
    "CortexwarpError",
    "MeshError",
    "NumericalError",
    "Scene",
    "SceneError",
    "Simulation",
    "TriangleMesh",
    "grad",
    "load_scene",
    "make_phantom",
    "measures",
    "open_run",
    "run",
    "sweep",
]

_WHERE = {
    "MEASURE_NAMES": "measure",
    "measures": "measure",
    "Batch": "batch",
    "CortexwarpError": "errors",
    "MeshError": "errors",
    "NumericalError": "errors",
    "SceneError": "errors",
    "Scene": "scene",
    "load_scene": "scene",
    "Simulation": "simulation",
    "TriangleMesh": "mesh",
    "grad": "gradient",
    "make_phantom": "phantom",
    "run": "runner",
    "open_run": "output",
    "sweep": "sweeps",
}


def __getattr__(name: str):
    # Lazy: `import cortexwarp` stays cheap and does not initialise Warp until needed.
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'cortexwarp' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
