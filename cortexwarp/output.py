"""The run folder: its writer (:class:`RunWriter`, frame by frame as the run goes) and its
readers (:func:`open_run`, and :func:`load_run` that reads a trajectory into memory for the
figures), side by side so that all follow one layout.

The layout is a public contract (other tools read it), documented in one place:
``docs/outputs.md`` (``frames.h5``'s datasets, ``measures.csv``, the snapshots,
``run.json``). Every frame is flushed to disk while the next one is computed (see
:func:`cortexwarp.run`), so a run that fails or is stopped keeps every finished frame readable.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import json
import math
import os
import platform
import re
import shutil
import socket
import time as _time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Mapping, Sequence

import h5py
import meshio
import numpy as np

from . import __version__
from .errors import CortexwarpError, WriteError
from .mesh import FRAMES_COMMITTED, frames_readable

_LOCK = ".lock"
"""The file a run holds locked in its folder while it writes there (removed when it ends)."""


def _lock_folder(out: Path):
    """Lock ``out`` for this run (an advisory lock the system drops if the process dies), or raise
    CortexwarpError if another run is writing there. Where the platform has no ``fcntl``, no lock."""
    try:
        import fcntl
    except ImportError:
        return None
    handle = open(out / _LOCK, "a")  # "a": a refused run must not even touch it
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.close()
        raise CortexwarpError(f"{out}: another run is writing to this folder; choose another run folder (--out)") from None
    return handle

__all__ = ["RunWriter", "Run", "open_run", "Trajectory", "FramePositions", "load_run", "run_status", "check_run_folder", "PER_VERTEX_MEASURES"]

#: Per-vertex entries of a frame's measures; every other entry is a scalar measure.
PER_VERTEX_MEASURES = ("gaussian_curvature", "mean_curvature")

_SNAPSHOT_FORMATS = ("vtu", "ply", "gifti", "freesurfer")
_RUN_SUBFOLDERS = {
    "vtu": re.compile(r"frame_\d+\.vtu"),
    "ply": re.compile(r"frame_\d+\.ply"),
    "checkpoints": re.compile(r"frame_\d+\.npz"),
    "gifti": re.compile(r"(frame_\d+\.surf|series\..+\.func)\.gii"),
    "freesurfer": re.compile(r"final(\..+)?"),
}
"""The run's files in its subfolders: snapshots, checkpoints, the field formats' files."""
_RUN_FILES = re.compile(
    r"frames\.h5|measures\.csv|run\.json|run\.log|final\.ply|series\.pvd|measures\.png|final\.surf\.gii|final\..+\.shape\.gii"
)
"""The files a run writes at the top of its folder; with those of its subfolders these make up a run."""
_LIVE_READ_ATTEMPTS, _LIVE_READ_PAUSE = 5, 0.05
"""Reads of a running run's ``frames.h5`` before a reader gives up, and the seconds between them."""
_STAGING = ".partial-"
"""Prefix of the hidden folder inside the run folder where a run that replaces another one writes."""
_RESERVE = ".reserve"
_RESERVE_BYTES = 1 << 20
"""Disk space a run holds in reserve (a file it deletes on a write error), so that it can
still mark ``run.json`` and close ``frames.h5`` cleanly on a full disk."""


def _run_files(folder: Path) -> list[Path]:
    """The files of a run in ``folder`` (paths relative to it): those a run writes, nothing else."""
    found = [Path(p.name) for p in sorted(folder.iterdir()) if _RUN_FILES.fullmatch(p.name) and p.is_file()]
    for sub, pattern in _RUN_SUBFOLDERS.items():
        if (folder / sub).is_dir():
            found += [Path(sub) / p.name for p in sorted((folder / sub).iterdir()) if pattern.fullmatch(p.name)]
    return found


def _process_gone(folder: Path, info: Mapping[str, Any]) -> bool:
    """Whether the process that wrote ``info`` (a run.json saying "running") has ended:
    its pid is gone on this host, or nobody holds the folder's lock."""
    pid, host = info.get("pid"), info.get("host")
    if isinstance(pid, int) and host == socket.gethostname():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        except OSError:
            pass
    lock = folder / _LOCK
    if not lock.is_file():
        return True
    try:
        import fcntl
    except ImportError:
        return False
    with open(lock, "r") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return False  # held: the run is alive
        fcntl.flock(handle, fcntl.LOCK_UN)
    return True


def check_run_folder(folder: str | os.PathLike, *, overwrite: bool = False) -> None:
    """Raise CortexwarpError where ``folder`` holds an earlier run and ``overwrite`` is off: the
    check :class:`RunWriter` makes, to make before the slow part of a run."""
    folder = Path(folder)
    earlier = _run_files(folder) if folder.is_dir() else []
    if earlier and not overwrite:
        status = run_status(folder)
        what = f"an earlier run ({status})" if status != "unknown" else f"files of an earlier run ({earlier[0]})"
        raise CortexwarpError(
            f"{folder}: holds {what}; pass --overwrite to replace it (overwrite=True in cw.run), "
            "or choose another folder with --out"
        )


