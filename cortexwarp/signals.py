"""One clean ending for every entry point on SIGINT, SIGTERM and SIGHUP.

A cluster scheduler stops a job with SIGTERM, a closed terminal sends SIGHUP and
Ctrl-C sends SIGINT; each must end a command the same way: the frame in progress
finished or dropped, ``run.json`` marked, every written frame kept, one line on
stderr and exit status 128 + the signal's number (130 SIGINT, 143 SIGTERM, 129 SIGHUP).

Use in an entry point::

    from . import signals

    def main(argv):
        with signals.handled():
            try:
                ...                                  # the work
            except KeyboardInterrupt as e:
                return signals.report(e, where="; ...")  # "cortexwarp: interrupted by SIGTERM; ..."

Inside :func:`handled`, each of the three signals raises :class:`Interrupted` in the
main thread. It is a ``KeyboardInterrupt``, so every ``except KeyboardInterrupt`` and
``finally`` that cleans up after Ctrl-C cleans up after all three; record ``e.name``
(``"SIGTERM"``) where the run says how it ended (``run.json``: status ``"interrupted"``,
``signal`` ``"SIGTERM"``). Wrap what must not be
cut midway (writing a frame) in :func:`deferred`: a signal that arrives there is acted
on when the block ends. SIGHUP stays ignored where the command was started with it
ignored (``nohup``); SIGINT is handled even where the shell ignores it for a
background job (``&``), so ``kill -INT`` stops one.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

__all__ = ["Interrupted", "handled", "deferred", "report", "SIGNALS"]

SIGNALS = tuple(s for s in (signal.SIGINT, getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if s is not None)
"""The signals that end a command cleanly."""


class Interrupted(KeyboardInterrupt):
    """A signal ended the command.

    Attributes:
        signum: the signal's number.
        name: its name, e.g. ``"SIGTERM"``.
        exit_code: 128 + ``signum`` (130 for SIGINT, 143 for SIGTERM, 129 for SIGHUP).

    ``str(e)`` is ``"interrupted by SIGTERM"``.
    """

    def __init__(self, signum: int = signal.SIGINT):
        self.signum = int(signum)
        self.name = signal.Signals(self.signum).name
        self.exit_code = 128 + self.signum
        super().__init__(f"interrupted by {self.name}")

    def __str__(self) -> str:
        return f"interrupted by {self.name}"


def report(e: KeyboardInterrupt, *, command: str = "cortexwarp", where: str = "") -> int:
    """Write the one stderr line of a command that ``e`` ended, ``"<command>: interrupted by
    SIGTERM<where>"`` (a plain Ctrl-C outside :func:`handled` reads as SIGINT); return its exit
    status."""
    stop = e if isinstance(e, Interrupted) else Interrupted()
    print(f"{command}: {stop}{where}", file=sys.stderr)
    return stop.exit_code


def _raise(signum, frame):
    raise Interrupted(signum)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def handled():
    """Within the block, SIGINT, SIGTERM and SIGHUP raise :class:`Interrupted`; the previous
    handlers come back after it. Outside the main thread (no signals reach it) this does nothing."""
    if not _main_thread():
        yield
        return
    previous = {}
    for signum in SIGNALS:
        current = signal.getsignal(signum)
        if signum == getattr(signal, "SIGHUP", None) and current is signal.SIG_IGN:
            continue  # nohup: the user asked for the run to outlive the terminal
        previous[signum] = current
        signal.signal(signum, _raise)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@contextlib.contextmanager
def deferred():
    """Hold SIGINT, SIGTERM and SIGHUP back until the block is done, then act on them as the
    handlers in place would (raise :class:`Interrupted` inside :func:`handled`).

    An interrupt inside HDF5's bindings can leave them locked, so a frame is written whole
    or not at all. Outside the main thread this does nothing.
    """
    if not _main_thread():
        yield
        return
    caught: list[int] = []
    previous = {signum: signal.signal(signum, lambda s, f: caught.append(s)) for signum in SIGNALS}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
    for signum in dict.fromkeys(caught):
        signal.raise_signal(signum)
