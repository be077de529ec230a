"""Time ``cortexwarp show``: a 200-frame movie of a 20,480-triangle run, rendered with the ray caster.

    python benchmarks/render.py                               # every device present, GIF and MP4 (if the video extra is in)
    python benchmarks/render.py --devices cuda:0 --json results.jsonl
    python benchmarks/render.py --devices cpu --formats gif --frames 50

The run folder is made first (untimed): the phantom at ``--subdivisions`` (5: 20,480
triangles) stepped ``--frames`` frames of 2 steps with a fast growth rate, so that
the surface moves; the CPU makes it whatever device renders. Then
:func:`cortexwarp.show.show` renders every frame at 640 x 480 (plus the colour bar) and
writes the file; the time is the whole call: reading the frames, building each frame's
BVH, casting the rays, the caption and colour bar, encoding. Per row: device, format,
triangles, frames, seconds and seconds per frame. One core: ``taskset -c 0``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import warp as wp

import cortexwarp as cw
from cortexwarp.device import available_devices
from cortexwarp.show import show
from step import emit  # benchmarks/step.py, beside this script


def make_run(folder: Path, subdivisions: int, frames: int) -> Path:
    """A run folder of ``frames`` frames of the phantom at ``subdivisions``, made on the CPU."""
    out = folder / f"run-{subdivisions}-{frames}"
    if not (out / "frames.h5").is_file():
        scene = cw.Scene(
            mesh={"phantom": {"subdivisions": subdivisions}},
            model={"growth_rate": 0.05},
            solver={"frames": frames, "steps_per_frame": 2},
            output={"formats": [], "checkpoint_every": 0},
        )
        cw.run(scene, out=out, device="cpu")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", default=None, help="comma-separated Warp devices (default: every device present)")
    parser.add_argument("--formats", default=None, help="comma-separated: gif, mp4 (default: both, mp4 if the video extra is in)")
    parser.add_argument("--frames", type=int, default=200, help="frames of the movie (default 200)")
    parser.add_argument("--subdivisions", type=int, default=5, help="phantom subdivisions (5: 20,480 triangles)")
    parser.add_argument("--json", default=None, help="append JSON lines to this file instead of stdout")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    devices = args.devices.split(",") if args.devices else available_devices()
    if args.formats:
        formats = args.formats.split(",")
    else:
        try:
            import imageio_ffmpeg  # noqa: F401

            formats = ["gif", "mp4"]
        except ImportError:
            formats = ["gif"]
    folder = Path(tempfile.mkdtemp(prefix="cortexwarp-render-"))
    run = make_run(folder, args.subdivisions, args.frames - 1)
    with cw.open_run(run) as r:
        triangles, frames = len(r.faces), len(r)
    for device in devices:
        show(run, folder / "warm.png", device=device)  # compile the ray caster's kernel first
        for kind in formats:
            started = time.perf_counter()
            show(run, folder / f"fold.{kind}", device=device)
            seconds = time.perf_counter() - started
            row = {
                "benchmark": "render",
                "device": device,
                "device_name": wp.get_device(device).name,
                "host": platform.node(),
        "date": time.strftime("%Y-%m-%d"),
        "warp": wp.__version__,
                "format": kind,
                "triangles": triangles,
                "frames": frames,
                "size": "640x480",
                "seconds": round(seconds, 3),
                "seconds_per_frame": round(seconds / frames, 4),
            }
            emit(row, args.json)
            print(f"{device} {kind}: {frames} frames of {triangles} triangles in {seconds:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