def run_status(folder: str | os.PathLike, info: Mapping[str, Any] | None = None) -> str:
    """The status of the run in ``folder``: ``run.json``'s, except that a run saying
    ``"running"`` whose process has ended (killed, or its machine lost) is ``"killed"``.

    ``"completed"``, ``"running"``, ``"interrupted"``, ``"failed: <message>"``, ``"killed"``, or ``"unknown"`` without a readable ``run.json``.
    ``info``: run.json's content where the caller has read it already.
    """
    folder = Path(folder)
    if info is None:
        try:
            info = json.loads((folder / "run.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return "unknown"
    status = str(info.get("status", "unknown"))
    if status == "running" and _process_gone(folder, info):
        return "killed"
    return status


def _version(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def _jsonable(value: Any) -> Any:
    """``value`` as strict JSON data: paths and other objects as strings, arrays as
    lists, non-finite floats as the strings ``"inf"``, ``"-inf"`` and ``"nan"``."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else repr(value)
    return str(value)


def _replace(path: Path, write, *, sync: bool = False) -> None:
    """Write ``path`` whole or not at all: ``write(tmp)`` fills a temporary file beside it, which
    is renamed over ``path`` (``sync``: forced to the disk first). A failure, a kill included,
    leaves ``path`` as it was and removes the temporary file where it can."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        if sync:
            with open(tmp, "r+b") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _write_whole(path: Path, mesh, **options) -> None:
    """``meshio.write`` through :func:`_replace`, so that a run killed while it writes a snapshot
    leaves no cut-off file under a snapshot's name."""
    _replace(path, lambda tmp: meshio.write(tmp, mesh, **options))


def _replace_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through :func:`_replace`, flushed to the disk, so that ``path`` is always whole."""
    _replace(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), sync=True)


def _commit(h5: h5py.File, frames: int) -> None:
    """Commit the first ``frames`` frames of ``frames.h5``: flush their datasets and force them
    to the disk (fsync), then set the marker :data:`~cortexwarp.mesh.FRAMES_COMMITTED` and force
    it in turn. Readers count only committed frames, so none sees a frame that is not whole on
    the disk, after a ``kill -9`` or a power cut alike."""
    h5.flush()
    os.fsync(h5.id.get_vfd_handle())
    h5.attrs.modify(FRAMES_COMMITTED, np.int64(frames))  # in place: the same type and shape
    h5.flush()
    os.fsync(h5.id.get_vfd_handle())


def _reserve(folder: Path) -> Path | None:
    """Hold :data:`_RESERVE_BYTES` of disk in ``folder``; None where there is not even that."""
    path = folder / _RESERVE
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            try:
                os.posix_fallocate(fd, 0, _RESERVE_BYTES)
            except (AttributeError, OSError):
                os.write(fd, bytes(_RESERVE_BYTES))
        finally:
            os.close(fd)
    except OSError:
        path.unlink(missing_ok=True)
        return None
    return path


class RunWriter:
    """Writes a run folder frame by frame (layout in ``docs/outputs.md``).

    Creating the writer creates the folder, ``frames.h5`` with the faces and the
    scene, ``measures.csv``, ``run.log`` and ``run.json`` with status ``"running"``.
    Then call :meth:`write_frame` once per frame, frame 0 (the initial mesh) first,
    :meth:`log` for each warning or note, and :meth:`close` once at the end. Used as a
    context manager, an exception leaving the block closes the writer with status
    ``"interrupted"`` (KeyboardInterrupt) or ``"failed: <message>"``.

    Nothing of an earlier run is lost by this one. A folder that holds an earlier run
    is refused unless ``overwrite``; with it, this run writes into a hidden folder
    inside (``.partial-<pid>``) and its files replace the earlier run's only when it
    closes with at least one frame written and no write error; otherwise the earlier
    run stays as it was. Files in the folder that are not a run's are never touched.

    Args:
        out: the run folder (created with its parents).
        faces: (T, 3) triangle vertex indices.
        scene_toml: the resolved scene as TOML text (root attribute ``scene``).
        scene: the resolved scene as a dict (``run.json``).
        frames: the last frame index the run will reach (frames after frame 0);
            that frame always gets a mesh snapshot.
        mesh_every: frames between mesh snapshots (≥ 1).
        formats: snapshot formats, any of ``"vtu"``, ``"ply"``, ``"gifti"`` and ``"freesurfer"``
            (the last two: :class:`cortexwarp.surfaces.FieldFiles`).
        device: the Warp device alias of the run, e.g. ``"cpu"`` or ``"cuda:0"``.
        device_name: the device's human-readable name.
        triangle_fields: per-triangle parameters in use, name -> (T,) values, written
            to ``/mesh/<name>``; ``growth_rate`` and ``carrying_capacity`` as the run gives them.
        initial_repair: what ``[self_intersection] initial = "repair"`` did to the initial mesh
            (``run.json``'s ``initial_repair``), or None.
        coordinate_scale: the scene's ``mesh.scale``, undone in the GIfTI and FreeSurfer files.
        structure: the GIfTI surfaces' ``AnatomicalStructurePrimary`` (``CortexLeft``, ...), or None.
        source: where a run restarted from another run's frame comes from (``run.json``'s
            ``source``), or None.
        resume_frame: continue the run already in ``out`` after this frame (``--resume``):
            every file is cut back to frames 0 to ``resume_frame`` and the next
            :meth:`write_frame` writes frame ``resume_frame + 1``; ``run.json`` keeps its
            ``started`` and ``source`` and gains an entry in ``resumed``. The one case where
            a run writes into an earlier run's files, in place.
        initial_positions: with ``resume_frame``, (V, 3) frame 0's positions as the run computed
            them (float64; frames.h5 holds them as float32), from which the snapshots'
            ``displacement`` is measured.
        overwrite: replace an earlier run in ``out`` (see above).

    Raises:
        CortexwarpError: ``out`` holds an earlier run (without ``overwrite``) or another
            run is writing there (exit status 2).
        WriteError: the folder or a file in it cannot be written (exit status 1).
    """

    def __init__(
        self,
        out: str | os.PathLike,
        *,
        faces: np.ndarray,
        scene_toml: str,
        scene: Mapping[str, Any],
        frames: int,
        mesh_every: int,
        formats: Sequence[str],
        device: str,
        device_name: str,
        triangle_fields: Mapping[str, np.ndarray] | None = None,
        initial_repair: Mapping[str, Any] | None = None,
        coordinate_scale: float = 1.0,
        structure: str | None = None,
        source: Mapping[str, Any] | None = None,
        resume_frame: int | None = None,
        initial_positions: np.ndarray | None = None,
        overwrite: bool = False,
    ):
        unknown = [f for f in formats if f not in _SNAPSHOT_FORMATS]
        if unknown:
            raise ValueError(f"unknown snapshot formats {unknown}; valid: {list(_SNAPSHOT_FORMATS)}")
        if mesh_every < 1:
            raise ValueError(f"mesh_every must be at least 1, got {mesh_every}")
        self.target = Path(out)
        """The run folder."""
        self.out = self.target
        """Where the files are being written: the run folder, or its ``.partial-<pid>`` while
        this run is to replace an earlier one. Other files of the run (checkpoints) go here too."""
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must have shape (T, 3), got {self.faces.shape}")
        self.frames = int(frames)
        self.mesh_every = int(mesh_every)
        self.formats = tuple(formats)
        self.frames_written = 0
        self.status = "running"
        self._measure_names: tuple[str, ...] | None = None
        self._snapshots: list[tuple[float, str]] = []
        self._last: tuple[np.ndarray, dict[str, np.ndarray]] | None = None
        self._field_names: tuple[str, ...] = ()
        self._closed = False
        self._h5 = None
        self._csv_file = None
        self._log_file = None
        self._lock = None
        self._reserve = None
        self._write_error: WriteError | None = None
        self._committer: ThreadPoolExecutor | None = None
        """The writer's one commit thread (made at the first commit, kept for the run: starting a
        thread a frame would cost the run's thread a wait each frame)."""
        self._committing: Future | None = None
        """The commit of the last frame written (:meth:`wait_committed`), or None."""
        self._commit_error: BaseException | None = None
        self._before_commit: tuple | None = None
        """What :meth:`write_frame` changed for the frame being committed, restored if its commit fails."""
        self._info: dict[str, Any] = {
            "status": self.status,
            "started": _time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "finished": None,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "device": {"alias": device, "name": device_name},
            "versions": {
                "cortexwarp": __version__,
                "warp": _version("warp-lang"),
                "numpy": np.__version__,
                "h5py": h5py.__version__,
                "meshio": _version("meshio"),
                "python": platform.python_version(),
            },
            "compile_time": None,
            "run_time": None,
            "wall_time": None,
            "steps": 0,
            "frames_written": 0,
            "final_measures": None,
            "initial_repair": _jsonable(initial_repair),
            "source": _jsonable(source),
            "resumed": [],
            "signal": None,
            "warnings": [],
            "notes": [],
            "scene": _jsonable(scene),
        }
        try:
            self.target.mkdir(parents=True, exist_ok=True)
            self._lock = _lock_folder(self.target)
        except OSError as e:
            raise WriteError(f"{self.target}: cannot write the run folder: {e.strerror or e}") from None
        try:
            if resume_frame is None:
                check_run_folder(self.target, overwrite=overwrite)
                earlier = _run_files(self.target)
                for leftover in self.target.glob(f"{_STAGING}*"):  # of runs killed while replacing (we hold the lock)
                    shutil.rmtree(leftover, ignore_errors=True)
                (self.target / _RESERVE).unlink(missing_ok=True)  # of a run killed outright
                if earlier:
                    self.out = self.target / f"{_STAGING}{os.getpid()}"
            self.out.mkdir(exist_ok=True)
            from .surfaces import FieldFiles

            self._field_files = FieldFiles(
                self.out, self.faces, formats=self.formats, coordinate_scale=coordinate_scale, triangle_fields=triangle_fields,
                structure=structure,
            )
            self._reserve = _reserve(self.out)
            if resume_frame is not None:
                self._log_file = open(self.out / "run.log", "a", encoding="utf-8")
                self._log_line(f"resumed after frame {int(resume_frame)} on {device} ({device_name}), pid {os.getpid()} on {socket.gethostname()}")
                self._reopen(int(resume_frame), initial_positions)
                return
            self._write_info()
            self._log_file = open(self.out / "run.log", "w", encoding="utf-8")
            self._log_line(f"started on {device} ({device_name}), pid {os.getpid()} on {socket.gethostname()}")
            self._h5 = h5py.File(self.out / "frames.h5", "w")
            self._h5.attrs["scene"] = scene_toml
            self._h5.attrs[FRAMES_COMMITTED] = np.int64(0)
            faces_ds = self._h5.create_dataset("mesh/faces", data=self.faces)
            faces_ds.attrs["description"] = "vertex indices of each triangle, (T, 3)"
            units = {"growth_rate": "m, 1/time", "carrying_capacity": "k, length^2"}
            for name, values in (triangle_fields or {}).items():
                ds = self._h5.create_dataset(f"mesh/{name}", data=np.asarray(values, dtype=np.float32))
                ds.attrs["description"] = f"per-triangle {name} in use ({units.get(name, 'model units')}), (T,)"
            self._h5.flush()
            self._csv_file = open(self.out / "measures.csv", "w", newline="", encoding="utf-8")
        except BaseException as e:
            self._release()
            if self.out != self.target:
                shutil.rmtree(self.out, ignore_errors=True)
            if isinstance(e, OSError):
                raise WriteError(f"{self.target}: cannot write the run folder: {e.strerror or e}") from None
            raise
        self._csv = csv.writer(self._csv_file)

    def _reopen(self, frame: int, initial_positions: np.ndarray | None) -> None:
        """Continue the run in this folder after ``frame``: cut every file back to frames 0 to
        ``frame`` (the later ones are written again), keep ``run.json``'s history."""
        try:
            earlier = json.loads((self.out / "run.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            earlier = {}
        for key in ("started", "source", "resumed", "initial_repair"):
            if earlier.get(key) is not None:
                self._info[key] = earlier[key]
        previous = run_status(self.out, earlier) if earlier else "unknown"  # "killed" where its process died
        self._info["resumed"] = [
            *self._info["resumed"], {"frame": frame, "at": _time.strftime("%Y-%m-%dT%H:%M:%S%z"), "after": previous}
        ]
        self._log_line(f"the run before was {previous}")
        keep = frame + 1
        csv_path = self.out / "measures.csv"
        lines = csv_path.read_bytes().splitlines(keepends=True)
        header = next(csv.reader([lines[0].decode("utf-8")]))
        self._measure_names = tuple(header[3:])
        self._h5 = h5py.File(self.out / "frames.h5", "a")
        h5 = self._h5
        self._field_names = tuple(k for k in h5["frames"] if k not in ("positions", "step", "time"))
        _commit(h5, keep)  # readers see the frames kept before the later ones go
        for group in ("frames", "measures"):
            for ds in h5[group].values():
                ds.resize(keep, axis=0)
        h5.flush()
        self._nv = h5["frames/positions"].shape[1]
        self._last = (
            np.array(h5["frames/positions"][frame], dtype=np.float64),
            {k: h5[f"frames/{k}"][frame] for k in self._field_names},
        )
        self._info["steps"] = int(h5["frames/step"][frame])
        self._info["final_measures"] = {k: float(h5[f"measures/{k}"][frame]) for k in self._measure_names}
        self._csv_end = sum(len(line) for line in lines[: 1 + keep])
        os.truncate(csv_path, self._csv_end)
        self._csv_file = open(csv_path, "a", newline="", encoding="utf-8")
        self._csv = csv.writer(self._csv_file)
        self.frames_written = self._info["frames_written"] = keep
        # Snapshots of later frames go, and that of an earlier end that is now midway and off
        # the mesh_every schedule; the series lists the ones kept.
        (self.out / "final.ply").unlink(missing_ok=True)
        ended = frame % self.mesh_every != 0 and frame != self.frames
        for sub in ("vtu", "ply"):
            pattern = _RUN_SUBFOLDERS[sub]
            folder = self.out / sub
            for p in sorted(folder.iterdir()) if folder.is_dir() else ():
                n = int(p.stem.split("_")[1]) if pattern.fullmatch(p.name) else -1
                if n > frame or (n == frame and ended):
                    p.unlink()
        files = self._field_files
        files.initial = np.array(h5["frames/positions"][0] if initial_positions is None else initial_positions, dtype=np.float64)
        for p in sorted((self.out / "gifti").glob("frame_*.surf.gii")):
            n = int(p.name[len("frame_") :].split(".")[0])
            if n > frame or (n == frame and ended):
                p.unlink()
            elif files.gifti:  # the time series holds the snapshots kept, read back
                fields = {k: h5[f"frames/{k}"][n] for k in self._field_names}
                for name, values in files.vertex_fields(np.array(h5["frames/positions"][n], dtype=np.float64), fields).items():
                    files.series.setdefault(name, []).append(values)
        times = h5["frames/time"][:keep]
        kept = sorted((self.out / "vtu").glob("frame_*.vtu")) if "vtu" in self.formats else []
        self._snapshots = [(float(times[int(p.stem.split("_")[1])]), f"vtu/{p.name}") for p in kept]
        if "vtu" in self.formats:
            self._write_pvd()
        self._write_info()

    # ------------------------------------------------------------------ frames

    def write_frame(
        self,
        *,
        step: int,
        time: float,
        positions: np.ndarray,
        measures: Mapping[str, Any],
    ) -> None:
        """Append the next frame and commit it: its rows are written and flushed here, then a
        thread forces them to the disk and raises ``frames_committed`` (``docs/outputs.md``),
        while the caller goes on (the next frame's steps); readers see the frame only then.
        The next call, :meth:`wait_committed` and :meth:`close` wait for that commit.

        Args:
            step: steps done at this frame.
            time: simulated time at this frame.
            positions: (V, 3) vertex positions.
            measures: the frame's measures, as ``Simulation.measures(per_vertex=True)``
                gives them: scalars (to ``/measures/<name>`` and ``measures.csv``) and
                (V,) per-vertex arrays (to ``/frames/<name>`` and the snapshots' point
                data), ``gaussian_curvature`` and ``mean_curvature`` among them. The first
                frame fixes the names; later frames must report the same ones.

        Raises:
            WriteError: a file could not be written (the message names it); the frame is
                dropped and every earlier one stays readable once the writer is closed.
        """
        if self._closed:
            raise RuntimeError("write_frame on a closed RunWriter")
        self.wait_committed()
        if self._write_error is not None:
            raise self._write_error
        positions = np.asarray(positions)
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise ValueError(f"positions must have shape (V, 3), got {positions.shape}")
        nv = positions.shape[0]
        missing = [name for name in PER_VERTEX_MEASURES if name not in measures]
        if missing:
            raise ValueError(f"measures lack the per-vertex entries {missing}")
        fields = {k: np.asarray(v, dtype=np.float32) for k, v in measures.items() if np.ndim(v) > 0}
        scalars = {k: float(v) for k, v in measures.items() if np.ndim(v) == 0}
        for name, value in fields.items():
            if value.shape != (nv,):
                raise ValueError(f"per-vertex measure {name} must have shape ({nv},), got {value.shape}")
        if self._measure_names is not None and (
            set(scalars) != set(self._measure_names) or set(fields) != set(self._field_names) or nv != self._nv
        ):
            raise ValueError(
                f"frame {self.frames_written} has measures {sorted(measures)} on {nv} vertices, "
                f"frame 0 had {sorted(self._measure_names + self._field_names)} on {self._nv} vertices"
            )
        frame = self.frames_written
        self._check_space(positions.shape[0] * (12 + 4 * len(fields)) + 8 * (len(scalars) + 2))
        with self._writing("frames.h5"):
            if self._measure_names is None:
                self._start_datasets(nv, tuple(scalars), tuple(fields))
            h5 = self._h5
            values = {
                "frames/positions": positions.astype(np.float32),
                "frames/step": int(step),
                "frames/time": float(time),
            }
            values.update({f"frames/{k}": fields[k] for k in self._field_names})
            values.update({f"measures/{k}": scalars[k] for k in self._measure_names})
            for name, value in values.items():
                ds = h5[name]
                ds.resize(frame + 1, axis=0)
                ds[frame] = value
            h5.flush()
        with self._writing("measures.csv"):
            self._csv.writerow([frame, int(step), repr(float(time))] + [repr(scalars[k]) for k in self._measure_names])
            self._csv_file.flush()

        info = {k: self._info[k] for k in ("steps", "frames_written", "final_measures")}
        self._before_commit = (self.frames_written, self._csv_end, info, self._last)
        self._start_commit(frame + 1)
        self.frames_written = frame + 1
        self._csv_end = self._csv_file.tell()
        self._info["steps"] = int(step)
        self._info["frames_written"] = self.frames_written
        self._info["final_measures"] = {k: scalars[k] for k in self._measure_names}
        self._last = (np.array(positions, dtype=np.float64), fields)

        if frame % self.mesh_every == 0 or frame == self.frames:
            self._snapshot(frame, float(time))

    def _start_commit(self, frames: int) -> None:
        """Commit the first ``frames`` frames of ``frames.h5`` on a thread of its own (the disk's
        wait overlaps the next frame's steps)."""

        def commit() -> None:
            try:
                with self._writing("frames.h5"):
                    _commit(self._h5, frames)
            except BaseException as e:  # raised again in the caller's thread by wait_committed
                self._commit_error = e

        if self._committer is None:
            self._committer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cortexwarp-commit")
        self._committing = self._committer.submit(commit)

    def wait_committed(self) -> None:
        """Wait until the last frame written is committed: forced to the disk, and counted by
        readers. A checkpoint of a frame is written only after this, so that it never runs ahead
        of ``frames.h5``.

        Raises:
            WriteError: the commit failed; that frame is dropped (every earlier one stays).
        """
        if self._committing is None:
            return
        self._committing.result()
        self._committing = None
        if self._commit_error is not None:
            frames, self._csv_end, info, self._last = self._before_commit
            self.frames_written = frames
            self._info.update(info)
            raise self._commit_error

    def log(self, kind: str, message: str) -> None:
        """Record a warning or note of the run: a line in ``run.log`` at once, and an entry of
        ``run.json``'s ``"warnings"`` or ``"notes"`` list when the run ends.

        Args:
            kind: ``"warning"`` or ``"note"``.
            message: one line.
        """
        if kind not in ("warning", "note"):
            raise ValueError(f"kind must be 'warning' or 'note', got {kind!r}")
        self._info[f"{kind}s"].append(message)
        self._log_line(f"{kind}: {message}")

    def _log_line(self, text: str) -> None:
        if self._log_file is None:
            return
        try:
            with self._writing("run.log"):
                self._log_file.write(f"{_time.strftime('%Y-%m-%dT%H:%M:%S%z')} {text}\n")
                self._log_file.flush()
        except WriteError:
            if self._write_error is None or "run.log" in str(self._write_error):
                raise

    @contextlib.contextmanager
    def _writing(self, name: str):
        """Turn an OSError of writing the file ``name`` into a :class:`WriteError` naming its path;
        free the disk reserve, so that the run can still be closed cleanly on a full disk."""
        try:
            yield
        except OSError as e:
            self._free_reserve()
            reason = e.strerror or str(e)
            if isinstance(e.errno, int) and e.errno == errno.ENOSPC or "No space left" in str(e):
                reason = "no space left on the device"
            self._write_error = WriteError(f"{self.target / name}: cannot write: {reason}")
            raise self._write_error from None

    def _check_space(self, frame_bytes: int) -> None:
        """Raise WriteError before writing a frame of ``frame_bytes`` (in ``frames.h5``) where the
        disk has not room for it, its snapshots and a margin: HDF5 does not survive a write that
        fails for space (it reports the failure late and can crash when the file is closed)."""
        snapshot = 3 * frame_bytes * len(self.formats)
        need = 2 * frame_bytes + snapshot + (256 << 10)
        try:
            free = shutil.disk_usage(self.out).free
        except OSError:
            return
        if free < need:
            self._free_reserve()
            self._write_error = WriteError(
                f"{self.target / 'frames.h5'}: cannot write frame {self.frames_written}: no space left on the device "
                f"({free / 2**20:.2f} MiB free, a frame needs about {need / 2**20:.2f} MiB)"
            )
            raise self._write_error

    def _free_reserve(self) -> None:
        if self._reserve is not None:
            self._reserve.unlink(missing_ok=True)
            self._reserve = None

    def _start_datasets(self, nv: int, names: tuple[str, ...], fields: tuple[str, ...]) -> None:
        self._nv = nv
        self._measure_names = names
        self._field_names = fields
        h5 = self._h5
        described = [
            ("frames/positions", (nv, 3), np.float32, "vertex positions in mesh units, (F, V, 3); frame 0 is the initial mesh"),
            ("frames/step", (), np.int64, "steps done at each frame, (F,)"),
            ("frames/time", (), np.float64, "simulated time at each frame, (F,)"),
        ]
        texts = {
            "gaussian_curvature": "per-vertex Gaussian curvature K, 1/length^2, (F, V); NaN on boundary vertices",
            "mean_curvature": "per-vertex mean curvature H, 1/length, (F, V); NaN on boundary vertices",
            "vertex_area": "per-vertex area, a third of the areas of its triangles, length^2, (F, V)",
            "constrained": "1 where a constraint moved or held the vertex during the frame's steps, else 0, (F, V)",
        }
        described += [(f"frames/{k}", (nv,), np.float32, texts.get(k, f"per-vertex {k}, (F, V)")) for k in fields]
        described += [(f"measures/{k}", (), np.float64, f"{k} at each frame, (F,)") for k in names]
        for name, shape, dtype, text in described:
            ds = h5.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), chunks=(1, *shape) if shape else (1024,), dtype=dtype)
            ds.attrs["description"] = text
        self._csv.writerow(["frame", "step", "time", *names])
        self._csv_end = self._csv_file.tell()

    # --------------------------------------------------------------- snapshots

    def _snapshot(self, frame: int, time: float) -> None:
        positions, fields = self._last
        mesh = meshio.Mesh(positions.astype(np.float32), [("triangle", self.faces)], point_data=fields)
        with self._writing(f"gifti/frame_{frame:05d}.surf.gii"):
            self._field_files.snapshot(frame, positions, fields)
        for fmt in ("vtu", "ply"):
            if fmt not in self.formats:
                continue
            rel = f"{fmt}/frame_{frame:05d}.{fmt}"
            with self._writing(rel):
                (self.out / fmt).mkdir(exist_ok=True)
                if fmt == "vtu":
                    point_data = {**fields, **self._field_files.point_data(positions)}
                    _write_whole(self.out / rel, meshio.Mesh(mesh.points, mesh.cells, point_data=point_data), file_format="vtu")
                else:
                    _write_whole(self.out / rel, mesh, file_format="ply", binary=True)
            if fmt == "vtu":
                self._snapshots.append((time, rel))
                with self._writing("series.pvd"):
                    self._write_pvd()

    def _write_pvd(self) -> None:
        lines = [
            '<?xml version="1.0"?>',
            '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
            "  <Collection>",
        ]
        lines += [f'    <DataSet timestep="{t!r}" group="" part="0" file="{rel}"/>' for t, rel in self._snapshots]
        lines += ["  </Collection>", "</VTKFile>", ""]
        _replace_text(self.out / "series.pvd", "\n".join(lines))

    # ------------------------------------------------------------------- close

    def close(
        self,
        status: str,
        *,
        compile_time: float | None = None,
        run_time: float | None = None,
        wall_time: float | None = None,
        signal: str | None = None,
    ) -> None:
        """Finish the run folder: close every file and rewrite ``run.json``.

        A ``"completed"`` run also gets ``final.ply`` (its last frame). Frames cut off
        midway (an interrupt while a frame was being written) are dropped, so every
        dataset and ``measures.csv`` hold the same finished frames. A run that replaces an
        earlier one moves its files into the run folder now (see the class). Closing twice
        does nothing.

        Args:
            status: ``"completed"``, ``"interrupted"`` or ``"failed: <message>"``.
            compile_time: seconds spent loading and compiling kernels and capturing graphs.
            run_time: the remaining seconds of the run.
            wall_time: total seconds of the run.
            signal: with ``"interrupted"``, the signal's name (``"SIGINT"``, ``"SIGTERM"``,
                ``"SIGHUP"``), ``run.json``'s ``signal``.

        Raises:
            WriteError: a file could not be written while closing (and none had failed
                before); the earlier frames are kept.
        """
        if self._closed:
            return
        self._closed = True
        pending = self._committing
        if pending is not None:
            pending.result()
        # A commit that failed unseen (no write after it) is this call's failure to report.
        failed_before = self._write_error is not None and not (pending is not None and self._commit_error is not None)
        try:
            with contextlib.suppress(WriteError):  # recorded in _write_error; the counts are the committed frames'
                self.wait_committed()
            with self._writing("frames.h5"):
                if self._h5 is not None and self._measure_names is not None:
                    for group in ("frames", "measures"):
                        for ds in self._h5[group].values():
                            if ds.shape[0] != self.frames_written:
                                ds.resize(self.frames_written, axis=0)
            if self._csv_file is not None and self._measure_names is not None:
                with self._writing("measures.csv"):
                    self._csv_file.truncate(self._csv_end)
            if status == "completed" and self._last is not None and self._write_error is None:
                positions, fields = self._last
                with self._writing("final.ply"):
                    _write_whole(
                        self.out / "final.ply",
                        meshio.Mesh(positions, [("triangle", self.faces)], point_data=fields),
                        file_format="ply",
                        binary=True,
                    )
                with self._writing("final.surf.gii"):
                    self._field_files.final(positions, fields)
        except WriteError:
            pass  # recorded in _write_error; the files are still closed and run.json marked
        finally:
            if self._write_error is not None and not failed_before and not status.startswith("failed"):
                status = f"failed: {self._write_error}"
            self.status = status
            self._log_line(f"ended: {status}" + (f" by {signal}" if signal else ""))
            self._close_files()
            self._info.update(
                status=status,
                finished=_time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                compile_time=compile_time,
                run_time=run_time,
                wall_time=wall_time,
                signal=signal,
            )
            try:
                with self._writing("run.json"):
                    self._write_info()
            except WriteError:
                pass
            if self.out != self.target:
                if self.frames_written and self._write_error is None:
                    self._replace_earlier_run()
                else:
                    shutil.rmtree(self.out, ignore_errors=True)
            self._release()
        if self._write_error is not None and not failed_before:
            raise self._write_error

    def _replace_earlier_run(self) -> None:
        """Move this run's files from its staging folder into the run folder, in place of the
        earlier run's (which are deleted; a reader holding one open keeps reading it)."""
        old = self.target / f".old-{os.getpid()}"
        old.mkdir(exist_ok=True)
        for rel in _run_files(self.target):
            (old / rel.parent).mkdir(exist_ok=True)
            os.replace(self.target / rel, old / rel)
        for rel in _run_files(self.out):
            (self.target / rel.parent).mkdir(exist_ok=True)
            os.replace(self.out / rel, self.target / rel)
        shutil.rmtree(old, ignore_errors=True)
        shutil.rmtree(self.out, ignore_errors=True)
        self.out = self.target

    def _close_files(self) -> None:
        if self._committer is not None:
            self._committer.shutdown(wait=True)
            self._committer = None
        for name in ("_h5", "_csv_file", "_log_file"):
            handle = getattr(self, name)
            if handle is not None:
                try:
                    handle.close()
                except OSError:
                    pass
                setattr(self, name, None)

    def _release(self) -> None:
        self._close_files()
        self._free_reserve()
        if self._lock is not None:
            (self.target / _LOCK).unlink(missing_ok=True)
            self._lock.close()
            self._lock = None

    def _write_info(self) -> None:
        _replace_text(self.out / "run.json", json.dumps(_jsonable(self._info), indent=2) + "\n")

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close("completed")
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close("interrupted")
        else:
            self.close(f"failed: {exc}")


# ---------------------------------------------------------------------------
# The reader: a run folder back in Python.


class FrameArray:
    """One per-frame dataset of ``frames.h5``, read from disk only where indexed.

    ``a[i]`` is frame ``i`` (negative counts from the last), ``a[i:j]`` a stack of frames,
    ``len(a)`` the frames readable; ``np.asarray(a)`` reads every frame. Shape (F, V, 3)
    for positions and (F, V) for per-vertex measures, float32 as stored.
    """

    def __init__(self, dataset: h5py.Dataset, frames: int):
        self._ds = dataset
        self._n = int(frames)

    def __len__(self) -> int:
        return self._n

    @property
    def shape(self) -> tuple[int, ...]:
        return (self._n, *self._ds.shape[1:])

    @property
    def dtype(self) -> np.dtype:
        return self._ds.dtype

    def __getitem__(self, key):
        if isinstance(key, (int, np.integer)):
            i = int(key) + self._n if key < 0 else int(key)
            if not 0 <= i < self._n:
                raise IndexError(f"frame {key} out of range: the run has {self._n} frames")
            return self._ds[i]
        if isinstance(key, slice):
            indices = range(*key.indices(self._n))
            if not indices:
                return np.empty((0, *self._ds.shape[1:]), dtype=self._ds.dtype)
            if indices.step == 1:
                return self._ds[indices.start : indices.stop]
            return np.stack([self._ds[i] for i in indices])
        return np.stack([self[int(i)] for i in np.asarray(key).reshape(-1)])

    def __iter__(self):
        for i in range(self._n):
            yield self._ds[i]

    def __array__(self, dtype=None, copy=None):
        data = self._ds[: self._n]
        return data if dtype is None else data.astype(dtype)


class Run:
    """A run folder read back: open with :func:`open_run` (layout in ``docs/outputs.md``).

    Every frame ``frames.h5`` has committed is read: where a run was stopped while it wrote a
    frame, that frame is left out. Scalars are read at once; positions and per-vertex
    measures are read frame by frame where indexed. A run still being written is read as it
    stood when opened. Close it (or use it in a ``with`` block) to release ``frames.h5``.

    Attributes:
        path: the run folder.
        info: ``run.json`` as a dict (empty where it is missing).
        scene_toml: the resolved scene as TOML text.
        faces: (T, 3) int32 triangle vertex indices.
        steps: (F,) int64 steps done at each frame.
        times: (F,) float64 model time of each frame.
        measures: {name: (F,) float64} every scalar measure of each frame.
        positions: (F, V, 3) float32 :class:`FrameArray`, vertex positions [mm].
        fields: {name: (F, V) float32 :class:`FrameArray`} every per-vertex measure.
        triangle_fields: {name: (T,) float32} the per-triangle parameters the run used
            (``growth_rate``, ``carrying_capacity``; empty for a run written without them).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_dir():
            raise CortexwarpError(f"{self.path}: no such run folder")
        info_path = self.path / "run.json"
        try:
            self.info: dict[str, Any] = json.loads(info_path.read_text(encoding="utf-8")) if info_path.is_file() else {}
        except (OSError, ValueError) as e:
            raise CortexwarpError(f"{info_path}: unreadable run.json ({e}); it is JSON written by cortexwarp") from None
        h5_path = self.path / "frames.h5"
        if not h5_path.is_file():
            raise CortexwarpError(f"{h5_path}: missing; a run folder holds frames.h5 from its first frame")
        # A run writing the file may be caught in the middle of a flush (HDF5 has no
        # single-writer-many-readers mode here): the metadata then read does not hang
        # together, and a moment later it does.
        for attempt in range(_LIVE_READ_ATTEMPTS):
            try:
                self._read_frames(h5_path)
                break
            except CortexwarpError:
                if attempt + 1 == _LIVE_READ_ATTEMPTS or self.info.get("status") != "running":
                    raise
                _time.sleep(_LIVE_READ_PAUSE)
        self._scene = None

    def _read_frames(self, h5_path: Path) -> None:
        """Open ``frames.h5`` and read its scalars and committed frame count."""
        try:
            self._h5 = h5py.File(h5_path, "r", locking=False)
        except OSError as e:
            raise CortexwarpError(f"{h5_path}: not a readable HDF5 file ({e})") from None
        try:
            h5 = self._h5
            self.scene_toml = str(h5.attrs.get("scene", ""))
            self.faces = np.asarray(h5["mesh/faces"][()], dtype=np.int32)
            self.triangle_fields = {name: ds[()] for name, ds in h5["mesh"].items() if name != "faces"}
            frames = h5.get("frames", {})
            scalars = h5.get("measures", {})
            n = frames_readable(h5)
            self.steps = np.asarray(frames["step"][:n], dtype=np.int64) if "step" in frames else np.zeros(0, np.int64)
            self.times = np.asarray(frames["time"][:n], dtype=np.float64) if "time" in frames else np.zeros(0)
            self.measures = {name: np.asarray(ds[:n], dtype=np.float64) for name, ds in scalars.items()}
            self.positions = FrameArray(frames["positions"], n) if "positions" in frames else None
            self.fields = {
                name: FrameArray(ds, n) for name, ds in frames.items() if name not in ("positions", "step", "time")
            }
        except (KeyError, OSError, RuntimeError) as e:  # h5py: RuntimeError for metadata that does not hang together
            self._h5.close()
            raise CortexwarpError(f"{h5_path}: not a cortexwarp frames file ({e})") from None

    def __len__(self) -> int:
        """Frames readable, frame 0 (the initial mesh) included."""
        return len(self.steps)

    @property
    def status(self) -> str:
        """``run.json``'s status: ``"completed"``, ``"running"``, ``"interrupted"``, ``"failed: ..."``,
        ``"killed"`` for a run that says ``"running"`` whose process is gone (:func:`run_status`),
        ``"unknown"`` without ``run.json``."""
        return run_status(self.path, self.info) if self.info else "unknown"

    @property
    def scene(self):
        """The resolved scene the run used, as a :class:`~cortexwarp.Scene` (SceneError where
        it no longer resolves, e.g. its mesh file is gone; :attr:`scene_toml` is the text)."""
        if self._scene is None:
            import tomllib

            from .scene import Scene

            self._scene = Scene(**tomllib.loads(self.scene_toml))
        return self._scene

    @property
    def mean_curvature(self) -> FrameArray:
        """(F, V) float32 per-vertex mean curvature H [1/mm], NaN on boundary vertices."""
        return self.fields["mean_curvature"]

    @property
    def gaussian_curvature(self) -> FrameArray:
        """(F, V) float32 per-vertex Gaussian curvature K [1/mm^2], NaN on boundary vertices."""
        return self.fields["gaussian_curvature"]

    def to_pandas(self):
        """The scalar measures as a pandas DataFrame, one row per frame, columns ``frame``,
        ``step``, ``time`` and every measure (needs pandas)."""
        from .optional import require

        pd = require("pandas", "Run.to_pandas")
        columns = {"frame": np.arange(len(self)), "step": self.steps, "time": self.times, **self.measures}
        return pd.DataFrame(columns)

    def close(self) -> None:
        """Release ``frames.h5`` (frame arrays cannot be read after this)."""
        self._h5.close()

    def __enter__(self) -> "Run":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Run({str(self.path)!r}, status={self.status!r}, frames={len(self)}, triangles={len(self.faces)})"


def open_run(path: str | os.PathLike) -> Run:
    """Read the run folder ``path`` back: a :class:`Run` with the scene, status, steps,
    times, measures, faces and lazily read per-frame positions and curvatures.

    >>> with cw.open_run("runs/phantom") as run:
    ...     final = run.positions[-1]          # (V, 3) float32
    ...     gi = run.measures["gyrification_index"]

    Raises:
        CortexwarpError: no such folder, or ``frames.h5``/``run.json`` missing or unreadable.
    """
    return Run(path)


# ----------------------------------------------------------------------------- a trajectory read into memory

_MEASURE_LABELS = {
    "area": ("total area", "area [mm²]"),
    "mean_abs_gaussian_curvature": ("mean |K|", "mean |K| [1/mm²]"),
    "mean_abs_mean_curvature": ("mean |H|", "mean |H| [1/mm]"),
    "gyrification_index": ("gyrification index", "area / convex-hull area"),
    "skull_violations": ("skull violations", "vertices"),
    "self_intersections": ("self-intersections", "triangle pairs"),
    "constrained_vertices": ("constrained vertices", "vertices"),
    "correction_passes": ("self-intersection correction passes", "passes per frame"),
    "fallback_steps": ("steps that fell back", "steps per frame"),
    "newton_residual": ("largest Newton residual", "relative residual"),
    "newton_failed_steps": ("Newton solves above tolerance", "steps"),
    "newton_iterations": ("most Newton iterations", "iterations per step"),
    "cg_iterations": ("CG iterations", "iterations per frame"),
    "dt": ("sub-step size", "dt [model time]"),
}
"""Each measure a run writes, name -> (panel title, axis label with unit), in the order of
:attr:`Trajectory.measures` (these first, then any other by name) and of the figures' panels."""


class FramePositions:
    """The (F, V, 3) vertex positions [mm] of a run, read from ``frames.h5`` only when indexed.

    ``positions[f]`` is frame ``f``'s (V, 3) float64 positions (negative ``f`` counts from the
    last frame); any other NumPy-style index of the first axis (a slice, a list) gives a
    float64 array of those frames.
    """

    def __init__(self, path: Path, shape: tuple[int, int, int]):
        self.path = path
        self.shape = shape

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index) -> np.ndarray:
        count = self.shape[0]
        with h5py.File(self.path, "r", locking=False) as f:
            dataset = f["frames/positions"]
            if isinstance(index, (int, np.integer)) and not isinstance(index, bool):
                if not -count <= index < count:
                    raise CortexwarpError(f"{self.path.parent}: frame {index} is not in the run; it has frames 0 to {count - 1}")
                return np.asarray(dataset[int(index) % count], dtype=np.float64)
            # h5py reads a list of rows in increasing order, each once.
            rows, order = np.unique(np.arange(count)[index], return_inverse=True)
            data = dataset[rows.tolist()] if rows.size else np.empty((0, *self.shape[1:]))
            return np.asarray(data, dtype=np.float64)[order]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One run folder's trajectory, read from its ``frames.h5`` by :func:`load_run`
    (``cortexwarp.figures.Run`` is this class).

    Attributes:
        name: the folder's name (e.g. ``"skull-m0.002"``).
        folder: the run folder.
        faces: (T, 3) int32 vertex indices of each triangle.
        frames: (F,) int64 frame numbers 0 .. F - 1; frame 0 is the initial mesh.
        steps: (F,) int64 steps done at each frame.
        positions: (F, V, 3) vertex positions [mm], a :class:`FramePositions` that reads a
            frame from the file when indexed (``run.positions[-1]``: the last frame, float64).
        mean_curvature: (F, V) float32 per-vertex mean curvature H [1/mm], NaN on boundary vertices.
        measures: scalar measure name -> (F,) float64 value at each frame (units: ``docs/outputs.md``),
            the four of :data:`cortexwarp.MEASURE_NAMES` first.
    """

    name: str
    folder: Path
    faces: np.ndarray
    frames: np.ndarray
    steps: np.ndarray
    positions: FramePositions
    mean_curvature: np.ndarray
    measures: dict[str, np.ndarray]

    @property
    def num_vertices(self) -> int:
        """V, the number of vertices."""
        return self.mean_curvature.shape[1]


def load_run(folder) -> Trajectory:
    """Read a run folder's ``frames.h5`` (every frame committed so far) into a :class:`Trajectory`.

    Unlike :func:`open_run` it holds no file open: positions are read from the file when indexed."""
    if isinstance(folder, Trajectory):
        return folder
    folder = Path(folder)
    path = folder / "frames.h5"
    if not path.is_file():
        raise CortexwarpError(f"{folder}: not a run folder: it has no frames.h5")
    try:
        with h5py.File(path, "r", locking=False) as f:
            missing = [k for k in ("mesh/faces", "frames/step", "frames/positions", "frames/mean_curvature") if k not in f]
            if missing:
                raise CortexwarpError(f"{path}: lacks the datasets {', '.join('/' + k for k in missing)}")
            count = frames_readable(f)
            steps = np.asarray(f["frames/step"][:count], dtype=np.int64)
            if count == 0:
                raise CortexwarpError(f"{path}: holds no frames yet")
            faces = np.asarray(f["mesh/faces"][()], dtype=np.int32)
            mean_curvature = np.asarray(f["frames/mean_curvature"][:count], dtype=np.float32)
            positions = FramePositions(path, (count, *f["frames/positions"].shape[1:]))
            group = f.get("measures", {})
            rank = {name: index for index, name in enumerate(_MEASURE_LABELS)}
            order = sorted(group, key=lambda name: (rank.get(name, len(rank)), name))
            measures = {name: np.asarray(group[name][:count], dtype=np.float64) for name in order}
    except OSError as error:
        raise CortexwarpError(f"{path}: cannot read the file: {error}") from None
    return Trajectory(folder.name, folder, faces, np.arange(count, dtype=np.int64), steps, positions, mean_curvature, measures)
