"""Where a whole run's time goes, every measure and file included, as ``python -m cortexwarp`` runs it.

    python benchmarks/endtoend.py scenes/paper/skull-m0.002.toml --devices cuda:0 --json endtoend.jsonl
    python benchmarks/endtoend.py scenes/paper/skull-m0.002.toml --devices cpu -o mesh.phantom.subdivisions=4

Each scene runs twice through :func:`cortexwarp.run` into a temporary folder:
once to compile its kernels and capture its graphs (Warp's kernel cache then
holds them), then timed. The timed run's parts are measured by wrapping the
functions that do them (each call is timed to its end; a part that reads the
device, as every one here does, waits for the steps before it):

- ``step_s``: :meth:`Simulation.begin_step` and :meth:`Simulation.end_step`, launching
  each frame's steps and waiting for them and their stability check (graph captures
  left out: they count as compile time). The run writes earlier frames between the
  two, so on a GPU ``write_s`` overlaps the steps and ``step_s`` is only the wait left;
- ``surface_measures_s``: area, mean |K| and mean |H| (the curvature kernel and
  the host sums) and the start of the gyrification index;
- ``convex_hull_s``: the gyrification index's convex hull (Qhull), which the run
  computes on a worker thread while the device steps the next frame (the
  main thread's wait for it, if any, is in ``other_s``);
- ``constraint_measures_s``: ``skull_violations``, ``self_intersections`` and
  the constraint counts (the BVH search on the written coordinates);
- ``write_s``: :meth:`RunWriter.write_frame` (``frames.h5``, ``measures.csv``,
  the mesh snapshots);
- ``figure_s``: the measures figure drawn when the run closes;
- ``other_s``: the rest of ``run_time`` (the model's setup, the positions' download, the loop).

``run_time_s`` and ``compile_time_s`` are those the run reports (``run.json``);
``wall_s`` is the timed run's whole wall time. One JSON line per scene and device.
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import sys
import tempfile
import time
from pathlib import Path

import warp as wp

import cortexwarp as cw
from cortexwarp.device import available_devices
from cortexwarp import constraints, figures, measure, output, simulation
from step import emit  # benchmarks/step.py, beside this script

PARTS = (
    ("step_s", simulation.Simulation, "begin_step"),
    ("step_s", simulation.Simulation, "end_step"),
    ("constraint_measures_s", constraints.Constraints, "measures"),
    ("surface_measures_s", measure.MeasureEvaluator, "__call__"),
    ("convex_hull_s", measure, "convex_hull_area"),
    ("write_s", output.RunWriter, "write_frame"),
    ("figure_s", figures, "measures_figure"),
)
"""Each part's seconds and the functions that do it: (part, owner, attribute)."""


@contextlib.contextmanager
def timed_parts(totals: dict[str, float]):
    """Wrap the functions of PARTS so that each call adds its seconds to ``totals``."""
    originals = [(owner, attr, getattr(owner, attr)) for _, owner, attr in PARTS]

    def wrap(name, function):
        def timed(*args, **kwargs):
            owner = args[0] if args else None
            compiled = getattr(owner, "compile_time", 0.0)  # a Simulation's graph captures count as compile time
            started = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                totals[name] += time.perf_counter() - started - (getattr(owner, "compile_time", 0.0) - compiled)

        return timed

    try:
        for (name, _, _), (owner, attr, function) in zip(PARTS, originals):
            totals[name] = 0.0
            setattr(owner, attr, wrap(name, function))
        yield totals
    finally:
        for owner, attr, function in originals:
            setattr(owner, attr, function)


def measure_run(path: Path, device: str, overrides: list[str]) -> dict:
    """One scene's timed run on ``device`` (after an untimed one that compiles), as a JSON row."""
    scene = cw.load_scene(path, overrides=overrides)
    with tempfile.TemporaryDirectory() as folder:
        cw.run(scene, out=Path(folder) / "warm", device=device)
        totals: dict[str, float] = {}
        started = time.perf_counter()
        with timed_parts(totals):
            result = cw.run(scene, out=Path(folder) / "timed", device=device)
        wall = time.perf_counter() - started
    counted = sum(v for k, v in totals.items() if k not in ("figure_s", "convex_hull_s"))  # the hull runs beside
    mesh = scene.build_mesh()
    return {
        "benchmark": "endtoend",
        "scene": str(path),
        "overrides": overrides,
        "device": device,
        "device_name": wp.get_device(device).name,
        "triangles": int(len(mesh.faces)),
        "frames": result.frames_written,
        "steps": result.steps,
        "run_time_s": result.run_time,
        "compile_time_s": result.compile_time,
        "wall_s": wall,
        **totals,
        "other_s": result.run_time - counted,
        "date": time.strftime("%Y-%m-%d"),
        "warp": wp.__version__,
        "host": platform.node(),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="+", help="scene files")
    parser.add_argument("--devices", default=None, help="comma-separated Warp devices (default: every device present)")
    parser.add_argument("-o", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override a scene key (repeatable)")
    parser.add_argument("--json", default=None, help="append JSON lines to this file instead of stdout")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    devices = args.devices.split(",") if args.devices else available_devices()
    rows = []
    for device in devices:
        for scene in args.scenes:
            try:
                row = measure_run(Path(scene), device, args.overrides)
            except cw.SceneError as e:
                parser.error(str(e))
            rows.append(row)
            emit(row, args.json)
    names = ["run_time_s", "compile_time_s", *dict.fromkeys(name for name, _, _ in PARTS), "other_s"]
    print("\n" + " ".join(f"{n[:-2]:>12s}" for n in ["device_s", *names]), file=sys.stderr)
    for row in rows:
        print(f"{row['device']:>12s} " + " ".join(f"{row[n]:12.3f}" for n in names), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
