"""Time a whole run of a scene, with its constraints and without them: what a researcher's run costs.

    python benchmarks/run.py                                   # scenes/phantom-skull.toml on every device present
    python benchmarks/run.py --sizes 5,8 --devices cuda:0 --json results.jsonl
    python benchmarks/run.py --until 200 --devices cpu        # the first 200 time units only
    python benchmarks/run.py -o self_intersection.thickness=0.2   # a scene key overridden, as with -o of the run command

The scene's frames are stepped as ``python -m cortexwarp`` steps them (one
captured graph of ``steps_per_frame`` steps a frame), without the measures
and files, and each
frame is timed to its end. The run is timed twice: as the scene is
(``constrained``) and with its ``[skull]`` and ``[self_intersection]``
sections removed (``unconstrained``). :mod:`step <benchmarks.step>` times a
step in one state; this times the states a run goes through, from a free
surface to one pressed against its skull and itself.

``--sizes`` replaces the scene's phantom by the same phantom at other
subdivision levels, grown by the same factor (the carrying capacity, an area
per triangle, scaled with the triangles' area) over the same model time (dt
capped at ``STABLE_MARGIN`` of the stability limit, as in ``step.py``, and
the frames lengthened to match). Per row: the mean microseconds per step over
the run, the same for each tenth of it (``us_per_step_by_tenth``) and for
the first frame alone (``first_frame_us_per_step``: its graph capture left
out, the first launches of the graph and its kernels kept), and per
step the self-intersection statistics of ``step.py`` (list builds, tests of
the list, fallbacks). The table at the end gives the constrained run over the
unconstrained one.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

import cortexwarp as cw
from cortexwarp.device import available_devices
from step import COUNTERS, STABLE_MARGIN, emit  # benchmarks/step.py, beside this script

DEFAULT_SCENE = Path(__file__).resolve().parent.parent / "scenes" / "phantom-skull.toml"


def sized_scene(path: Path, subdivisions: int | None, until: float | None, overrides: list[str]) -> cw.Scene:
    """The scene of ``path`` with ``overrides`` (``KEY=VALUE`` strings), at another phantom
    subdivision level (grown by the same factor) and cut at model time ``until`` if given."""
    scene = cw.load_scene(path, overrides=overrides)
    overrides = {}
    if subdivisions is not None:
        if not isinstance(scene.mesh, cw.scene.MeshParams) or scene.mesh.source != "phantom":
            raise SystemExit(f"{path}: --sizes needs a scene on the built-in phantom (mesh.source = \"phantom\")")
        area_ratio = 4.0 ** (scene.mesh.phantom.subdivisions - subdivisions)
        overrides["mesh.phantom.subdivisions"] = subdivisions
        overrides["model.carrying_capacity"] = scene.model.carrying_capacity * area_ratio
    if until is not None:
        overrides["solver.frames"] = max(1, int(np.ceil(until / (scene.solver.dt * scene.solver.steps_per_frame))))
    return scene.with_overrides(overrides) if overrides else scene


def stable(scene: cw.Scene, device: str) -> cw.Simulation:
    """The scene's simulation, its dt capped at STABLE_MARGIN of the stability limit and its frames
    lengthened to cover the same model time."""
    sim = cw.Simulation(scene, device=device)
    if sim.dt <= STABLE_MARGIN * sim.stable_dt:
        return sim
    dt = STABLE_MARGIN * sim.stable_dt
    solver = scene.solver
    frames = int(np.ceil(solver.frames * solver.dt / dt))
    return cw.Simulation(scene.with_overrides({"solver.dt": dt, "solver.frames": frames}), device=device)


def time_run(sim: cw.Simulation) -> dict:
    """Step every frame of ``sim``'s scene, timing each; the run's timings and statistics."""
    device = sim.device
    solver = sim.scene.solver
    si = sim.constraints.self_intersection.correction if sim.constraints and sim.constraints.self_intersection else None
    compile_before = sim.compile_time
    times = []
    for _ in range(solver.frames):
        t = time.perf_counter()
        sim.step(solver.steps_per_frame)
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t)
    times[0] -= sim.compile_time - compile_before  # the first frame's graph capture
    steps = solver.frames * solver.steps_per_frame
    tenths = [float(np.sum(part)) / (len(part) * solver.steps_per_frame) * 1e6 for part in np.array_split(times, 10) if len(part)]
    result = {
        "steps": steps,
        "run_s": float(np.sum(times)),
        "us_per_step": float(np.sum(times)) / steps * 1e6,
        "us_per_step_by_tenth": tenths,
        "first_frame_us_per_step": times[0] / solver.steps_per_frame * 1e6,  # first launches included
        "graph_capture_s": sim.compile_time - compile_before,
    }
    for name in COUNTERS:
        result[f"{name}_per_step"] = int(getattr(si, name).numpy()[0]) / steps if si else None
    if sim.constraints is not None:
        result["constrained_vertices_last_frame"] = int(sim.constraints.constrained.numpy().sum())
    return result


def measure(path: Path, subdivisions: int | None, device: str, until: float | None, overrides: list[str]) -> list[dict]:
    scene = sized_scene(path, subdivisions, until, overrides)
    rows = []
    for variant in ("unconstrained", "constrained"):
        run_scene = scene if variant == "constrained" else cw.Scene(path=scene.path, mesh=scene.mesh, model=scene.model, solver=scene.solver)
        sim = stable(run_scene, device)
        rows.append({
            "benchmark": "run",
            "scene": str(path),
            "overrides": overrides,
            "variant": variant,
            "constraints": list(sim.constraints.names()) if sim.constraints else [],
            "device": device,
            "device_name": sim.device_name,
            "triangles": sim.model.num_triangles,
            "dt": sim.dt,
            "frames": sim.scene.solver.frames,
            "steps_per_frame": sim.scene.solver.steps_per_frame,
            "model_time": sim.dt * sim.scene.solver.frames * sim.scene.solver.steps_per_frame,
            **time_run(sim),
            "compile_s": sim.compile_time,
            "date": time.strftime("%Y-%m-%d"),
            "warp": wp.__version__,
            "host": platform.node(),
        })
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", nargs="?", default=str(DEFAULT_SCENE), help="scene file (default: scenes/phantom-skull.toml)")
    parser.add_argument("--sizes", default=None, help="phantom subdivision levels (5: 20k, 8: 1.3M triangles; default: the scene's mesh)")
    parser.add_argument("--devices", default=None, help="comma-separated Warp devices (default: every device present)")
    parser.add_argument("--until", type=float, default=None, help="stop at this model time (default: the scene's whole run)")
    parser.add_argument("-o", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override a scene key (repeatable)")
    parser.add_argument("--json", default=None, help="append JSON lines to this file instead of stdout")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    devices = args.devices.split(",") if args.devices else available_devices()
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else [None]
    rows = []
    for device in devices:
        for size in sizes:
            try:
                measured = measure(Path(args.scene), size, device, args.until, args.overrides)
            except cw.SceneError as e:
                parser.error(str(e))
            for row in measured:
                rows.append(row)
                emit(row, args.json)
    print(f"\n{'device':28s} {'triangles':>10s} {'steps':>8s} {'free us/step':>13s} {'constrained':>12s} {'x free':>7s} "
          f"{'tests/step':>11s} {'fallbacks':>10s}", file=sys.stderr)
    for free, held in zip(rows[::2], rows[1::2]):
        print(
            f"{held['device'] + ' ' + held['device_name']:28.28s} {held['triangles']:10d} {held['steps']:8d} "
            f"{free['us_per_step']:13.2f} {held['us_per_step']:12.2f} {held['us_per_step'] / free['us_per_step']:7.2f} "
            f"{held['tests_per_step'] or 0:11.3f} {held['fallbacks_per_step'] or 0:10.4f}",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
