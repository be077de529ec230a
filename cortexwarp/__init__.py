"""cortexwarp: a GPU/CPU simulator of cerebral cortex folding on NVIDIA Warp.

A growing triangulated surface with plastic edge springs, bending springs and
logistic growth, integrated with Newmark's method (see ``docs/model.md``).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

__version__ = "0.1.0"


def _kernels_from_checkout() -> None:
    # Installed, the kernels are the subpackage cortexwarp/kernels. In a source
    # checkout (python -m cortexwarp or python -m pytest from the repository root)
    # they sit beside this package, in kernels/: load them under the same name.
    here = Path(__file__).resolve().parent
    checkout = here.parent / "kernels" / "__init__.py"
    if (here / "kernels").is_dir() or not checkout.is_file() or "cortexwarp.kernels" in sys.modules:
        return
    spec = importlib.util.spec_from_file_location(
        "cortexwarp.kernels", checkout, submodule_search_locations=[str(checkout.parent)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules["cortexwarp.kernels"] = module
    spec.loader.exec_module(module)


_kernels_from_checkout()

__all__ = [
    "MEASURE_NAMES",
    "CortexwarpError",
    "MeshError",
    "NumericalError",
    "Scene",
    "SceneError",
    "Simulation",
    "TriangleMesh",
    "load_scene",
    "make_phantom",
    "measures",
    "run",
    "sweep",
]

_WHERE = {
    "MEASURE_NAMES": "measure",
    "measures": "measure",
    "CortexwarpError": "errors",
    "MeshError": "errors",
    "NumericalError": "errors",
    "SceneError": "errors",
    "Scene": "scene",
    "load_scene": "scene",
    "Simulation": "simulation",
    "TriangleMesh": "mesh",
    "make_phantom": "phantom",
    "run": "runner",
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
