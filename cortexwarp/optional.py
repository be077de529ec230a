"""Optional dependencies: one place that imports them and says how to install them."""

from __future__ import annotations

import importlib

from .errors import CortexwarpError

__all__ = ["require"]

#: Module -> the pip command that installs it (an extra of cortexwarp where there is one).
INSTALL = {
    "pandas": "pip install pandas",
    "imageio": "pip install 'cortexwarp[video]'",
    "imageio_ffmpeg": "pip install 'cortexwarp[video]'",
    "nibabel": "pip install 'cortexwarp[nifti]'",
    "distributed": "pip install 'cortexwarp[sweep]'",
    "dask_cuda": "pip install dask-cuda",
}


def require(module: str, purpose: str):
    """Import ``module`` and return it, or raise :class:`CortexwarpError` (exit status 2)
    saying that ``purpose`` needs it and the exact ``pip install`` that adds it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        command = INSTALL.get(module, f"pip install {module}")
        raise CortexwarpError(f"{purpose} needs {module}: {command}") from None
