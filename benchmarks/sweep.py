"""Time whole sweeps (``cortexwarp sweep``): worker scaling on the CPU, one GPU's overhead, several GPUs.

    python benchmarks/sweep.py cpu --json results.jsonl            # 16 members on 1 and 2 CPU workers
    python benchmarks/sweep.py gpu --json results.jsonl            # 256 members of the 20,480-triangle phantom, 2,000 steps each, one GPU
    python benchmarks/sweep.py gpu --gpus 1,2,4,8 --members 1024 --json results.jsonl   # the same sweep on 1, 2, 4 and 8 GPUs

Every member is the phantom with its own shape seed (``mesh.phantom.seed`` is
the axis), so all members cost the same. Each configuration is one call of
:func:`cortexwarp.sweep` with an embedded cluster, timed from the call to its
return: cluster start, Warp start-up in each worker, scheduling, the steps,
the measures and every file included (the figures left out).

Per row: ``wall_s``, ``members_per_s`` and, against the first row of the same
call (one worker, or one GPU), ``speedup`` and ``efficiency`` (speedup over
the workers). ``gpu`` rows also give ``stepping_s``: the steps alone, timed in
this process on one GPU for a few members (the graph replayed frame by frame,
no measures or files) and scaled to all members, and ``overhead`` = wall_s
over stepping_s minus 1, per GPU. ``identical`` says whether every member's
``frames.h5`` positions equal, bit for bit, those of the first row's run.
``load_before`` / ``load_after``: the host's 1-minute load average, since a busy
CPU host makes the CPU scaling figure unreliable.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

import cortexwarp as cw
from step import commit  # benchmarks/step.py, beside this script

BASE = """
[mesh.phantom]
subdivisions = {subdivisions}
[solver]
frames = {frames}
steps_per_frame = {steps_per_frame}
[output]
formats = []
"""

def _warp_version() -> str:
    import warp as wp

    return wp.__version__


def write_sweep(folder: Path, members: int, subdivisions: int, frames: int, steps_per_frame: int) -> Path:
    (folder / "base.toml").write_text(BASE.format(subdivisions=subdivisions, frames=frames, steps_per_frame=steps_per_frame))
    seeds = ", ".join(str(s) for s in range(members))
    path = folder / "sweep.toml"
    path.write_text(f'[sweep]\nbase = "base.toml"\n[axes]\n"mesh.phantom.seed" = [{seeds}]\n')
    return path


def positions(out: Path, rows: list[dict]) -> dict[str, np.ndarray]:
    """Every done member's frames.h5 positions, by member name."""
    found = {}
    for row in rows:
        if row["status"] == "done":
            with h5py.File(out / "members" / row["member"] / "frames.h5", "r") as f:
                found[row["member"]] = f["frames/positions"][()]
    return found


def stepping_alone(sweep_path: Path, device: str, count: int) -> float:
    """Seconds to step ``count`` members' frames in this process (compiling and capture left out), mean per member."""
    import warp as wp

    from cortexwarp.sweeps import load_sweep

    sweep = load_sweep(sweep_path)
    times = []
    for member in sweep.members[: count + 1]:
        sim = cw.Simulation(member.scene(), device=device)
        solver = sim.scene.solver
        sim.step(solver.steps_per_frame)  # capture the frame graph
        wp.synchronize_device(sim.device)
        t = time.perf_counter()
        for _ in range(solver.frames - 1):
            sim.step(solver.steps_per_frame)
        wp.synchronize_device(sim.device)
        times.append((time.perf_counter() - t) * solver.frames / (solver.frames - 1))
    return float(np.mean(times[1:] if len(times) > 1 else times))  # the first member warms up


