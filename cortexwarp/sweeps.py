"""Sweeps: one base scene, lists of values for any of its keys, every member run on Dask.

    python -m cortexwarp sweep SWEEP.toml [--out DIR] [--scheduler ADDRESS] [--workers N]
        [--batch B] [--device D | --devices cuda:0,cuda:2] [--resume | --overwrite] [--quiet]

A sweep file (reference: ``docs/sweeps.md``)::

    [sweep]
    base = "scene.toml"            # the base scene, relative to this file
    mode = "grid"                  # "grid" (product of the axes), "zip", or "random"
    samples = 16                   # random mode only: members to draw
    seed = 0                       # random mode only
    [axes]                         # dotted scene keys, as with -o
    "model.growth_rate" = [0.002, 0.003, 0.004]
    "mesh.phantom.seed" = [0, 1, 2, 3]
    # random mode: "model.growth_rate" = { min = 0.001, max = 0.005 }

Each member is the base scene with one value per axis, named from those values
(``growth_rate=0.002,seed=0``), and is run into ``DIR/members/<name>/``, the same
run folder a single run writes. ``DIR/sweep.csv`` (and ``sweep.parquet`` where
pyarrow is installed) holds one row per member, ``DIR/sweep.json`` the resolved
sweep, and ``DIR/figures/`` each final measure against each numeric axis and a
contact sheet of the final surfaces.

Members run on ``dask.distributed``: an embedded ``LocalCluster`` (one worker per
CPU core; on GPUs one worker per card through dask-cuda's ``LocalCUDACluster``)
or an existing cluster (``--scheduler``). Each Dask task runs a batch of members
(:func:`_run_batch`: one :class:`~cortexwarp.Batch` of worlds where they can share
one, else one run after another). A member that fails is recorded with its message while the
others go on; a task whose worker is lost is run again by Dask on another worker.

Exit status: 0 every member done, 2 bad input (sweep file, scenes, options),
3 one or more members failed (see ``sweep.csv``), 130 interrupted.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import difflib
import itertools
import json
import math
import os
import re
import sys
import threading
import time as _time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TextIO

from .errors import CortexwarpError, SceneError, print_error

__all__ = ["Member", "Sweep", "SweepResult", "load_sweep", "main", "sweep"]

MODES = ("grid", "zip", "random")
"""``sweep.mode`` values: the product of the axes, the axes side by side, or random draws."""

DEFAULT_BATCH = {"cpu": 1, "cuda": 32}
"""Members per Dask task by device kind when ``--batch`` is not given (at most an even share
of the members per worker, so that every worker gets work)."""

EXIT_FAILED = 3
EXIT_INTERRUPTED = 130

_EVENT_TOPIC = "cortexwarp-sweep"
_DONE = "completed"
_ALLOWED_SWEEP_KEYS = ("base", "mode", "samples", "seed")


def _dask_cuda():
    """dask-cuda (one Dask worker per GPU), imported on first use."""
    from .optional import require

    return require("dask_cuda", "one Dask worker per GPU")


def _distributed():
    """dask.distributed, imported on first use."""
    from .optional import require

    return require("distributed", "cortexwarp sweep")


# ---------------------------------------------------------------------------
# The sweep file.


@dataclass(frozen=True)
class Member:
    """One scene of a sweep.

    Attributes:
        name: its folder name under ``DIR/members/``, made from its values.
        base: the base scene file (absolute).
        values: axis (dotted scene key) -> this member's value; paths are absolute.
    """

    name: str
    base: Path
    values: dict[str, Any]

    def scene(self):
        """The member's resolved :class:`~cortexwarp.Scene` (the base scene with its values)."""
        from .scene import load_scene

        return load_scene(self.base, overrides=dict(self.values))


@dataclass(frozen=True)
class Sweep:
    """A resolved sweep: its members in order, every one checked to be a valid scene.

    Attributes:
        path: the sweep file, or None for a sweep built in Python.
        mode: ``"grid"``, ``"zip"`` or ``"random"``.
        axes: dotted scene key -> the values given (a list; in random mode a list or
            ``{"min": a, "max": b}``).
        members: the members, in the order they are run and listed.
        samples: random mode: members drawn; else None.
        seed: random mode: the seed of the draws; else None.
    """

    path: Path | None
    mode: str
    axes: dict[str, Any]
    members: tuple[Member, ...]
    samples: int | None = None
    seed: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """The sweep as plain data (``sweep.json``'s ``"sweep"``)."""
        return {
            "path": None if self.path is None else str(self.path),
            "mode": self.mode,
            "samples": self.samples,
            "seed": self.seed,
            "axes": self.axes,
            "members": [{"name": m.name, "base": str(m.base), "values": m.values} for m in self.members],
        }


def _scene_key(dotted: str):
    """The check of scene key ``dotted`` (e.g. ``model.growth_rate``), or None if there is no such key."""
    from . import scene_schema as S

    section, _, key = dotted.rpartition(".")
    cls = S._SECTIONS.get(section)
    if cls is None or f"{section}.{key}" in S._SECTIONS:
        return None
    for f in dataclasses.fields(cls):
        if f.name == key:
            return f.metadata["check"]
    return None


def _scene_keys() -> list[str]:
    from . import scene_schema as S

    return [f"{section}.{f.name}" for section, cls in S._SECTIONS.items() for f in dataclasses.fields(cls) if f"{section}.{f.name}" not in S._SECTIONS]


