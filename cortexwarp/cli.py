"""The command: ``python -m cortexwarp [SCENE] [--device D] [--out DIR] [-o KEY=VALUE ...] [--quiet]``,
and its subcommands ``phantom`` (write the phantom's surface and masks), ``batch`` (several scenes as one batch) and ``reproduce``
(the paper's experiments and figures).

Exit status: 0 the run completed, 1 a file could not be written (full disk; the frames
before it are kept), 2 bad input (scene, mesh, device, run folder), 3 numerical failure
(NaN or infinity; the frames before it are kept), 130 / 143 / 129 interrupted by SIGINT /
SIGTERM / SIGHUP (the frames written are kept).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

from . import signals
from .errors import CortexwarpError
from .errors import print_error as _error

__all__ = ["main"]

EXIT_INTERRUPTED = 130
"""Exit status after Ctrl-C (SIGINT); SIGTERM gives 143 and SIGHUP 129 (128 + the signal)."""


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="cortexwarp",
        description="Simulate the folding of a growing cortical surface and write a run folder "
        "(frames.h5, measures.csv, series.pvd, final.ply, run.json).",
        epilog="subcommands: 'cortexwarp phantom --help', 'cortexwarp reproduce --help', 'cortexwarp show --help', "
        "'cortexwarp batch --help', 'cortexwarp sweep --help', 'cortexwarp check --help', 'cortexwarp fit --help'. "
        "exit status: 0 done, 1 write error (full disk), 2 bad input, 3 numerical failure (NaN or inf), "
        "130/143/129 interrupted by SIGINT/SIGTERM/SIGHUP",
    )
    parser.add_argument("scene", nargs="?", metavar="SCENE", help="scene file (TOML); without it the built-in default scene runs")
    parser.add_argument("--device", metavar="DEVICE", help="cpu, cuda or cuda:N (default: cuda if available, else cpu)")
    parser.add_argument("--out", metavar="DIR", help="run folder (default: output.dir of the scene, else runs/<scene name>)")
    parser.add_argument(
        "-o",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene key, e.g. -o model.growth_rate=0.004 (repeatable; VALUE is read as TOML)",
    )
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run in the run folder (it is kept until this run has written a frame)")
    parser.add_argument(
        "--resume", action="store_true",
        help="continue the run in the run folder from its last checkpoint, bit for bit (more frames: -o solver.frames=N)",
    )
    parser.add_argument(
        "--allow-device-change", action="store_true",
        help="with --resume: continue a checkpoint of the other device kind (frames differ at float32 rounding)",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    parser.add_argument("--version", action="version", version=f"cortexwarp {__version__}")
    return parser


#: Subcommands: the first argument picks one; anything else is a scene file.
SUBCOMMANDS = {
    "phantom": "cortexwarp.phantom_command",
    "reproduce": "cortexwarp.reproduce",
    "check": "cortexwarp.check",
    "show": "cortexwarp.show",
    "fit": "cortexwarp.fit",  # fit a growth field to a target surface (docs/inverse.md)
    "batch": "cortexwarp.batch_command",  # several scenes in the same launches (docs/batch.md)
    "sweep": "cortexwarp.sweeps",
}


def main(argv: list[str] | None = None) -> int:
    """Run the command with ``argv`` (default: ``sys.argv[1:]``); return the exit status.

    The names in :data:`SUBCOMMANDS` are subcommands (each has its own ``--help``); a scene
    file named like one is given as ``./phantom``. Warnings of the libraries underneath (a
    font without a glyph, a reader's overflow) are not shown: each problem is cortexwarp's
    own line. Output piped into a reader that stopped (``| head``) ends the command quietly,
    exit status 1.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # cortexwarp reports through its own lines, never warnings
        try:
            return _main(argv)
        except BrokenPipeError:
            try:  # nothing more reaches the reader; keep the interpreter from reporting it at exit
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            except (OSError, ValueError):
                pass
            return 1


def _main(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in SUBCOMMANDS:
        import importlib

        return importlib.import_module(SUBCOMMANDS[argv[0]]).main(argv[1:])
    args = _parser().parse_args(argv)
    out = None
    with signals.handled():
        try:
            from .scene import Scene, load_scene

            if args.scene is not None:
                scene = load_scene(args.scene, overrides=args.overrides)
            elif args.overrides:
                scene = Scene().with_overrides(args.overrides)
            else:
                scene = Scene()

            from .device import resolve_device
            from .runner import resolve_out, run

            device = resolve_device(args.device) if args.device is not None else None
            out = resolve_out(scene, args.out)
            before = run_json_stamp(out)
            try:
                run(
                    scene, out=out, device=device, quiet=args.quiet, resume=args.resume,
                    allow_device_change=args.allow_device_change, overwrite=args.overwrite,
                )
            finally:
                draw_measures(out, before)
        except CortexwarpError as e:  # NumericalError included: exit status 3
            _error(str(e))
            return e.exit_code
        except KeyboardInterrupt as e:
            return signals.report(e, where=f"; every finished frame is in {out}" if out is not None else "")
    return 0


def run_json_stamp(folder):
    """What identifies ``folder``'s ``run.json`` as it is now (None where there is none): give it
    to :func:`draw_measures` to draw only where the run in between wrote the folder."""
    try:
        st = (folder / "run.json").stat()
    except OSError:
        return None
    return (st.st_ino, st.st_mtime_ns, st.st_size)


def draw_measures(folder, before=False) -> None:
    """Draw ``measures.png`` of the run in ``folder`` after the run, however it ended (a run
    writes data only): only where this process wrote a frame there, and ``run.json`` is not
    what it was ``before`` (:func:`run_json_stamp` taken before the run; a run refused before
    it wrote must not touch the earlier run's folder); a note where it cannot.
    Every command that runs scenes calls it after each run."""
    import json

    if before is not False and run_json_stamp(folder) == before:
        return
    try:
        info = json.loads((folder / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return
    if info.get("pid") != os.getpid() or not info.get("frames_written"):
        return
    from .figures import measures_figure

    with signals.deferred():
        try:
            measures_figure(folder)
        except (OSError, CortexwarpError) as e:
            print(f"cortexwarp: note: {folder / 'measures.png'} not drawn: {e}", file=sys.stderr)
