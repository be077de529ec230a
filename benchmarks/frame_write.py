"""Time writing one frame of a run folder: what ``frames.h5``'s commit marker costs a frame.

    python benchmarks/frame_write.py                           # 320, 20,480 and 327,680 triangles
    python benchmarks/frame_write.py --sizes 2,7 --frames 40 --step-s 0.03 --json results.jsonl

A frame is committed by forcing its rows to the disk (``fsync``), then raising the marker
``frames_committed`` and forcing it in turn (``docs/outputs.md``); the writer does this on a
thread of its own while the run steps the next frame. Per phantom size, three writers take
the same frames in turn, so that a busy machine slows each alike, and the median seconds of
:meth:`cortexwarp.output.RunWriter.write_frame` (what a run's loop waits for) is reported
for each:

- ``none_s``: the rows appended and flushed, nothing forced, no marker (a writer without
  the commit);
- ``inline_s``: the commit in the caller's thread, after the rows;
- ``thread_s``: the writer as it is, the commit on its thread.

Between two frames of a writer the script sleeps ``--step-s`` seconds (default 0.03: about
a frame of the 20,480-triangle phantom's run on an H100, steps, measures and files), the
device's steps that the commit's thread overlaps. The measures are the default scene's of
the phantom's initial state; snapshots are left out (``formats = []``): the marker does not
change them. The folder is a temporary one on the file system of ``--dir`` (default the
system's temporary folder): the times are that disk's. Writing is the host's alone, so the
device does not matter.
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
from cortexwarp import output
from cortexwarp.output import RunWriter
from step import emit  # benchmarks/step.py, beside this script


class _NoCommit(RunWriter):
    """The rows flushed, nothing forced to the disk, no marker raised."""

    def _start_commit(self, frames: int) -> None:
        pass


class _InlineCommit(RunWriter):
    """The commit in the caller's thread."""

    def _start_commit(self, frames: int) -> None:
        output._commit(self._h5, frames)


VARIANTS = {"none_s": _NoCommit, "inline_s": _InlineCommit, "thread_s": RunWriter}


def measure(subdivisions: int, frames: int, step_s: float, folder: Path) -> dict:
    scene = cw.Scene(mesh={"phantom": {"subdivisions": subdivisions}}, output={"formats": []})
    sim = cw.Simulation(scene, device="cpu")
    positions, measures = sim.positions(), sim.measures(per_vertex=True)
    writers = {
        name: kind(
            folder / f"{name}-{subdivisions}", faces=sim.faces, scene_toml=scene.to_toml(), scene=scene.to_dict(),
            frames=frames, mesh_every=frames + 1, formats=(), device="cpu", device_name=sim.device_name,
        )
        for name, kind in VARIANTS.items()
    }
    times = {name: [] for name in writers}
    for frame in range(frames + 1):
        for name, writer in writers.items():
            started = time.perf_counter()
            writer.write_frame(step=frame, time=float(frame), positions=positions, measures=measures)
            if frame:  # frame 0 creates the datasets
                times[name].append(time.perf_counter() - started)
            time.sleep(step_s)
    for writer in writers.values():
        writer.close("completed")
    nv = len(positions)
    per_vertex = sum(1 for v in measures.values() if getattr(v, "ndim", 0))
    return {
        "benchmark": "frame_write",
        "host": platform.node(),
        "date": time.strftime("%Y-%m-%d"),
        "warp": wp.__version__,
        "triangles": len(sim.faces),
        "vertices": nv,
        "frame_bytes": nv * (12 + 4 * per_vertex) + 8 * (len(measures) - per_vertex + 2),
        "frames": frames,
        "step_s": step_s,
        **{name: round(statistics.median(values), 6) for name, values in times.items()},
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="2,5,7", help="phantom subdivision levels (2: 320 triangles, 5: 20,480, 7: 327,680)")
    parser.add_argument("--frames", type=int, default=40, help="timed frames (default 40)")
    parser.add_argument("--step-s", type=float, default=0.03, help="seconds between two frames of a writer (default 0.03)")
    parser.add_argument("--dir", default=None, help="folder on the disk to write to (default: the temporary folder)")
    parser.add_argument("--json", default=None, help="append JSON lines to this file instead of stdout")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    with tempfile.TemporaryDirectory(prefix="cortexwarp-frame-write-", dir=args.dir) as tmp:
        for size in (int(s) for s in args.sizes.split(",")):
            row = measure(size, args.frames, args.step_s, Path(tmp))
            emit(row, args.json)
            print(
                f"{row['triangles']} triangles ({row['frame_bytes'] / 1e6:.2f} MB a frame): write_frame "
                f"{1e3 * row['none_s']:.2f} ms without the commit, {1e3 * row['inline_s']:.2f} ms with it in line, "
                f"{1e3 * row['thread_s']:.2f} ms with it on its thread",
                file=sys.stderr,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