def _is_path_key(check) -> bool:
    from . import scene_validate as S

    while isinstance(check, S._OrUnset):
        check = check.item
    return isinstance(check, (S._MeshSource, S._File, S._Folder))


def _flatten_axes(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``[axes]`` as {dotted key: value}: quoted dotted keys as given, nested tables (unquoted
    dotted keys) joined, a table at a scene key kept as the value (random mode's range)."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}.{key}" if prefix else key
        if isinstance(value, Mapping) and _scene_key(dotted) is None and not set(value) <= {"min", "max"}:
            out.update(_flatten_axes(value, dotted))
        else:
            out[dotted] = value
    return out


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _short(value: Any, digits: int | None = None) -> str:
    """A value as it appears in a member name: numbers short, strings and paths without separators."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, int):
        text = str(value)
    elif isinstance(value, float):
        text = f"{value:.{digits}g}" if digits else repr(value)
    elif isinstance(value, (list, tuple)):
        text = "-".join(_short(v, digits) for v in value)
    else:
        text = Path(str(value)).stem if os.sep in str(value) else str(value)
    return re.sub(r"[^A-Za-z0-9._+-]", "-", text)


def _labels(keys: Sequence[str]) -> dict[str, str]:
    """Each axis's label in member names: its last part, or more parts where that is ambiguous."""
    labels = {}
    for key in keys:
        parts = key.split(".")
        for n in range(1, len(parts) + 1):
            label = ".".join(parts[-n:])
            if sum(1 for k in keys if k.split(".")[-n:] == parts[-n:]) == 1:
                break
        labels[key] = label
    return labels


def _member_name(values: Mapping[str, Any], labels: Mapping[str, str], digits: int | None = None) -> str:
    return ",".join(f"{labels[k]}={_short(v, digits)}" for k, v in values.items())


def _draw(spec: Any, rng, samples: int) -> list:
    """``samples`` random values of one axis: uniform in [min, max] (whole numbers where both
    bounds are), or drawn from a list."""
    if isinstance(spec, list):
        return [spec[i] for i in rng.integers(0, len(spec), samples)]
    lo, hi = spec["min"], spec["max"]
    if isinstance(lo, int) and isinstance(hi, int):
        return [int(v) for v in rng.integers(lo, hi + 1, samples)]
    return [float(v) for v in rng.uniform(lo, hi, samples)]


def _problems_of_axis(label: str, key: str, value: Any, mode: str) -> list[str]:
    where = f"{label}: axes.{key}"
    if _scene_key(key) is None:
        close = difflib.get_close_matches(key, _scene_keys(), n=1)
        hint = f'; did you mean "{close[0]}"?' if close else "; valid: dotted scene keys such as model.growth_rate (docs/scene-format.md)"
        return [f"{where}: unknown scene key{hint}"]
    if key == "output.dir":
        return [f"{where}: the sweep sets each member's folder (DIR/members/<name>); output.dir cannot be an axis"]
    if mode == "random" and isinstance(value, Mapping):
        extra = sorted(set(value) - {"min", "max"})
        if extra or set(value) != {"min", "max"}:
            return [f"{where}: a range is {{ min = a, max = b }}, got the keys {sorted(value)}"]
        lo, hi = value["min"], value["max"]
        if not (_is_number(lo) and _is_number(hi) and math.isfinite(lo) and math.isfinite(hi)):
            return [f"{where}: min and max must be finite numbers, got {lo!r} and {hi!r}"]
        if not lo < hi:
            return [f"{where}: min must be less than max, got min = {lo!r}, max = {hi!r}"]
        return []
    if not isinstance(value, list):
        what = "a list of values or a range { min = a, max = b }" if mode == "random" else "a list of values"
        return [f"{where}: must be {what}, got {type(value).__name__} {value!r}"]
    if not value:
        return [f"{where}: empty; give at least one value"]
    if mode == "grid":
        seen = []
        for v in value:
            if v in seen:
                return [f"{where}: the value {v!r} is given twice; each value makes one member"]
            seen.append(v)
    return []


def load_sweep(path: str | os.PathLike) -> Sweep:
    """Read and validate a sweep file: its keys, its axes and the scene of every member.

    Raises:
        SceneError: every problem at once, one line each, ``"<file>: <key>: <problem>"``; a value
            that makes an invalid scene names the axis and the members it breaks.
    """
    path = Path(path)
    label = str(path)
    from .toml_io import read_toml

    data = read_toml(path, "sweep")
    problems = [f"{label}: {name}: unknown section; valid: [sweep], [axes]" for name in data if name not in ("sweep", "axes")]
    head = data.get("sweep", {})
    if not isinstance(head, Mapping):
        problems.append(f"{label}: sweep: must be a table [sweep]")
        head = {}
    for key in head:
        if key not in _ALLOWED_SWEEP_KEYS:
            close = difflib.get_close_matches(key, _ALLOWED_SWEEP_KEYS, n=1)
            hint = f'did you mean "{close[0]}"?' if close else "valid: " + ", ".join(_ALLOWED_SWEEP_KEYS)
            problems.append(f"{label}: sweep.{key}: unknown key; {hint}")
    mode = head.get("mode", "grid")
    if mode not in MODES:
        problems.append(f"{label}: sweep.mode: must be one of {', '.join(repr(m) for m in MODES)}, got {mode!r}")
        mode = None
    samples = head.get("samples")
    seed = head.get("seed")
    if mode == "random":
        if samples is None:
            problems.append(f"{label}: sweep.samples: required in random mode: the number of members to draw")
        elif not (isinstance(samples, int) and not isinstance(samples, bool) and samples >= 1):
            problems.append(f"{label}: sweep.samples: must be a whole number of at least 1, got {samples!r}")
        seed = 0 if seed is None else seed
        if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
            problems.append(f"{label}: sweep.seed: must be a whole number of at least 0, got {seed!r}")
    elif mode is not None:
        for key, value in (("samples", samples), ("seed", seed)):
            if value is not None:
                problems.append(f"{label}: sweep.{key}: only valid with mode = \"random\" (mode is {mode!r})")
    base = head.get("base")
    base_path = None
    if base is None:
        problems.append(f"{label}: sweep.base: required: the base scene file, relative to this file")
    elif not isinstance(base, str) or not base:
        problems.append(f"{label}: sweep.base: must be the path of a scene file (a string), got {base!r}")
    else:
        base_path = Path(os.path.abspath(path.parent / Path(base).expanduser()))
        if not base_path.is_file():
            problems.append(f"{label}: sweep.base: scene file not found: {base_path} (relative to the folder of the sweep file)")
            base_path = None
    raw_axes = data.get("axes")
    axes: dict[str, Any] = {}
    if raw_axes is None or raw_axes == {}:
        problems.append(f"{label}: axes: required: at least one axis, e.g. \"model.growth_rate\" = [0.002, 0.004]")
    elif not isinstance(raw_axes, Mapping):
        problems.append(f"{label}: axes: must be a table [axes]")
    else:
        axes = _flatten_axes(raw_axes)
        for key, value in axes.items():
            problems += _problems_of_axis(label, key, value, mode or "grid")
    if mode == "zip":
        lengths = {key: len(value) for key, value in axes.items() if isinstance(value, list) and value}
        if len(set(lengths.values())) > 1:
            given = ", ".join(f"{key} has {n}" for key, n in lengths.items())
            problems.append(f"{label}: axes: zip mode needs lists of one length; {given}")
    if problems:
        raise SceneError(problems)
    axes = {key: _absolute(key, value, path.parent) for key, value in axes.items()}
    sweep = _build(path.resolve(), base_path, mode, axes, samples, seed)
    _check_members(label, sweep)
    return sweep


def _absolute(key: str, value: Any, folder: Path) -> Any:
    """Path values of a path key made absolute, relative to the sweep file's folder."""
    if not _is_path_key(_scene_key(key)):
        return value

    def one(v):
        if isinstance(v, str) and v != "phantom":
            return str(Path(os.path.abspath(folder / Path(v).expanduser())))
        return v

    return [one(v) for v in value] if isinstance(value, list) else value


def _build(path: Path | None, base: Path, mode: str, axes: dict[str, Any], samples: int | None, seed: int | None) -> Sweep:
    keys = list(axes)
    labels = _labels(keys)
    digits = None
    if mode == "grid":
        rows = [dict(zip(keys, combo)) for combo in itertools.product(*(axes[k] for k in keys))]
    elif mode == "zip":
        rows = [dict(zip(keys, combo)) for combo in zip(*(axes[k] for k in keys))]
    else:
        import numpy as np

        rng = np.random.default_rng(seed)
        columns = {k: _draw(axes[k], rng, samples) for k in keys}
        rows = [{k: columns[k][i] for k in keys} for i in range(samples)]
        digits = 4
    names = [_member_name(row, labels, digits) for row in rows]
    if mode == "random":
        width = len(str(len(rows) - 1))
        names = [f"{i:0{width}d}-{name}" for i, name in enumerate(names)]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        label = str(path) if path is not None else "<sweep>"
        raise SceneError([f"{label}: axes: values that differ give the same member name {n!r}; make them distinct" for n in clash])
    members = tuple(Member(name, base, row) for name, row in zip(names, rows))
    return Sweep(path, mode, axes, members, samples if mode == "random" else None, seed if mode == "random" else None)


def _check_members(label: str, sweep: Sweep) -> None:
    """Resolve every member's scene; raise SceneError naming, for each broken axis key, the
    members it breaks (problems of the base scene itself are listed once)."""
    broken: dict[str, list[str]] = {}
    for member in sweep.members:
        try:
            member.scene()
        except SceneError as e:
            for problem in e.problems:
                if problem.startswith("-o "):
                    key, _, message = problem[3:].partition(": ")
                    broken.setdefault(f"{label}: axes.{key}: {{members}}: {message}", []).append(member.name)
                else:
                    broken.setdefault(problem, [])
    if broken:
        lines = []
        for line, names in broken.items():
            if names:
                shown = ", ".join(f'"{n}"' for n in names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
                line = line.replace("{members}", f"member{'s' if len(names) > 1 else ''} {shown}")
            lines.append(line)
        raise SceneError(lines)


def members_sweep(members: Sequence[Member], *, mode: str = "zip", axes: Mapping[str, Any] | None = None) -> Sweep:
    """A sweep of members built in Python (each with its own base scene), checked like a sweep file."""
    names = [m.name for m in members]
    if len(set(names)) != len(names):
        raise CortexwarpError("members: names must be distinct")
    axes = dict(axes) if axes is not None else {k: [m.values.get(k) for m in members] for k in dict.fromkeys(k for m in members for k in m.values)}
    sweep = Sweep(None, mode, axes, tuple(members))
    _check_members("<sweep>", sweep)
    return sweep


# ---------------------------------------------------------------------------
# Running: tasks of members on Dask workers.


@dataclass(frozen=True)
class _Task:
    """What a worker needs to run one member: plain data, so that it travels to any cluster."""

    name: str
    base: str
    values: dict[str, Any]
    folder: str
    since: float | None = None
    """Keep a completed run only if it started at or after this time (seconds since the
    epoch): with ``--overwrite``, what an earlier sweep left is run again, what this
    sweep finished before a lost worker's task came back is kept. None: any completed run."""


def _finished(folder: Path, scene_dict: Mapping[str, Any] | None = None, since: float | None = None) -> dict | None:
    """The run.json of a completed run in ``folder`` (of the same scene, if given; started at
    or after ``since``, if given), else None."""
    try:
        info = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError):
        return None
    if info.get("status") != _DONE:
        return None
    if scene_dict is not None:
        from .output import _jsonable

        if info.get("scene") != _jsonable(scene_dict):
            return None
    if since is not None:
        import datetime

        try:
            started = datetime.datetime.strptime(info.get("started") or "", "%Y-%m-%dT%H:%M:%S%z").timestamp()
        except ValueError:
            return None
        if started < math.floor(since):
            return None
    return info


def _event(msg: dict) -> None:
    """Tell the client what a worker is doing (no-op outside a Dask worker)."""
    try:
        from distributed import get_worker

        get_worker().log_event(_EVENT_TOPIC, msg)
    except (ImportError, ValueError):
        pass


def _worker_name() -> str | None:
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except (ImportError, ValueError):
        return None


def _record(task: _Task, status: str, message: str, info: Mapping | None, wall: float) -> dict:
    return {
        "member": task.name,
        "status": status,
        "message": message,
        "final_measures": (info or {}).get("final_measures") or {},
        "device": ((info or {}).get("device") or {}).get("alias"),
        "device_name": ((info or {}).get("device") or {}).get("name"),
        "worker": _worker_name(),
        "wall_time": (info or {}).get("wall_time", wall),
    }


def _run_member(task: _Task, scene, device: str | None) -> dict:
    """Run one member's scene into its folder alone; its record."""
    from .runner import run

    started = _time.perf_counter()
    folder = Path(task.folder)
    _event({"member": task.name, "state": "running"})
    try:
        run(scene, out=folder, device=device, quiet=True, overwrite=True)  # the member's own folder: a rerun replaces it
        status, message = "done", ""
    except CortexwarpError as e:
        status, message = "failed", str(e).splitlines()[0] if str(e) else type(e).__name__
    except Exception as e:  # a member's bug must not end the others
        status, message = "failed", f"{type(e).__name__}: {e}"
    try:
        info = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError):
        info = None
    record = _record(task, status, message, info, _time.perf_counter() - started)
    if status != "done":
        record["final_measures"] = {}
    return record


def _run_batch(tasks: Sequence[_Task], device: str | None) -> list[dict]:
    """One Dask task: run ``tasks`` on this worker's device; their records.

    The one place that turns members into runs. Members that a :class:`~cortexwarp.Batch`
    can step together (:func:`cortexwarp.batch.check_scenes`) run as one batch of worlds in
    the same launches; the others one after another through :func:`cortexwarp.run`. Either
    way each member gets the run folder a single run of its scene writes, bit for bit.
    """
    records, pending, scenes = [], [], []
    for task in tasks:
        try:
            scene = Member(task.name, Path(task.base), task.values).scene()
        except CortexwarpError as e:
            records.append(_record(task, "failed", str(e).splitlines()[0], None, 0.0))
            continue
        done = _finished(Path(task.folder), scene.to_dict(), task.since)
        if done is not None:  # a task run again after its worker was lost keeps what it finished
            records.append(_record(task, "done", "", done, 0.0))
        else:
            pending.append(task)
            scenes.append(scene)
    # A batch writes fresh folders only; a member run again (resumed, or its worker lost)
    # replaces its own folder through a run of its own.
    fresh = [i for i, task in enumerate(pending) if not _has_files(Path(task.folder))]
    if len(fresh) > 1 and _batchable([scenes[i] for i in fresh]):
        records += _run_as_batch([pending[i] for i in fresh], [scenes[i] for i in fresh], device)
    else:
        fresh = []
    for i, (task, scene) in enumerate(zip(pending, scenes)):
        if i not in fresh:
            records.append(_run_member(task, scene, device))
    order = {task.name: i for i, task in enumerate(tasks)}
    records.sort(key=lambda r: order[r["member"]])
    return records


def _has_files(folder: Path) -> bool:
    try:
        return any(folder.iterdir())
    except OSError:
        return False


def _batchable(scenes) -> bool:
    from .batch import check_scenes

    try:
        check_scenes(scenes)
    except SceneError:
        return False
    return True


def _run_as_batch(tasks: Sequence[_Task], scenes, device: str | None) -> list[dict]:
    """Run members as one batch of worlds; each member's record from its run.json."""
    from .batch_command import run_batch

    started = _time.perf_counter()
    for task in tasks:
        _event({"member": task.name, "state": "running"})
    try:
        statuses = run_batch(scenes, folders=[t.folder for t in tasks], device=device, quiet=True)
        problem = None
    except CortexwarpError as e:
        statuses, problem = ["failed"] * len(tasks), str(e).splitlines()[0]
    except Exception as e:  # a bug must not end the other tasks
        statuses, problem = ["failed"] * len(tasks), f"{type(e).__name__}: {e}"
    records = []
    for task, status in zip(tasks, statuses):
        try:
            info = json.loads((Path(task.folder) / "run.json").read_text())
        except (OSError, ValueError):
            info = None
        ok = status == _DONE
        message = "" if ok else (problem or status.removeprefix("failed: ").splitlines()[0])
        record = _record(task, "done" if ok else "failed", message, info, _time.perf_counter() - started)
        if not ok:
            record["final_measures"] = {}
        records.append(record)
    return records


def _cuda_ids(devices: Sequence[str]) -> list[int]:
    ids = []
    for d in devices:
        name = "cuda:0" if d == "cuda" else d
        if not re.fullmatch(r"cuda:\d+", name):
            raise CortexwarpError(f"--devices: {d!r} is not a GPU; give cuda:N names, e.g. --devices cuda:0,cuda:2")
        ids.append(int(name.split(":")[1]))
    if len(set(ids)) != len(ids):
        raise CortexwarpError(f"--devices: a GPU is named twice in {','.join(devices)}")
    return ids


@dataclass(frozen=True)
class _Layout:
    """The embedded cluster a sweep starts.

    Attributes:
        kind: ``"cpu"`` or ``"cuda"`` (picks :data:`DEFAULT_BATCH`).
        workers: worker processes, one thread each.
        gpus: the GPUs (CUDA indices), one worker each; None on the CPU.
        cuda_cluster: start dask-cuda's LocalCUDACluster (each worker sees its own card only).
        task_device: the Warp device each task runs on (``"cuda:0"`` in a LocalCUDACluster,
            where every worker's card is its cuda:0).
        note: a line for the user (GPUs left idle for want of dask-cuda), or None.
    """

    kind: str
    workers: int
    gpus: tuple[int, ...] | None
    cuda_cluster: bool
    task_device: str
    note: str | None = None


def _layout(available: Sequence[str], device: str | None, devices: Sequence[str] | None, workers: int | None,
            has_dask_cuda: bool, cores: int) -> _Layout:
    """The embedded cluster for the options, on a host whose Warp devices are ``available``
    (``["cpu", "cuda:0", ...]``): one worker per core on the CPU, one per GPU on GPUs (all of
    them unless ``device``, ``devices`` or ``workers`` restrict it). Bad options raise CortexwarpError."""
    if workers is not None and workers < 1:
        raise CortexwarpError(f"--workers: must be at least 1, got {workers}")
    if device is not None and devices:
        raise CortexwarpError("--device and --devices: give one of them")
    gpus = [int(d.split(":")[1]) for d in available if d.startswith("cuda:")]
    note = None
    if devices:
        ids = _cuda_ids(devices)
        missing = [f"cuda:{i}" for i in ids if i not in gpus]
        if missing:
            raise CortexwarpError(f"--devices: {', '.join(missing)} not available; valid: {', '.join(available[1:]) or 'no GPU here'}")
        if len(ids) > 1 and not has_dask_cuda:
            _dask_cuda()  # raises, with the install command
    elif device is None:
        ids = gpus or None
        if ids and len(ids) > 1 and not has_dask_cuda:
            note = (f"{len(ids)} GPUs, but one worker per GPU needs dask-cuda (pip install dask-cuda); running on cuda:0 only")
            ids = ids[:1]
    else:
        name = "cuda:0" if device == "cuda" else device
        if name not in available:
            raise CortexwarpError(f"device {device!r} is not available; valid: {', '.join(available)}")
        ids = None if name == "cpu" else [int(name.split(":")[1])]
    if ids is None:
        return _Layout("cpu", workers or cores, None, False, "cpu")
    if workers is not None:
        if workers > len(ids):
            raise CortexwarpError(f"--workers: {workers}, but only {len(ids)} GPU{'s' if len(ids) > 1 else ''} (one worker per GPU)")
        ids = ids[:workers]
    if len(ids) == 1 and not has_dask_cuda:
        return _Layout("cuda", 1, tuple(ids), False, f"cuda:{ids[0]}", note)
    return _Layout("cuda", len(ids), tuple(ids), True, "cuda:0", note)


@dataclass
class _Plan:
    """Where the members run: the client, the embedded cluster (None with a scheduler), the
    device each task uses (None: each worker's default), the workers, the device kind."""

    client: Any
    cluster: Any
    device: str | None
    workers: int
    kind: str
    description: str


def _start(scheduler: str | None, workers: int | None, device: str | None, devices: Sequence[str] | None) -> _Plan:
    """Connect to ``scheduler`` or start the embedded cluster of :func:`_layout`; a cluster that
    does not start is a CortexwarpError."""
    try:
        return _start_cluster(scheduler, workers, device, devices)
    except CortexwarpError:
        raise
    except Exception as e:
        raise CortexwarpError(
            f"the local Dask cluster did not start ({type(e).__name__}: {e}); from a script, call cw.sweep "
            "under `if __name__ == \"__main__\":` (Dask starts its workers by running the script's module again)"
        ) from None


def _start_cluster(scheduler, workers, device, devices) -> _Plan:
    distributed = _distributed()
    if scheduler is not None:
        if devices:
            raise CortexwarpError("--devices and --scheduler: the cluster's own workers pick their GPUs; give --device or neither")
        try:
            client = distributed.Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as e:
            raise CortexwarpError(f"--scheduler {scheduler}: cannot connect: {e}") from None
        count = len(client.scheduler_info().get("workers", {}))
        kind = "cuda" if device and device.startswith("cuda") else "cpu"
        return _Plan(client, None, device, max(count, 1), kind, f"the cluster at {scheduler} ({count} workers)")
    from .device import available_devices

    available = available_devices()
    layout = _layout(available, device, devices, workers, _has_dask_cuda(), _cpu_count())
    if layout.note:
        print(f"cortexwarp: note: {layout.note}", file=sys.stderr)
    options = dict(n_workers=layout.workers, threads_per_worker=1, dashboard_address=None, memory_limit=0)
    if layout.cuda_cluster:
        cluster = _dask_cuda().LocalCUDACluster(CUDA_VISIBLE_DEVICES=",".join(str(i) for i in layout.gpus), **options)
    else:
        cluster = distributed.LocalCluster(processes=True, **options)
    if layout.gpus is None:
        what = f"{layout.workers} CPU worker{'s' if layout.workers > 1 else ''}"
    else:
        what = f"{layout.workers} GPU worker{'s' if layout.workers > 1 else ''} ({', '.join(f'cuda:{i}' for i in layout.gpus)})"
    return _Plan(distributed.Client(cluster), cluster, layout.task_device, layout.workers, layout.kind, what)


def _has_dask_cuda() -> bool:
    import importlib.util

    return importlib.util.find_spec("dask_cuda") is not None


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


# ---------------------------------------------------------------------------
# Progress.


class SweepProgress:
    """A one-line progress display of a sweep on ``stream``: members done, running and failed, ETA.

    On a terminal the line is redrawn in place; otherwise a line is written at the start,
    about every tenth of the members and at the end.
    """

    WIDTH = 20

    def __init__(self, stream: TextIO, total: int):
        self.stream = stream
        self.total = total
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.started = _time.perf_counter()
        self.done = self.failed = 0
        self.running: set[str] = set()
        self._decile = -1
        self._drawn = 0
        self._lock = threading.Lock()

    def update(self, member: str, state: str) -> None:
        """``state``: ``"running"``, ``"done"`` or ``"failed"``."""
        with self._lock:
            if state == "running":
                self.running.add(member)
            else:
                self.running.discard(member)
                if state == "done":
                    self.done += 1
                else:
                    self.failed += 1
            self._draw()

    def format(self) -> str:
        finished = self.done + self.failed
        fraction = finished / self.total if self.total else 1.0
        filled = int(round(fraction * self.WIDTH))
        elapsed = _time.perf_counter() - self.started
        eta = elapsed / finished * (self.total - finished) if finished else math.inf
        from .runner import _duration

        return (
            f"members {finished}/{self.total} [{'#' * filled}{'.' * (self.WIDTH - filled)}] {100 * fraction:3.0f}%"
            f"  done {self.done}  running {len(self.running)}  failed {self.failed}  ETA {_duration(eta)}"
        )

    def _draw(self) -> None:
        line = self.format()
        if self.tty:
            self.stream.write("\r" + line.ljust(self._drawn))
            self._drawn = len(line)
        else:
            finished = self.done + self.failed
            decile = 10 * finished // max(self.total, 1)
            if decile <= self._decile and finished != self.total:
                return
            self._decile = decile
            self.stream.write(line + "\n")
        self.stream.flush()

    def finish(self) -> None:
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()


# ---------------------------------------------------------------------------
# The sweep.


@dataclass(frozen=True)
class SweepResult:
    """What a finished sweep did.

    Attributes:
        out: the sweep folder (absolute).
        rows: one dict per member, as in ``sweep.csv`` (``member``, ``status``, the axes,
            the final measures, ``device``, ``worker``, ``wall_time``, ``message``).
        done: members done (run now or found completed with ``resume``).
        failed: members failed.
        computed: members run by this call (the others were found completed).
        wall_time: seconds from the start of the sweep to its end.
    """

    out: Path
    rows: list[dict]
    done: int
    failed: int
    computed: int
    wall_time: float


def _final_measure_names(records: Sequence[dict]) -> list[str]:
    names: list[str] = []
    for record in records:
        for name in record["final_measures"]:
            if name not in names:
                names.append(name)
    return names


def _rows(sweep: Sweep, records: Mapping[str, dict]) -> tuple[list[dict], list[str]]:
    axes = list(sweep.axes)
    measures = _final_measure_names(list(records.values()))
    scenes = len({m.base for m in sweep.members}) > 1  # members of several base scenes: name each one's
    columns = ["member", "status", *axes, *measures, *(["scene"] if scenes else []), "device", "worker", "wall_time", "message"]
    rows = []
    for member in sweep.members:
        record = records[member.name]
        row = {"member": member.name, "status": record["status"]}
        if scenes:
            row["scene"] = member.base.stem
        row.update({k: member.values.get(k) for k in axes})
        row.update({k: record["final_measures"].get(k) for k in measures})
        row.update(device=record.get("device"), worker=record.get("worker"), wall_time=record.get("wall_time"), message=record.get("message", ""))
        rows.append(row)
    return rows, columns


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return json.dumps(value)
    return str(value)


def _write_tables(out: Path, rows: list[dict], columns: list[str]) -> list[Path]:
    from .output import _replace, _replace_text

    import io

    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    _replace_text(out / "sweep.csv", text.getvalue())
    written = [out / "sweep.csv"]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written

    def column(name):
        values = [row.get(name) for row in rows]
        if any(isinstance(v, (list, tuple, dict)) for v in values):
            values = [None if v is None else json.dumps(v) for v in values]
        elif any(isinstance(v, float) for v in values) and all(v is None or _is_number(v) for v in values):
            values = [None if v is None else float(v) for v in values]
        return values

    table = pa.table({name: column(name) for name in columns})
    _replace(out / "sweep.parquet", lambda tmp: pq.write_table(table, tmp))
    return written + [out / "sweep.parquet"]


def _versions() -> dict[str, str | None]:
    import platform

    from .output import _version

    return {name: _version(dist) for name, dist in (("cortexwarp", "cortexwarp"), ("warp", "warp-lang"), ("dask", "dask"),
                                                      ("distributed", "distributed"), ("dask_cuda", "dask-cuda"),
                                                      ("numpy", "numpy"))} | {"python": platform.python_version()}


def sweep(
    sweep: "Sweep | str | os.PathLike",
    out: str | os.PathLike | None = None,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    batch: int | None = None,
    device: str | None = None,
    devices: Sequence[str] | None = None,
    resume: bool = False,
    overwrite: bool = False,
    quiet: bool = True,
    figures: bool = True,
    progress: Callable[[str, str], None] | None = None,
) -> SweepResult:
    """Run every member of a sweep on Dask and write the sweep folder.

    Args:
        sweep: a sweep file or a :class:`Sweep` (:func:`load_sweep`).
        out: the sweep folder; None: ``runs/<sweep file stem>``.
        scheduler: address of a running Dask scheduler (``tcp://host:8786``); None: an embedded
            cluster, one worker per CPU core, or one per GPU when the device is CUDA.
        workers: workers of the embedded cluster (default: every core, or every GPU).
        batch: members per Dask task (default :data:`DEFAULT_BATCH` of the device kind).
        device: "cpu", "cuda" or "cuda:N": one device (None: every GPU, one worker each, else
            the CPU; with ``scheduler``, each worker's own default).
        devices: GPUs of the embedded cluster, one worker each (``["cuda:0", "cuda:2"]``).
        resume: keep members whose ``run.json`` says completed for the same scene; run the rest.
        overwrite: run every member again in a folder that holds a sweep.
        quiet: False: a progress bar on stderr and a summary on stdout.
        figures: draw ``DIR/figures/`` (axes figures and the contact sheet).
        progress: called with (member, state) as members start (``"running"``) and end
            (``"done"``, ``"failed"``), instead of the progress bar.

    Raises:
        CortexwarpError: bad input (sweep file, scenes, options, an unreachable scheduler, a
            folder holding another sweep without ``resume`` or ``overwrite``).
        KeyboardInterrupt: after the running tasks are cancelled; every finished member stays.
    """
    started = _time.perf_counter()
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    if batch is not None and batch < 1:
        raise CortexwarpError(f"--batch: must be at least 1, got {batch}")
    if out is None:
        out = Path("runs") / (sweep.path.stem if sweep.path is not None else "sweep")
    out = Path(out).absolute()
    if (out / "sweep.json").exists() and not (resume or overwrite):
        raise CortexwarpError(f"{out}: holds a sweep already; --resume finishes it, --overwrite runs it again, or choose another --out")
    members_dir = out / "members"
    try:
        members_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CortexwarpError(f"{out}: cannot write the sweep folder: {e.strerror or e}") from None
    since = _time.time() if overwrite and not resume else None
    tasks = {m.name: _Task(m.name, str(m.base), dict(m.values), str(members_dir / m.name), since) for m in sweep.members}
    records: dict[str, dict] = {}
    if resume:
        for member in sweep.members:
            info = _finished(Path(tasks[member.name].folder), member.scene().to_dict())
            if info is not None:
                records[member.name] = _record(tasks[member.name], "done", "", info, 0.0)
    todo = [tasks[m.name] for m in sweep.members if m.name not in records]
    bar = None
    if progress is None and not quiet:
        bar = SweepProgress(sys.stderr, len(todo))
        progress = bar.update
    plan = _start(scheduler, workers, device, devices) if todo else None
    size = None
    try:
        if todo:
            size = batch or max(1, min(DEFAULT_BATCH[plan.kind], math.ceil(len(todo) / plan.workers)))
            if not quiet:
                print(f"cortexwarp sweep: {len(todo)} members on {plan.description}, {size} per task", file=sys.stderr)
            records.update(_execute(plan, todo, size, progress))
    finally:
        if plan is not None:
            _stop(plan)
        if bar is not None:
            bar.finish()
    rows, columns = _rows(sweep, records)
    _write_tables(out, rows, columns)
    from .output import _jsonable, _replace_text

    info = {
        "sweep": sweep.to_dict(),
        "out": str(out),
        "members": len(rows),
        "done": sum(r["status"] == "done" for r in rows),
        "failed": sum(r["status"] != "done" for r in rows),
        "computed": len(todo),
        "cluster": None if plan is None else plan.description,
        "scheduler": scheduler,
        "device": device if not devices else list(devices),
        "batch": size,
        "finished": _time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "wall_time": _time.perf_counter() - started,
        "versions": _versions(),
    }
    _replace_text(out / "sweep.json", json.dumps(_jsonable(info), indent=2) + "\n")
    if figures:
        from .figures import sweep_figures

        measures = _final_measure_names(list(records.values()))
        sweep_figures(out, rows, list(sweep.axes), measures, grouped=sweep.mode != "random")
    result = SweepResult(out, rows, info["done"], info["failed"], len(todo), info["wall_time"])
    if not quiet:
        print(f"sweep folder: {out}\nmembers: {result.done} done, {result.failed} failed ({result.computed} run now); "
              f"wall time {result.wall_time:.1f} s")
    return result


def _execute(plan: _Plan, todo: Sequence[_Task], size: int, progress) -> dict[str, dict]:
    """Submit the tasks, collect every record; a task that Dask gives up on (its workers lost
    too often) marks its members failed."""
    distributed = _distributed()
    client = plan.client
    if progress is not None:
        def handler(event):
            _, msg = event
            if msg.get("state") == "running":
                progress(msg["member"], "running")

        client.subscribe_topic(_EVENT_TOPIC, handler)
    batches = [list(todo[i:i + size]) for i in range(0, len(todo), size)]
    futures = {client.submit(_run_batch, b, plan.device, key=f"cortexwarp-sweep-{b[0].name}-{i}", pure=False): b
               for i, b in enumerate(batches)}
    records: dict[str, dict] = {}
    try:
        for future in distributed.as_completed(list(futures)):
            batch = futures[future]
            try:
                results = future.result()
            except distributed.KilledWorker as e:
                results = [_record(t, "failed", f"worker lost: {e}", None, math.nan) for t in batch]
            except Exception as e:
                results = [_record(t, "failed", f"{type(e).__name__}: {e}", None, math.nan) for t in batch]
            for record in results:
                records[record["member"]] = record
                if progress is not None:
                    progress(record["member"], record["status"])
    except BaseException:
        client.cancel(list(futures))
        raise
    finally:
        if progress is not None:
            try:
                client.unsubscribe_topic(_EVENT_TOPIC)
            except Exception:
                pass
    return records


def _stop(plan: _Plan) -> None:
    import logging

    # A worker that takes long to exit is killed by its nanny; that is no news to the user.
    nanny = logging.getLogger("distributed.nanny")
    level = nanny.level
    nanny.setLevel(logging.ERROR)
    try:
        plan.client.close()
        if plan.cluster is not None:
            plan.cluster.close()
    finally:
        nanny.setLevel(level)


# ---------------------------------------------------------------------------
# The command.


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cortexwarp sweep",
        description="Run a sweep: one base scene, lists of values for its keys, every member on Dask (docs/sweeps.md).",
        epilog="exit status: 0 every member done, 2 bad input, 3 one or more members failed, 130 interrupted",
    )
    parser.add_argument("sweep", metavar="SWEEP", help="sweep file (TOML)")
    parser.add_argument("--out", metavar="DIR", help="sweep folder (default runs/<sweep file stem>)")
    parser.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://host:8786 (default: a local cluster)")
    parser.add_argument("--workers", type=int, metavar="N", help="workers of the local cluster (default: one per CPU core, or per GPU)")
    parser.add_argument("--batch", type=int, metavar="B", help=f"members per task (default {DEFAULT_BATCH['cpu']} on the CPU, {DEFAULT_BATCH['cuda']} on a GPU)")
    parser.add_argument("--device", metavar="DEVICE", help="cpu, cuda or cuda:N: one device (default: every GPU, one worker each, else every CPU core)")
    parser.add_argument("--devices", metavar="LIST", help="GPUs of the local cluster, one worker each, e.g. cuda:0,cuda:2")
    parser.add_argument("--resume", action="store_true", help="keep members already completed in DIR; run the rest")
    parser.add_argument("--overwrite", action="store_true", help="run every member again in a folder that holds a sweep")
    parser.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    return parser


