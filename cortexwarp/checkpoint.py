"""Checkpoints: everything a run's next frames depend on, kept in its folder, so that a run
stopped at any moment continues bit for bit (``cortexwarp SCENE --resume``).

A checkpoint is ``checkpoints/frame_NNNNN.npz`` in the run folder, taken after frame
NNNNN is on disk: every array of :class:`~cortexwarp.simulation.SimulationState` (positions,
velocities, accelerations, rest lengths, bending rest lengths, rest areas, the growth
parameters, the self-intersection pair list) as stored on the device, and a JSON member
``meta`` with the frame, step, time, the stability monitor's and adaptive stepping's state,
the device, the resolved scene and a digest of the initial mesh. Each file is written to a
temporary name, flushed to the disk and renamed over (a crash mid-write leaves the earlier
checkpoints as they were); a zip member's CRC-32 shows any later damage.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import CortexwarpError

__all__ = [
    "SimulationState",
    "Checkpoint",
    "Restart",
    "checkpoint_path",
    "latest_checkpoint",
    "read_checkpoint",
    "restart_of",
    "trajectory_differences",
    "write_checkpoint",
]

FOLDER = "checkpoints"
"""The checkpoints' folder inside a run folder."""
FORMAT = 1
"""The layout version in ``meta["format"]``."""
_NAME = re.compile(r"frame_(\d+)\.npz")
_META_KEYS = ("step", "level", "energy", "last_dt", "solver_stats")
_FREE_KEYS = ("solver.frames",)
"""Resolved-scene keys a resumed run may change: they do not change the trajectory."""
_FREE_SECTIONS = ("output.",)


@dataclass
class SimulationState:
    """A host copy of everything the next steps of a :class:`~cortexwarp.Simulation` depend on
    (``Simulation.state()``; ``Simulation.set_state()`` puts it back bit for bit). A checkpoint
    file holds one.

    The arrays are float32 as on the device; positions are relative to ``origin``.
    V vertices, E edges (as in ``mesh.topology.edges``), T triangles.
    """

    step: int
    """Steps done."""
    x: np.ndarray
    """(V, 3) float32 positions relative to ``origin`` [mm]."""
    v: np.ndarray
    """(V, 3) float32 velocities [mm / time]."""
    a: np.ndarray
    """(V, 3) float32 accelerations [mm / time^2]."""
    rest_length: np.ndarray
    """(E,) float32 elastic rest lengths [mm]."""
    bending_rest_length: np.ndarray
    """(E,) float32 bending rest lengths [mm] (0 on boundary edges)."""
    rest_area: np.ndarray
    """(T,) float32 triangle rest areas [mm^2]."""
    growth_rate: np.ndarray
    """(T,) float32 growth rate per triangle [1 / time] (it may change between frames)."""
    carrying_capacity: np.ndarray
    """(T,) float32 carrying capacity per triangle [mm^2]."""
    origin: np.ndarray
    """(3,) float64 the model's origin [mm] (the initial mesh's centroid)."""
    level: int = 0
    """Adaptive sub-stepping: the next checked call tries sub-steps of dt / 2**level."""
    energy: float = 0.0
    """Stability monitor: the kinetic energy at the last accepted check, its next reference."""
    last_dt: float | None = None
    """The sub-step size of the last checked call (the ``dt`` measure), None before one."""
    solver_stats: dict = field(default_factory=dict)
    """The solver statistics of the last checked call (measures of the implicit integrator)."""
    pair_list: dict = field(default_factory=dict)
    """With ``[self_intersection]``: the rule's pair list (arrays by attribute name), which
    steps reuse until a vertex has moved too far from where it was built."""

    @property
    def positions(self) -> np.ndarray:
        """(V, 3) float64 positions in the mesh's coordinates [mm]."""
        return self.x.astype(np.float64) + self.origin


def checkpoint_path(folder: str | os.PathLike, frame: int) -> Path:
    """The checkpoint file of ``frame`` in the run folder ``folder``."""
    return Path(folder) / FOLDER / f"frame_{int(frame):05d}.npz"


def mesh_digest(vertices: np.ndarray, faces: np.ndarray) -> str:
    """SHA-256 of a mesh's float64 vertices and int32 faces (the initial mesh a run started from)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int32).tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint read back.

    Attributes:
        path: the file.
        frame: the frame it was taken after.
        time: model time at that frame.
        state: the :class:`~cortexwarp.simulation.SimulationState` to continue from.
        device: the Warp device alias it was written on (``"cpu"``, ``"cuda:0"``).
        device_name: that device's name.
        scene: the resolved scene of the run, as ``Scene.to_dict()`` gives it (JSON types).
        mesh_sha256: :func:`mesh_digest` of the run's initial mesh.
    """

    path: Path
    frame: int
    time: float
    state: Any
    device: str
    device_name: str
    scene: dict
    mesh_sha256: str

    @property
    def device_kind(self) -> str:
        """``"cpu"`` or ``"cuda"``: bits repeat only on the kind a run started on."""
        return self.device.split(":")[0]


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # platforms without folder handles
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_checkpoint(
    folder: str | os.PathLike, sim, *, frame: int, scene_dict: Mapping[str, Any], state: SimulationState | None = None
) -> Path:
    """Write the checkpoint of ``sim`` after ``frame`` into the run folder ``folder``, atomically
    (a temporary file, flushed to the disk, renamed over the final name); return its path.

    ``scene_dict``: the run's resolved scene (``Scene.to_dict()``), kept to refuse a resume
    whose scene would change the trajectory. ``state``: the state to keep, taken with
    ``sim.state()`` at the frame (a run writes a frame after later frames' steps);
    None: ``sim``'s current state.
    """
    from .output import _jsonable, _replace

    state = sim.state() if state is None else state
    path = checkpoint_path(folder, frame)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": FORMAT,
        "frame": int(frame),
        "time": state.step * sim.dt,
        "device": sim.device,
        "device_name": sim.device_name,
        "scene": _jsonable(scene_dict),
        "mesh_sha256": mesh_digest(sim.mesh.vertices, sim.mesh.faces),
        **{key: getattr(state, key) for key in _META_KEYS},
    }
    arrays = {f.name: getattr(state, f.name) for f in dataclasses.fields(state) if isinstance(getattr(state, f.name), np.ndarray)}
    arrays.update({f"pair_list.{k}": v for k, v in state.pair_list.items()})
    arrays["meta"] = np.frombuffer(json.dumps(_jsonable(meta)).encode("utf-8"), dtype=np.uint8)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would add ".npz" to a name
            np.savez(f, **arrays)

    _replace(path, write, sync=True)
    _fsync_folder(path.parent)
    return path


