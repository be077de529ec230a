"""Warp start-up and device names: the one place that initialises Warp.

Every entry point that needs a device (the simulation, the measures, the
renderer, the command) asks :func:`resolve_device`, so Warp is initialised once,
quietly, and a device that is not there is an input error, not a traceback.
"""

from __future__ import annotations

import warp as wp

from .errors import CortexwarpError

__all__ = ["resolve_device"]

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
