"""``python -m cortexwarp batch SCENE... --out DIR``: several scenes stepped as one batch.

Each scene gets the run folder ``DIR/<scene file stem>`` (the layout of
``docs/outputs.md``, as ``cortexwarp SCENE`` writes it), with the same frames
bit for bit. A world that fails stops alone: its folder keeps every frame
before the failure and its ``run.json`` says why; the others run to their
``solver.frames``.

Exit status: 0 every world completed, 2 bad input (a scene, a device, scenes
that cannot share a batch, two scenes with one name), 3 some world failed
numerically, 130 interrupted.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time as _time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from .errors import CortexwarpError, NumericalError, print_error

__all__ = ["main", "run_batch"]


class _Parser(argparse.ArgumentParser):
    """Bad arguments raise CortexwarpError (one line, exit 2) instead of printing the usage."""

    def error(self, message: str):
        raise CortexwarpError(f"batch: {message} (see 'cortexwarp batch --help')")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="cortexwarp batch",
        description="Run several scenes as one batch on one device (the same kernel launches step every "
        "world) and write one run folder per scene under DIR.",
        epilog="exit status: 0 every world completed, 2 bad input, 3 some world failed numerically, 130 interrupted",
    )
    parser.add_argument("scenes", nargs="+", metavar="SCENE", help="scene files (TOML)")
    parser.add_argument("--out", required=True, metavar="DIR", help="folder of the run folders, DIR/<scene file stem>")
    parser.add_argument("--device", metavar="DEVICE", help="cpu, cuda or cuda:N (default: cuda if available, else cpu)")
    parser.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    return parser


class _World:
    """World w of a batch, read as a run reads a Simulation (for ``runner._read_frame``)."""

    def __init__(self, batch, w: int):
        self.batch, self.w = batch, w

    @property
    def step_count(self) -> int:
        return self.batch.step_counts[self.w]

    @property
    def time(self) -> float:
        return self.batch.time(self.w)

    def positions(self):
        return self.batch.positions(self.w)

    def measures(self, *, per_vertex: bool = False, hull=None) -> dict:
        return self.batch.world_measures(self.w, per_vertex=per_vertex, hull=hull)


def run_batch(scenes, *, out=None, folders=None, device: str | None = None, quiet: bool = True) -> list[str]:
    """Run ``scenes`` as one :class:`~cortexwarp.Batch`, writing ``out/<scene.name>`` for each
    (or the run folders ``folders``, one per scene, where given).

    Returns each world's final status (``"completed"`` or ``"failed: <message>"``).
    Raises CortexwarpError for bad input before anything is written, and passes
    KeyboardInterrupt on after every folder is closed (status ``"interrupted"``).
    """
    from . import signals
    from .batch import Batch
    from .constraints import fit_note
    from .output import check_run_folder
    from .runner import _read_frame, _write_frame, hull_threads, newton_warning, open_writer
    from .stability import stable_dt_warning

    if folders is None:
        names = [scene.name for scene in scenes]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise CortexwarpError(f"batch: two scenes would share the run folder {Path(out) / twice[0]}; give scene files distinct names")
        folders = [Path(out).absolute() / name for name in names]
    else:
        folders = [Path(f).absolute() for f in folders]
        names = [f.name for f in folders]
    for folder in folders:  # before the batch is built: a refusal is quick and touches no folder
        check_run_folder(folder)
    started = _time.perf_counter()
    batch = Batch(scenes, device=device)
    if not quiet:
        for w, name in enumerate(names):
            warning = stable_dt_warning(batch.dt[w], batch.stable_dt[w], batch.solver.name)
            if warning:
                print(f"cortexwarp: warning: {name}: {warning}", file=sys.stderr)
            if batch.fit_factors[w] is not None:
                print(f"cortexwarp: note: {name}: {fit_note(batch.fit_factors[w])}", file=sys.stderr)
    worlds = [_World(batch, w) for w in range(batch.num_worlds)]
    frames = [int(scene.solver.frames) for scene in scenes]
    writers = []
    open_worlds, warned = set(), set()  # warned: worlds warned of unconverged Newton solves

    def close(w: int, status: str, signal: str | None = None) -> None:
        wall = _time.perf_counter() - started
        with signals.deferred():
            writers[w].close(
                status, compile_time=batch.compile_time, run_time=wall - batch.compile_time, wall_time=wall, signal=signal
            )
        open_worlds.discard(w)

    def write(w: int, frame: int, this) -> None:
        """Write world w's frame (waiting for its hull); close the world after its last one."""
        warning = newton_warning(frame, _write_frame(writers[w], this))
        if warning and w not in warned and not quiet:
            warned.add(w)
            print(f"cortexwarp: warning: {names[w]}: {warning}", file=sys.stderr)
        if frame == frames[w]:
            close(w, "completed")
            if not quiet:
                print(f"{names[w]}: completed, {frame} frames in {folders[w]}")

    # Each world's frame is read right after the batch's steps, its convex hull started on one
    # of the host's hull threads, and written after the next frame's steps and reads: with
    # many worlds, their hulls (the measures' largest cost) run side by side.
    hulls = ThreadPoolExecutor(max_workers=hull_threads(), thread_name_prefix="cortexwarp-hull")
    pending: collections.deque = collections.deque()  # (world, frame number, frame read), oldest first
    try:
        for w, (scene, world) in enumerate(zip(scenes, batch.model.worlds.models)):
            writers.append(
                open_writer(scene, folders[w], faces=batch.faces(w), model=world, device=batch.device, device_name=batch.device_name)
            )
            open_worlds.add(w)
            pending.append((w, 0, _read_frame(worlds[w], hulls)))
        for frame in range(1, max(frames) + 1):
            batch.step(batch.steps_per_frame)
            status = batch.status()
            earlier = len(pending)  # the last frame's reads, written below
            for w in sorted(open_worlds):
                if status[w] == "running":
                    pending.append((w, frame, _read_frame(worlds[w], hulls)))
                    if frame == frames[w]:
                        batch.finish(w)
            for _ in range(earlier):
                write(*pending.popleft())  # popped first: an interrupt in the write does not write it again
            for w in sorted(open_worlds):
                if status[w].startswith("failed"):
                    message = f"{batch.error(w)} Every frame up to {frame - 1} is in {folders[w]}."
                    close(w, f"failed: {message}")
                    if not quiet:
                        print(f"cortexwarp: error: {names[w]}: {message}", file=sys.stderr)
        while pending:
            write(*pending.popleft())
    except KeyboardInterrupt as e:
        while pending:
            w, _, this = pending.popleft()
            if w in open_worlds:
                _write_frame(writers[w], this)
        for w in sorted(open_worlds):
            close(w, "interrupted", getattr(e, "name", "SIGINT"))
        raise
    except BaseException as e:
        for w in sorted(open_worlds):
            close(w, f"failed: {e}")
        raise
    finally:
        hulls.shutdown(wait=True, cancel_futures=True)
    return batch.status()


def main(argv: list[str]) -> int:
    """``cortexwarp batch``: return the exit status."""
    from . import signals

    with signals.handled():
        return _main(argv)


def _main(argv: list[str]) -> int:
    from . import signals

    out = None
    try:
        args = _parser().parse_args(argv)
        out = args.out
        from .device import resolve_device
        from .scene import load_scene

        scenes = [load_scene(path) for path in args.scenes]
        device = resolve_device(args.device) if args.device is not None else None
        from .cli import draw_measures, run_json_stamp

        folders = [Path(args.out).absolute() / scene.name for scene in scenes]
        before = [run_json_stamp(folder) for folder in folders]
        try:
            status = run_batch(scenes, out=args.out, device=device, quiet=args.quiet)
        finally:  # a run writes data only: each world's measures.png, however the batch ended
            for folder, stamp in zip(folders, before):
                draw_measures(folder, stamp)
    except CortexwarpError as e:
        print_error(e)
        return e.exit_code
    except KeyboardInterrupt as e:
        return signals.report(e, where=f"; every finished frame is in {out}" if out is not None else "")
    return 0 if all(s == "completed" for s in status) else NumericalError.exit_code