def main(argv: list[str]) -> int:
    """Run ``cortexwarp sweep`` with ``argv`` (the arguments after ``sweep``); return the exit status."""
    args = _parser().parse_args(argv)
    from . import signals

    with signals.handled():  # SIGINT, SIGTERM and SIGHUP alike
        return _main(args, signals)


def _main(args, signals) -> int:
    out = args.out
    try:
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING
        devices = [d.strip() for d in args.devices.split(",") if d.strip()] if args.devices else None
        result = sweep(
            args.sweep, args.out, scheduler=args.scheduler, workers=args.workers, batch=args.batch, device=args.device,
            devices=devices, resume=args.resume, overwrite=args.overwrite, quiet=args.quiet,
        )
        out = result.out
    except CortexwarpError as e:
        print_error(e)
        return e.exit_code
    except KeyboardInterrupt as e:
        return signals.report(e, where=f"; every finished member is in {Path(out) / 'members'}, --resume runs the rest" if out else "")
    if result.failed:
        failed = [r for r in result.rows if r["status"] != "done"]
        for row in failed[:10]:
            print(f"cortexwarp: member {row['member']} failed: {row['message']}", file=sys.stderr)
        if len(failed) > 10:
            print(f"cortexwarp: ... and {len(failed) - 10} more; see {result.out / 'sweep.csv'}", file=sys.stderr)
        return EXIT_FAILED
    return 0
