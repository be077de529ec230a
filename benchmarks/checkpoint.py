"""Time a checkpoint against a frame: what ``output.checkpoint_every`` costs a run.

    python benchmarks/checkpoint.py                          # 20,480 triangles on every device present
    python benchmarks/checkpoint.py --sizes 5,7 --devices cuda:0 --json results.jsonl

Per device and phantom size: the median seconds of a run's frame (``steps_per_frame``
steps with the stability monitor, the measures and the frame written to a run folder, as
``cortexwarp SCENE`` does them; snapshots left out), of writing one checkpoint (:func:`cortexwarp.checkpoint.write_checkpoint`: the state
copied to the host, written, flushed to the disk with fsync and renamed) and of reading
one back, its size in bytes and bytes per triangle, and the share of a run's time that
checkpoints every 1, 20 (the default) and 50 frames add (checkpoint / (every x frame)). The scene is
the default (``scenes/phantom.toml``) at ``--sizes``; add ``--self-intersection`` for the
scene with that rule (its pair list is part of the checkpoint).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import warp as wp

import cortexwarp as cw
from cortexwarp.device import available_devices
from cortexwarp.checkpoint import read_checkpoint, write_checkpoint
from cortexwarp.output import RunWriter
from step import emit  # benchmarks/step.py, beside this script


def measure(subdivisions: int, device: str, frames: int, repeats: int, self_intersection: bool, folder: Path) -> dict:
    extra = {"self_intersection": {}} if self_intersection else {}
    scene = cw.Scene(mesh={"phantom": {"subdivisions": subdivisions}}, **extra)
    sim = cw.Simulation(scene, device=device)
    scene_dict = scene.to_dict()
    writer = RunWriter(
        folder / f"run-{device.replace(':', '')}-{subdivisions}", faces=sim.faces, scene_toml=scene.to_toml(),
        scene=scene_dict, frames=frames + 1, mesh_every=frames + 2, formats=(), device=sim.device, device_name=sim.device_name,
    )

    def frame() -> None:
        sim.step(sim.steps_per_frame, check=True)
        writer.write_frame(step=sim.step_count, time=sim.time, positions=sim.positions(), measures=sim.measures(per_vertex=True))

    frame()  # compile and capture first
    frame_times = []
    for _ in range(frames):
        started = time.perf_counter()
        frame()
        frame_times.append(time.perf_counter() - started)
    writer.close("completed")
    writes, reads = [], []
    for i in range(repeats):
        started = time.perf_counter()
        path = write_checkpoint(folder, sim, frame=i, scene_dict=scene_dict)
        writes.append(time.perf_counter() - started)
        started = time.perf_counter()
        read_checkpoint(path)
        reads.append(time.perf_counter() - started)
    frame_s, write = statistics.median(frame_times), statistics.median(writes)
    size = os.path.getsize(path)
    return {
        "benchmark": "checkpoint",
        "device": device,
        "device_name": wp.get_device(device).name,
        "host": platform.node(),
        "date": time.strftime("%Y-%m-%d"),
        "warp": wp.__version__,
        "triangles": len(sim.faces),
        "self_intersection": self_intersection,
        "steps_per_frame": sim.steps_per_frame,
        "frame_s": round(frame_s, 5),
        "checkpoint_write_s": round(write, 5),
        "checkpoint_read_s": round(statistics.median(reads), 5),
        "bytes": size,
        "bytes_per_triangle": round(size / len(sim.faces), 1),
        "overhead_every_1": round(write / frame_s, 4),
        "overhead_every_20": round(write / (20 * frame_s), 4),
        "overhead_every_50": round(write / (50 * frame_s), 4),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="5", help="phantom subdivision levels (5: 20,480 triangles, 7: 327,680)")
    parser.add_argument("--devices", default=None, help="comma-separated Warp devices (default: every device present)")
    parser.add_argument("--frames", type=int, default=None, help="timed frames (default 20 on GPU, 3 on CPU)")
    parser.add_argument("--repeats", type=int, default=10, help="checkpoints written and read (default 10)")
    parser.add_argument("--self-intersection", action="store_true", help="the scene with [self_intersection]")
    parser.add_argument("--json", default=None, help="append JSON lines to this file instead of stdout")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    devices = args.devices.split(",") if args.devices else available_devices()
    with tempfile.TemporaryDirectory(prefix="cortexwarp-checkpoint-") as tmp:
        for device in devices:
            frames = args.frames or (20 if device.startswith("cuda") else 3)
            for size in (int(s) for s in args.sizes.split(",")):
                row = measure(size, device, frames, args.repeats, args.self_intersection, Path(tmp))
                emit(row, args.json)
                print(
                    f"{device} {row['triangles']} triangles: frame {row['frame_s']:.4f} s, checkpoint "
                    f"{row['checkpoint_write_s']:.4f} s ({row['bytes'] / 1e6:.2f} MB), "
                    f"every 20 frames +{100 * row['overhead_every_20']:.2f} %",
                    file=sys.stderr,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
