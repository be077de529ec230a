"""Warp start-up and device names: the one place that initialises Warp.

Every entry point that needs a device (the simulation, the measures, the
renderer, the command) asks :func:`resolve_device`, so Warp is initialised once,
quietly, and a device that is not there is an input error, not a traceback.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile

import warp as wp

from .errors import CortexwarpError

__all__ = ["available_devices", "load_kernels", "resolve_device"]

_warp_ready = False


_NO_DRIVER = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"
"""Warp's native notice on a machine without a GPU driver: noise on a CPU run (a missing
GPU is reported by :func:`resolve_device` where one is asked for)."""


@contextlib.contextmanager
def _without_driver_notice():
    """Capture what native code writes to file descriptor 2 in the block and pass it on to
    stderr, all but Warp's notice of a missing CUDA driver."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):
        yield
        return
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            lines = captured.read().decode("utf-8", "replace").splitlines(keepends=True)
            kept = "".join(line for line in lines if not line.startswith(_NO_DRIVER))
            if kept:
                sys.stderr.write(kept)
                sys.stderr.flush()


def _init_warp() -> None:
    global _warp_ready
    if not _warp_ready:
        wp.config.log_level = wp.LOG_WARNING
        with _without_driver_notice():
            wp.init()
        _warp_ready = True


def available_devices() -> list[str]:
    """The Warp devices of this machine: ``"cpu"``, then ``"cuda:0"``, ``"cuda:1"``, ... (Warp started quietly)."""
    _init_warp()
    return ["cpu"] + [d.alias for d in wp.get_cuda_devices()]


def resolve_device(device: str | None) -> str:
    """A Warp device alias for ``device``: None means CUDA if available, else the CPU.

    Accepts "cpu", "cuda" (the first GPU) and "cuda:N"; anything else, or a GPU that is
    not there, raises :class:`CortexwarpError` naming the valid choices.
    """
    available = available_devices()
    if device is None:
        return available[1] if len(available) > 1 else "cpu"
    name = str(device)
    if name == "cuda":
        name = "cuda:0"
    if name not in available:
        raise CortexwarpError(f"device {device!r} is not available; valid: {', '.join(available)}")
    return name


def load_kernels(kernels, device: str) -> None:
    """Compile (or load from Warp's kernel cache) the modules of ``kernels`` on ``device``, each
    once, up to four at once: each step kernel is a module of its own, and a cold cache compiles
    them all before a run's first step. The compilers run outside Python's lock, Warp's code
    generation before them inside it: on a CPU, whose compiler is quick, that leaves little to
    gain."""
    modules = list(dict.fromkeys(kernel.module for kernel in kernels))
    wp.force_load(device=device, modules=modules, max_workers=min(4, os.cpu_count() or 1))