def run_configs(kind: str, configs: list[int], sweep_path: Path, work: Path, args) -> list[dict]:
    rows, reference = [], None
    for count in configs:
        out = work / f"out-{kind}-{count}"
        shutil.rmtree(out, ignore_errors=True)
        load_before = os.getloadavg()[0]
        t = time.perf_counter()
        if kind == "cpu":
            result = cw.sweep(sweep_path, out, workers=count, device="cpu", batch=args.batch, figures=False)
        else:
            result = cw.sweep(sweep_path, out, devices=[f"cuda:{i}" for i in range(count)], batch=args.batch, figures=False)
        wall = time.perf_counter() - t
        found = positions(out, result.rows)
        if reference is None:
            reference = found
        identical = found.keys() == reference.keys() and all(np.array_equal(found[k], reference[k]) for k in found)
        row = {
            "benchmark": "sweep",
            "kind": kind,
            "workers": count,
            "members": len(result.rows),
            "failed": result.failed,
            "subdivisions": args.subdivisions,
            "frames": args.frames,
            "steps_per_frame": args.steps_per_frame,
            "steps_per_member": args.frames * args.steps_per_frame,
            "batch": args.batch,
            "wall_s": wall,
            "members_per_s": len(result.rows) / wall,
            "identical": bool(identical),
            "load_before": load_before,
            "load_after": os.getloadavg()[0],
            "cpu_cores": os.cpu_count(),
            "date": time.strftime("%Y-%m-%d"),
            "warp": _warp_version(),
            "commit": commit(),
            "host": platform.node(),
        }
        row["speedup"] = rows[0]["wall_s"] / wall if rows else 1.0
        row["efficiency"] = row["speedup"] * rows[0]["workers"] / count if rows else 1.0
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("kind", choices=("cpu", "gpu"), help="cpu: worker scaling on the CPU; gpu: one or several GPUs")
    parser.add_argument("--members", type=int, default=None, help="members of the sweep (default: cpu 16, gpu 256)")
    parser.add_argument("--workers", default="1,2", help="cpu: worker counts to time (default 1,2)")
    parser.add_argument("--gpus", default="1", help="gpu: GPU counts to time, each 0..G-1 (default 1; e.g. 1,2,4,8)")
    parser.add_argument("--subdivisions", type=int, default=None, help="phantom subdivisions (default: cpu 4, gpu 5 = 20,480 triangles)")
    parser.add_argument("--frames", type=int, default=None, help="frames per member (default: cpu 10, gpu 20)")
    parser.add_argument("--steps-per-frame", type=int, default=None, help="steps per frame (default: 100)")
    parser.add_argument("--batch", type=int, default=None, help="members per Dask task (default: the sweep's)")
    parser.add_argument("--stepping-members", type=int, default=4, help="gpu: members timed for the stepping-alone figure")
    parser.add_argument("--keep", metavar="DIR", help="write the sweeps into DIR and keep them (default: a temporary folder)")
    parser.add_argument("--json", default=None, help="append JSON lines to this file instead of stdout")
    args = parser.parse_args(argv)
    gpu = args.kind == "gpu"
    args.members = args.members or (256 if gpu else 16)
    args.subdivisions = args.subdivisions if args.subdivisions is not None else (5 if gpu else 4)
    args.frames = args.frames or (20 if gpu else 10)
    args.steps_per_frame = args.steps_per_frame or 100
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="cortexwarp-sweep-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        sweep_path = write_sweep(work, args.members, args.subdivisions, args.frames, args.steps_per_frame)
        configs = [int(x) for x in (args.gpus if gpu else args.workers).split(",")]
        rows = run_configs(args.kind, configs, sweep_path, work, args)
        if gpu:
            import warp as wp

            per_member = stepping_alone(sweep_path, "cuda:0", args.stepping_members)
            for row in rows:
                row["stepping_s"] = per_member * row["members"] / row["workers"]
                row["overhead"] = row["wall_s"] / row["stepping_s"] - 1.0
                row["device_name"] = wp.get_device("cuda:0").name
                row["host_gpus"] = wp.get_cuda_device_count()
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    text = "".join(json.dumps(row) + "\n" for row in rows)
    if args.json:
        with open(args.json, "a") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
