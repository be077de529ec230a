"""Time writing one frame of a run folder: what ``frames.h5``'s commit costs a frame.

    python benchmarks/frame_write.py                           # 320 and 327,680 triangles
    python benchmarks/frame_write.py --sizes 2,7 --frames 20 --json results.jsonl

Per phantom size: the median seconds of :meth:`cortexwarp.output.RunWriter.write_frame`
(the frame's datasets appended to ``frames.h5``, flushed and forced to the disk with
``fsync``, then its commit marker ``frames_committed`` written and forced to the disk in
turn, and its line of ``measures.csv``), with the default scene's measures of the
phantom's initial state; snapshots left out (``formats = []``), since they do not change
with the marker. The folder is a temporary one on the file system of ``--dir`` (default
the system's temporary folder): the time depends on that disk. The writing is the host's
alone, so the device does not matter: the measures are computed once, on the CPU.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import warp as wp

import cortexwarp as cw
from cortexwarp.output import RunWriter
from step import emit  # benchmarks/step.py, beside this script


def measure(subdivisions: int, frames: int, folder: Path) -> dict:
    scene = cw.Scene(mesh={"phantom": {"subdivisions": subdivisions}}, output={"formats": []})
    sim = cw.Simulation(scene, device="cpu")
    positions, measures = sim.positions(), sim.measures(per_vertex=True)
    writer = RunWriter(
        folder / f"run-{subdivisions}", faces=sim.faces, scene_toml=scene.to_toml(), scene=scene.to_dict(),
        frames=frames, mesh_every=frames + 1, formats=(), device="cpu", device_name=sim.device_name,
    )
    times = []
    for frame in range(frames + 1):
        started = time.perf_counter()
        writer.write_frame(step=frame, time=float(frame), positions=positions, measures=measures)
        if frame:  # frame 0 creates the datasets
            times.append(time.perf_counter() - started)
    writer.close("completed")
    nv = len(positions)
    frame_bytes = nv * (12 + 4 * sum(1 for v in measures.values() if getattr(v, "ndim", 0))) + 8 * len(measures)
    return {
        "benchmark": "frame_write",
        "host": platform.node(),
        "date": time.strftime("%Y-%m-%d"),
        "warp": wp.__version__,
        "triangles": len(sim.faces),
        "vertices": nv,
        "frame_bytes": frame_bytes,
        "frames": frames,
        "write_frame_s": round(statistics.median(times), 6),
        "write_frame_max_s": round(max(times), 6),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="2,7", help="phantom subdivision levels (2: 320 triangles, 7: 327,680)")
    parser.add_argument("--frames", type=int, default=20, help="timed frames (default 20)")
    parser.add_argument("--dir", default=None, help="folder on the disk to write to (default: the temporary folder)")
    parser.add_argument("--json", default=None, help="append JSON lines to this file instead of stdout")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    with tempfile.TemporaryDirectory(prefix="cortexwarp-frame-write-", dir=args.dir) as tmp:
        for size in (int(s) for s in args.sizes.split(",")):
            row = measure(size, args.frames, Path(tmp))
            emit(row, args.json)
            print(
                f"{row['triangles']} triangles ({row['frame_bytes'] / 1e6:.2f} MB a frame): write_frame "
                f"{1e3 * row['write_frame_s']:.2f} ms median, {1e3 * row['write_frame_max_s']:.2f} ms at most",
                file=sys.stderr,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