def latest_checkpoint(folder: str | os.PathLike) -> Path | None:
    """The checkpoint of the highest frame in the run folder ``folder``, or None."""
    found = sorted(
        (int(m.group(1)), p) for p in (Path(folder) / FOLDER).glob("frame_*.npz") if (m := _NAME.fullmatch(p.name))
    )
    return found[-1][1] if found else None


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read and verify a checkpoint file (every member's CRC-32 is checked).

    Raises:
        CortexwarpError: one line naming the file: missing, truncated, damaged, or not a
            checkpoint of this layout.
    """
    path = Path(path)
    if not path.is_file():
        raise CortexwarpError(f"{path}: checkpoint not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {name: z[name] for name in z.files}
        meta = json.loads(bytes(data.pop("meta")).decode("utf-8"))
        if meta.get("format") != FORMAT:
            raise ValueError(f"layout {meta.get('format')!r}, this cortexwarp reads layout {FORMAT}")
        fields = {f.name for f in dataclasses.fields(SimulationState)}
        state = SimulationState(
            **{name: value for name, value in data.items() if name in fields},
            **{key: meta[key] for key in _META_KEYS},
            pair_list={name.split(".", 1)[1]: value for name, value in data.items() if name.startswith("pair_list.")},
        )
        checkpoint = Checkpoint(
            path=path,
            frame=int(meta["frame"]),
            time=float(meta["time"]),
            state=state,
            device=str(meta["device"]),
            device_name=str(meta["device_name"]),
            scene=dict(meta["scene"]),
            mesh_sha256=str(meta["mesh_sha256"]),
        )
    except (OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as e:
        reason = str(e) or type(e).__name__
        raise CortexwarpError(
            f"{path}: damaged or truncated checkpoint ({reason}); delete it to resume from the one before"
        ) from None
    return checkpoint


def _flat(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in table.items():
        if isinstance(value, Mapping):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def trajectory_differences(saved: Mapping[str, Any], scene: Mapping[str, Any]) -> list[str]:
    """The dotted keys whose values differ between two resolved scenes (``Scene.to_dict()``)
    and change the trajectory: every key but ``solver.frames`` and the ``[output]`` section."""
    from .output import _jsonable

    a, b = _flat(_jsonable(saved)), _flat(_jsonable(scene))
    keys = sorted(set(a) | set(b))
    return [k for k in keys if a.get(k) != b.get(k) and k not in _FREE_KEYS and not k.startswith(_FREE_SECTIONS)]


# ---------------------------------------------------------------------------
# Restart from a frame of another run: ``[mesh] source = "runs/a/frames.h5"``, ``frame = N``.


@dataclass(frozen=True)
class Restart:
    """Where a run whose mesh is another run's frame starts from.

    Attributes:
        run: the source run folder.
        frame: the source frame.
        step, time: the source run's step and model time at that frame.
        checkpoint: the source run's checkpoint of that frame, whose velocities,
            accelerations and rest state the new run starts from; None where there is none
            (or the mesh was scaled, or shrunk to fit a skull): the frame's surface then starts
            at rest and stress-free, its rest state measured on it.
    """

    run: Path
    frame: int
    step: int
    time: float
    checkpoint: Checkpoint | None

    def provenance(self) -> dict:
        """What ``run.json`` records under ``"source"``."""
        return {
            "run": str(self.run),
            "frame": self.frame,
            "step": self.step,
            "time": self.time,
            "rest_state": "checkpoint" if self.checkpoint is not None else "measured on the frame",
            "checkpoint": str(self.checkpoint.path) if self.checkpoint is not None else None,
        }


def restart_of(scene, mesh, *, exact: bool) -> Restart | None:
    """The :class:`Restart` of a scene whose ``mesh.source`` is a run's ``frames.h5``, else None.

    ``mesh`` is the simulation's initial mesh; ``exact``: it is the frame as stored (not scaled,
    not shrunk), so that a checkpoint of the frame may give its state.
    """
    import h5py

    from .mesh import frames_readable
    from .scene import MeshParams
    from .scene_mesh import _is_run_frames

    params = scene.mesh
    if not isinstance(params, MeshParams) or not _is_run_frames(params.source):
        return None
    folder = Path(params.source).parent
    with h5py.File(params.source, "r", locking=False) as h5:
        frame = frames_readable(h5) - 1 if params.frame is None else int(params.frame)
        step, time = int(h5["frames/step"][frame]), float(h5["frames/time"][frame])
    path = checkpoint_path(folder, frame)
    checkpoint = read_checkpoint(path) if exact and path.is_file() else None
    if checkpoint is not None and checkpoint.state.x.shape != np.shape(mesh.vertices):
        checkpoint = None
    return Restart(run=folder, frame=frame, step=step, time=time, checkpoint=checkpoint)
