"""A whole run: a scene stepped frame by frame on a device, every frame written to a run folder.

Importing this module is cheap (the standard library only); Warp and the file
writers load when a run starts.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import sys
import threading
import time as _time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TextIO

from . import signals
from .errors import CortexwarpError, NumericalError

__all__ = ["run", "RunResult", "FrameProgress", "resolve_out"]


@dataclass(frozen=True)
class RunResult:
    """What a finished run did.

    Attributes:
        out: the run folder (absolute).
        status: ``"completed"`` (a run that ends otherwise raises).
        frames_written: frames in ``frames.h5``, frame 0 (the initial mesh) included.
        steps: steps done.
        compile_time: seconds spent loading and compiling kernels and capturing graphs
            (``Simulation.compile_time``).
        run_time: every other second of the run: building the model on the device,
            the steps, the measures and writing the outputs (``wall_time - compile_time``).
        wall_time: seconds from the start of the run to its end.
        measures: the scalar measures of the last frame.
    """

    out: Path
    status: str
    frames_written: int
    steps: int
    compile_time: float
    run_time: float
    wall_time: float
    measures: dict[str, float]


@dataclass(frozen=True)
class FrameProgress:
    """Passed to a run's ``progress`` callback after each frame is written.

    Attributes:
        frame: the frame just written (0 is the initial mesh).
        frames: the last frame of the run.
        step: steps done.
        time: simulated time reached.
        measures: the frame's scalar measures.
        steps_per_second: steps per wall-clock second of stepping so far, compiling and
            graph capture left out (None at frame 0).
        eta: estimated seconds to the end of the run, from the mean wall time of a frame
            so far, compiling left out (None at frame 0).
    """

    frame: int
    frames: int
    step: int
    time: float
    measures: dict[str, float]
    steps_per_second: float | None
    eta: float | None


def resolve_out(scene, out: str | os.PathLike | None = None) -> Path:
    """The run folder (absolute): ``out`` if given, else ``scene.output.dir``, else
    ``runs/<scene file stem>`` (``runs/default`` for a scene without a file) in the
    current directory."""
    if out is not None and not str(out).strip():
        raise CortexwarpError("--out: an empty path; name the run folder, e.g. --out runs/mine")
    if out is None:
        out = scene.output.dir
    if out is None:
        out = Path("runs") / scene.name
    return Path(out).absolute()


def run(
    scene,
    *,
    out: str | os.PathLike | None = None,
    device: str | None = None,
    quiet: bool = True,
    progress: Callable[[FrameProgress], None] | None = None,
    resume: bool = False,
    allow_device_change: bool = False,
    overwrite: bool = False,
) -> RunResult:
    """Run ``scene`` and write its run folder (layout in ``docs/outputs.md``).

    Frame 0 is the initial mesh; each further frame is ``scene.solver.steps_per_frame``
    steps later, up to ``scene.solver.frames``. Each frame is read from the device after
    its steps; the host computes its convex hull (the gyrification index, the measures'
    largest cost) on a thread of its own while the device steps the next frames, and the
    frame is written once the hull is done: after the next frame's steps, or where the
    device steps a frame faster than the host computes a hull, up to :func:`hull_threads`
    frames later (that many hulls at once). A run that stops (a numerical failure, an
    interrupt) first writes every frame it finished.

    Args:
        scene: a :class:`~cortexwarp.Scene`.
        out: the run folder; None: see :func:`resolve_out`.
        device: "cpu", "cuda" or "cuda:N"; None: CUDA if available, else the CPU.
        quiet: False: a progress bar on stderr and a summary on stdout, as the command shows.
        progress: called with a :class:`FrameProgress` after each frame (instead of the
            progress bar).
        resume: continue the run in the folder from its last checkpoint (``--resume``;
            ``docs/outputs.md``, *Checkpoints and resuming*): the frames written are bit for
            bit those of a run never stopped. Refused (CortexwarpError, nothing touched)
            without a whole checkpoint, with a scene that changes the trajectory, or from
            the other device kind unless ``allow_device_change``.
        allow_device_change: resume a checkpoint of the other device kind (CPU, CUDA);
            the frames then differ from an uninterrupted run's at float32 rounding level.
        overwrite: replace an earlier run in the folder (without it, such a folder is an
            input error); the earlier run is replaced only once this one has written a
            frame and closed without a write error (:class:`~cortexwarp.output.RunWriter`).

    The run writes data only; ``measures.png`` is drawn by the command afterwards
    (:func:`cortexwarp.figures.measures_figure`). Warnings and notes go to ``run.log``
    and ``run.json`` (and to stderr unless ``quiet``).

    A checkpoint is written after frame 0, every ``scene.output.checkpoint_every`` frames
    and after the last frame (none with ``checkpoint_every = 0``).

    Timings: ``compile_time`` is what the simulation reports as spent loading and
    compiling its kernels and capturing frame graphs, wherever in the run that happened;
    ``run_time`` is the rest of the wall time (model setup, steps, measures, writing).
    Both are written to ``run.json`` however the run ends.

    Raises:
        CortexwarpError: bad input (scene, mesh, device, a folder holding an earlier run
            without ``overwrite`` or ``resume``); nothing is written when the scene or its mesh is bad.
        WriteError: a file could not be written (full disk); every earlier frame is kept.
        NumericalError: the stability monitor fired (NaN or infinity, a too large step,
            energy growth; see :meth:`Simulation.step`); its message names the frame, the
            step, the check, the estimated stable dt and the options, and every frame before
            it stays in the run folder (``run.json`` status ``"failed: <message>"``).
        KeyboardInterrupt: passed on after the files are closed (status ``"interrupted"``,
            ``signal`` the signal's name: :class:`~cortexwarp.signals.Interrupted`).
    """
    from .constraints import fit_note
    from .simulation import Simulation
    from .stability import stable_dt_warning

    started = _time.perf_counter()
    folder = resolve_out(scene, out)
    checkpoint = resume_point(folder, scene) if resume else None  # before the model is built: a refusal is quick
    if checkpoint is None:
        from .output import check_run_folder

        check_run_folder(folder, overwrite=overwrite)
    if checkpoint is not None:
        from .device import resolve_device

        device = resolve_device(device)
        _check_device(checkpoint, device, allow_device_change)
    with _slow_notice("loading and checking the mesh, building the model on the device", quiet):
        sim = Simulation(scene, device=device)
    if sim.mesh.topology.boundary_vertex.all():
        raise CortexwarpError(
            f"{sim.mesh.name}: every vertex of its {sim.mesh.num_triangles} triangle(s) lies on the boundary; the "
            "curvature measures a run writes need interior vertices (a single triangle or strip has none)"
        )
    if checkpoint is not None:
        from .checkpoint import mesh_digest

        if mesh_digest(sim.mesh.vertices, sim.mesh.faces) != checkpoint.mesh_sha256:
            raise CortexwarpError(
                f"{folder}: cannot resume: the scene's initial mesh differs from the run's (its file changed?); "
                "resume with the run's own mesh, or start a new run folder"
            )
        initial_positions = sim.positions()  # frame 0 as the run computed it: the snapshots' displacement is from it
        sim.set_state(checkpoint.state)
    notes = []
    warning = stable_dt_warning(sim.dt, sim.stable_dt, sim.solver.name)
    if warning:
        notes.append(("warning", warning))
    if sim.repair is not None:
        notes.append(("note", f"{sim.mesh.name}: {sim.repair.summary()}"))
    if sim.fit_factor is not None:
        notes.append(("note", f"{sim.mesh.name}: {fit_note(sim.fit_factor)}"))
    frames = int(scene.solver.frames)
    bar = None
    if progress is None and not quiet:
        progress = bar = ProgressBar(sys.stderr)
    writer = open_writer(
        scene, folder, faces=sim.faces, model=sim.model, device=sim.device, device_name=sim.device_name, repair=sim.repair,
        source=sim.restart.provenance() if sim.restart is not None else None,
        resume_frame=checkpoint.frame if checkpoint is not None else None,
        initial_positions=initial_positions if checkpoint is not None else None,
        overwrite=overwrite,
    )
    scene_dict = scene.to_dict()
    every = int(scene.output.checkpoint_every)
    first = checkpoint.frame if checkpoint is not None else 0

    def due(frame: int) -> bool:
        """Whether ``frame`` gets a checkpoint (``output.checkpoint_every``, and the last frame)."""
        return bool(every) and (frame % every == 0 or frame == frames)

    def report(kind: str, message: str) -> None:
        writer.log(kind, message)
        if not quiet:
            if bar is not None:
                bar.finish()
            print(f"cortexwarp: {kind}: {message}", file=sys.stderr)

    def close(status: str, signal: str | None = None) -> tuple[float, float, float]:
        wall = _time.perf_counter() - started
        compile_time = sim.compile_time
        try:
            with signals.deferred():
                writer.close(status, compile_time=compile_time, run_time=wall - compile_time, wall_time=wall, signal=signal)
        finally:
            if bar is not None:
                bar.finish()
        return compile_time, wall - compile_time, wall

    frame = 0
    warned = set()
    stepping = 0.0  # wall seconds in sim.begin_step and sim.end_step, compiling left out
    framing = 0.0  # wall seconds of whole frames (step, measures, write), compiling left out
    depth = hull_threads()

    def write() -> dict[str, float]:
        """Write the oldest pending frame; then the first warning of each kind and the progress
        callback. Returns its scalar measures."""
        done, this = pending.popleft()  # an interrupt after the write must not write it again
        measures = _write_frame(writer, this)
        _keep(writer, sim, this, done, scene_dict)
        if measures.get("fallback_steps") and "fallback" not in warned:
            warned.add("fallback")
            report(
                "warning",
                f"frame {done}: {measures['fallback_steps']:.0f} steps ended with every moved "
                "vertex put back (self-intersection passes ran out: self_intersection.max_passes); "
                "later frames may too: see fallback_steps in measures.csv",
            )
        newton = newton_warning(done, measures)
        if newton and "newton" not in warned:
            warned.add("newton")
            report("warning", newton)
        if progress is not None:
            if done == 0:
                progress(FrameProgress(0, frames, this.step, this.time, measures, None, None))
            else:
                stepped = frame - first  # frames stepped so far (more than written while frames are pending)
                rate = stepped * sim.steps_per_frame / stepping if stepping > 0 else math.inf
                progress(FrameProgress(done, frames, this.step, this.time, measures, rate, framing / stepped * (frames - done)))
        return measures

    def write_all() -> dict[str, float]:
        measures = {}
        while pending:
            measures = write()
        return measures

    # Frame k is read from the device right after its steps, and its convex hull computed on
    # one of ``depth`` host threads while the device steps the next frames. Each frame is
    # written once its hull is done, and at the latest during the steps of frame k + depth:
    # a run on a fast device, whose frame of steps takes less than a hull, keeps up to
    # ``depth`` hulls going at once instead of waiting for each. The writes happen between
    # launching a frame's steps and checking them, so that on a GPU they overlap the steps.
    hulls = ThreadPoolExecutor(max_workers=depth, thread_name_prefix="cortexwarp-hull")
    pending: collections.deque = collections.deque()  # (frame number, _Frame), oldest first
    try:
        for kind, message in notes:
            report(kind, message)
        if checkpoint is None:
            pending.append((0, _read_frame(sim, hulls, state=due(0))))  # frame 0
        for frame in range(first + 1, frames + 1):
            t0, c0 = _time.perf_counter(), sim.compile_time
            try:
                steps = sim.begin_step(sim.steps_per_frame)  # on a GPU the device steps while the host writes
                t1 = _time.perf_counter()
                while pending and (len(pending) >= depth or _hull_done(pending[0][1])):
                    write()
                t2 = _time.perf_counter()
                sim.end_step(steps)
            except NumericalError as e:
                write_all()
                raise NumericalError(
                    f"{e} Every frame up to {frame - 1} is in {folder}.", step=e.step, frame=frame, check=e.check
                ) from e
            t3, c3 = _time.perf_counter(), sim.compile_time
            stepping += (t1 - t0) + (t3 - t2) - (c3 - c0)
            pending.append((frame, _read_frame(sim, hulls, state=due(frame))))
            framing += (_time.perf_counter() - t0) - (sim.compile_time - c0)
        measures = write_all()
    except KeyboardInterrupt as e:
        while pending:
            done, this = pending.popleft()
            _write_frame(writer, this)
            _keep(writer, sim, this, done, scene_dict)
        close("interrupted", getattr(e, "name", "SIGINT"))
        raise
    except BaseException as e:
        close(f"failed: {e}")
        raise
    finally:
        hulls.shutdown(wait=True, cancel_futures=True)
    compile_time, run_time, wall = close("completed")
    result = RunResult(folder, "completed", writer.frames_written, sim.step_count, compile_time, run_time, wall, measures)
    if not quiet:
        print(summary(result), file=sys.stdout)
    return result


def resume_point(folder: Path, scene):
    """The last checkpoint of the run in ``folder``, checked against ``scene``.

    Raises:
        CortexwarpError: no run or no checkpoint there, a damaged one, a scene that differs
            from the run's in a key that changes the trajectory (named), or no frame left to run.
    """
    from .checkpoint import latest_checkpoint, read_checkpoint, trajectory_differences

    if not (folder / "frames.h5").is_file():
        raise CortexwarpError(f"{folder}: no run to resume (no frames.h5); run without --resume to start one")
    path = latest_checkpoint(folder)
    if path is None:
        raise CortexwarpError(
            f"{folder}: no checkpoint to resume from (output.checkpoint_every = 0, or the run stopped before its first); "
            "run without --resume to start again"
        )
    checkpoint = read_checkpoint(path)
    committed = _committed_frames(folder / "frames.h5")
    if checkpoint.frame >= committed:
        raise CortexwarpError(
            f"{folder / 'frames.h5'}: holds {committed} committed frames, fewer than the last checkpoint ({path.name}) "
            "needs; delete the checkpoints of later frames to resume from an earlier one"
        )
    differ = trajectory_differences(checkpoint.scene, scene.to_dict())
    if differ:
        raise CortexwarpError(
            f"{folder}: cannot resume: the scene differs from the run's in {', '.join(differ)}, which change the "
            "trajectory (only solver.frames and [output] may change); resume with the run's scene, or start a new run folder"
        )
    if int(scene.solver.frames) <= checkpoint.frame:
        raise CortexwarpError(
            f"{folder}: nothing to resume: the last checkpoint is of frame {checkpoint.frame} and solver.frames is "
            f"{scene.solver.frames}; raise solver.frames (-o solver.frames=N) to extend the run"
        )
    return checkpoint


def _committed_frames(path: Path) -> int:
    """The frames of the run file ``frames.h5`` at ``path`` a reader may use (committed and whole)."""
    import h5py

    from .mesh import frames_readable

    try:
        with h5py.File(path, "r", locking=False) as h5:
            return frames_readable(h5)
    except OSError as e:
        raise CortexwarpError(f"{path}: not a readable HDF5 file ({e}); it cannot be resumed") from None


def _check_device(checkpoint, device: str, allowed: bool) -> None:
    """Refuse a checkpoint of the other device kind unless ``allowed``: its bits would not repeat."""
    if checkpoint.device_kind != device.split(":")[0] and not allowed:
        raise CortexwarpError(
            f"{checkpoint.path}: written on {checkpoint.device} ({checkpoint.device_name}), resuming on {device}: the run "
            "would continue, but its frames would differ from an uninterrupted run's at float32 rounding level "
            "(the devices round differently); pass --allow-device-change to continue anyway"
        )


def open_writer(
    scene, folder: Path, *, faces, model, device: str, device_name: str, repair=None, source=None, resume_frame=None,
    initial_positions=None, overwrite: bool = False,
):
    """The :class:`~cortexwarp.output.RunWriter` of ``scene``'s run folder ``folder``: its
    ``faces``, its ``model``'s per-triangle fields, the device, and the initial ``repair``
    (a :class:`~cortexwarp.repair.RepairResult`, or None). A batch opens one per world.
    ``source``, ``resume_frame``, ``initial_positions`` and ``overwrite`` go to the writer as
    they are (a restart's provenance, a resumed run, replacing an earlier run)."""
    from .output import RunWriter
    from .surfaces import anatomical_structure

    return RunWriter(
        folder,
        faces=faces,
        scene_toml=scene.to_toml(),
        scene=scene.to_dict(),
        frames=int(scene.solver.frames),
        mesh_every=scene.output.mesh_every,
        formats=scene.output.formats,
        device=device,
        device_name=device_name,
        triangle_fields={"growth_rate": model.growth_rate_host, "carrying_capacity": model.carrying_capacity_host},
        initial_repair=repair.to_dict() if repair is not None else None,
        coordinate_scale=getattr(scene.mesh, "scale", 1.0),
        structure=anatomical_structure(getattr(scene.mesh, "source", None)),
        source=source,
        resume_frame=resume_frame,
        initial_positions=initial_positions,
        overwrite=overwrite,
    )


SLOW_SETUP = 10.0
"""Seconds of setup (a large mesh loaded and checked) after which the command says what it is doing."""


@contextlib.contextmanager
def _slow_notice(what: str, quiet: bool):
    """Print ``cortexwarp: <what> ...`` on stderr where the block takes longer than
    :data:`SLOW_SETUP` seconds, and how long it took once it is done; nothing where ``quiet``."""
    if quiet:
        yield
        return
    started = _time.perf_counter()
    timer = threading.Timer(SLOW_SETUP, lambda: print(f"cortexwarp: {what} ...", file=sys.stderr, flush=True))
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
    if _time.perf_counter() - started >= SLOW_SETUP:
        print(f"cortexwarp: {what}: done in {_time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)


@dataclass
class _Frame:
    """A frame read from the device: its step, time, positions and measures (the gyrification
    index a Future while its convex hull is computed)."""

    step: int
    time: float
    positions: object
    measures: dict
    state: object = None
    """The simulation's :class:`~cortexwarp.checkpoint.SimulationState` at the frame, for its
    checkpoint, or None."""


def _read_frame(sim, hulls=None, *, state: bool = False) -> _Frame:
    """The simulation's current frame, its convex hull started in ``hulls`` (an executor; None:
    computed now); with ``state``, a host copy of the whole state for the frame's checkpoint."""
    measures = sim.measures(per_vertex=True) if hulls is None else sim.measures(per_vertex=True, hull=hulls)
    return _Frame(sim.step_count, sim.time, sim.positions(), measures, sim.state() if state else None)


def _keep(writer, sim, frame: _Frame, number: int, scene_dict) -> None:
    """Write the checkpoint of ``frame`` (number ``number``) where it holds a state, once the frame
    is committed in ``frames.h5``."""
    if frame.state is not None:
        from .checkpoint import write_checkpoint

        writer.wait_committed()
        with signals.deferred():
            write_checkpoint(writer.out, sim, frame=number, scene_dict=scene_dict, state=frame.state)


def newton_warning(done: int, measures: dict) -> str | None:
    """The warning of frame ``done`` whose implicit steps stopped above the Newton tolerance, or None."""
    if not measures.get("newton_failed_steps"):
        return None
    return (
        f"frame {done}: {measures['newton_failed_steps']:.0f} implicit steps stopped "
        f"above solver.newton_tolerance (largest relative residual {measures['newton_residual']:.3g}); "
        "later frames may too: see newton_failed_steps in measures.csv"
    )


def _write_frame(writer, frame: _Frame) -> dict[str, float]:
    """Write a frame read by :func:`_read_frame` (waiting for its hull); return its scalar measures."""
    measures = {k: v.result() if isinstance(v, Future) else v for k, v in frame.measures.items()}
    with signals.deferred():
        writer.write_frame(step=frame.step, time=frame.time, positions=frame.positions, measures=measures)
    return {k: float(v) for k, v in measures.items() if getattr(v, "ndim", 0) == 0}


def hull_threads() -> int:
    """Host threads a run computes its frames' convex hulls on (Qhull releases the GIL): up to
    8, leaving one core to the run's own thread; also the most frames a frame is written late.
    A hull of the paper's 10,242 vertices takes 15 to 30 ms, its frame of steps on a GPU about 5."""
    return max(1, min(8, (os.cpu_count() or 1) - 1))


def _hull_done(frame: _Frame) -> bool:
    """Whether ``frame``'s measures are all known (its convex hull, on a host thread, is done)."""
    return all(v.done() for v in frame.measures.values() if isinstance(v, Future))


def summary(result: RunResult) -> str:
    """A few lines for the end of a run: the folder, the counts and timings, the final measures."""
    lines = [
        f"run folder: {result.out}",
        f"frames: {result.frames_written} (steps: {result.steps}); compile time {result.compile_time:.2f} s, "
        f"run time {result.run_time:.2f} s",
    ]
    width = max(len(k) for k in result.measures)
    lines += [f"  {k:<{width}}  {v:.6g}" for k, v in result.measures.items()]
    return "\n".join(lines)


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--"
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    if seconds >= 60:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds}s"


class ProgressBar:
    """A one-line progress display of a run on ``stream``.

    On a terminal the line is redrawn in place after every frame; otherwise (a log
    file, a pipe) a line is written at frame 0, about every tenth of the run and at
    the last frame.
    """

    WIDTH = 20

    def __init__(self, stream: TextIO):
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._decile = -1
        self._drawn = 0

    def __call__(self, p: FrameProgress) -> None:
        line = self.format(p)
        if self.tty:
            self.stream.write("\r" + line.ljust(self._drawn))
            self._drawn = len(line)
        else:
            decile = 10 * p.frame // max(p.frames, 1)
            if decile <= self._decile and p.frame != p.frames:
                return
            self._decile = decile
            self.stream.write(line + "\n")
        self.stream.flush()

    def finish(self) -> None:
        """End the line drawn on a terminal."""
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = 0

    def format(self, p: FrameProgress) -> str:
        """The progress line for ``p``."""
        done = p.frame / p.frames if p.frames else 1.0
        filled = int(round(done * self.WIDTH))
        digits = len(str(p.frames))
        rate = "-- steps/s" if p.steps_per_second is None else f"{p.steps_per_second:,.0f} steps/s"
        eta = "--" if p.eta is None else _duration(p.eta)
        return (
            f"frame {p.frame:>{digits}}/{p.frames} [{'#' * filled}{'.' * (self.WIDTH - filled)}] {100 * done:3.0f}%"
            f"  {rate}  ETA {eta}"
            f"  area {p.measures['area']:.6g}  mean|H| {p.measures['mean_abs_mean_curvature']:.4g}"
        )
