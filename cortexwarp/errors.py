"""Errors a user can cause, each rendered as one clear line by the command."""

from __future__ import annotations

import sys

__all__ = ["CortexwarpError", "MeshError", "SceneError", "NumericalError", "WriteError", "not_valid", "print_error"]


class CortexwarpError(Exception):
    """Base of every error caused by user input or by the run itself.

    The command prints ``str(error)`` and exits with :attr:`exit_code`,
    never a traceback.
    """

    exit_code = 2


def not_valid(name: str, kind: str, exc: BaseException) -> str:
    """The one-line message for a file a reader of ``kind`` (e.g. ``"STL"``) failed on:
    ``"<name>: not a valid <kind> file (<the reader's reason>)"``.

    The reason is left out where it would mislead: a library's own missing optional module
    (it tried to guess a text encoding), or numpy's advice to trust pickled data.
    """
    reason = " ".join(str(exc).split())
    if isinstance(exc, ImportError) or "allow_pickle" in reason or not reason:
        return f"{name}: not a valid {kind} file"
    if len(reason) > 160:
        reason = reason[:157] + "..."
    return f"{name}: not a valid {kind} file ({reason})"



def one_line(exc: BaseException) -> str:
    """An exception's message on one line (its type's name where it has none)."""
    return " ".join(str(exc).split()) or type(exc).__name__

class MeshError(CortexwarpError):
    """A surface that cannot be simulated: the message names the file and the defect."""


class SceneError(CortexwarpError):
    """One or more problems in a scene; :attr:`problems` lists every one.

    Each problem is a one-line string ``"<file>: <key>: <what is wrong and what is valid>"``.
    """

    def __init__(self, problems: list[str]):
        self.problems = [" ".join(str(p).split()) for p in problems]  # each one line
        super().__init__("\n".join(self.problems))


class NumericalError(CortexwarpError):
    """The run became numerically unstable: the stability monitor fired.

    Attributes:
        step: the failing step (1-based: the state after ``step`` steps is bad). For the
            energy check, which runs once per frame, the last step of the frame.
        frame: output frame the failing step belongs to.
        check: which check fired: "non-finite" (NaN or infinity), "displacement" (a vertex
            moved too far in one step) or "energy" (the energy grew beyond its bound).
    """

    exit_code = 3

    def __init__(self, message: str, *, step: int, frame: int | None = None, check: str = "non-finite"):
        self.step = step
        self.frame = frame
        self.check = check
        super().__init__(message)


class WriteError(CortexwarpError):
    """A file of the run could not be written (a full disk, a lost mount, no permission).

    The message names the path and the system's reason; every frame written before it stays
    readable. Exit status 1: the input was fine, the machine was not.
    """

    exit_code = 1


def print_error(message) -> None:
    """Write ``message`` to stderr as the commands report errors: ``cortexwarp: error: <line>``, one per line."""
    for line in str(message).splitlines() or [""]:
        print(f"cortexwarp: error: {line}", file=sys.stderr)
