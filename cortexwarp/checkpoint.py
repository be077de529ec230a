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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import CortexwarpError

__all__ = ["Checkpoint", "write_checkpoint", "read_checkpoint", "latest_checkpoint", "checkpoint_path", "trajectory_differences"]

FOLDER = "checkpoints"
"""The checkpoints' folder inside a run folder."""
FORMAT = 1
"""The layout version in ``meta["format"]``."""
_NAME = re.compile(r"frame_(\d+)\.npz")
_META_KEYS = ("step", "level", "energy", "last_dt", "solver_stats")
_FREE_KEYS = ("solver.frames",)
"""Resolved-scene keys a resumed run may change: they do not change the trajectory."""
_FREE_SECTIONS = ("output.",)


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


def write_checkpoint(folder: str | os.PathLike, sim, *, frame: int, scene_dict: Mapping[str, Any]) -> Path:
    """Write the checkpoint of ``sim`` after ``frame`` into the run folder ``folder``, atomically
    (a temporary file, flushed to the disk, renamed over the final name); return its path.

    ``scene_dict``: the run's resolved scene (``Scene.to_dict()``), kept to refuse a resume
    whose scene would change the trajectory.
    """
    from .output import _jsonable

    state = sim.state()
    path = checkpoint_path(folder, frame)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": FORMAT,
        "frame": int(frame),
        "time": sim.time,
        "device": sim.device,
        "device_name": sim.device_name,
        "scene": _jsonable(scene_dict),
        "mesh_sha256": mesh_digest(sim.mesh.vertices, sim.mesh.faces),
        **{key: getattr(state, key) for key in _META_KEYS},
    }
    arrays = {f.name: getattr(state, f.name) for f in dataclasses.fields(state) if isinstance(getattr(state, f.name), np.ndarray)}
    arrays.update({f"pair_list.{k}": v for k, v in state.pair_list.items()})
    arrays["meta"] = np.frombuffer(json.dumps(_jsonable(meta)).encode("utf-8"), dtype=np.uint8)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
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
    from .simulation import SimulationState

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
