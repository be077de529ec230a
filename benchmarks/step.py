"""Time the simulation step: microseconds per step and nanoseconds per triangle-step.

For the phantom at several resolutions on every device present, with the
paper's parameters, in steady state (frames replayed as captured graphs), and
the compile time apart. Prints one JSON object per measurement (to stdout, or
appended to ``--json FILE``) and a table at the end.

    python benchmarks/step.py                        # 20k, 330k and 1.3M triangles on every device
    python benchmarks/step.py --sizes 5 --devices cpu

The bytes a step must move are counted from the arrays it reads and writes
(each read once, each written once); ``GB/s`` is that count over the measured
time, a lower bound on the traffic the step really causes.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import numpy as np
import warp as wp

import cortexwarp as cw


def compulsory_bytes(sim: cw.Simulation) -> int:
    """Bytes one step must move: every model array it reads, its input state read and output state written once."""
    terms = sim.solver.terms
    m = sim.model
    E, V, T = m.num_edges, m.num_vertices, m.num_triangles
    total = 0
    total += V * 4 * 3 + (len(m.vertex_triangles)) * 4  # CSR offsets, triangle lists
    total += V * 36 * 2  # x, v, a in and out
    total += T * 4  # rest areas read (vertex masses)
    if terms.elastic:
        total += E * 8 + len(m.vertex_edges) * 4 + E * 12 * 2  # edges, vertex lists, force written + read
        total += E * 4 * (2 if terms.rest_length_changes else 1)
    if terms.bending:
        total += E * 8 + len(m.vertex_flaps) * 4 + E * 12 * 2
        total += E * 4 * (2 if terms.bending_rest_length_changes else 1)
    if terms.growth:
        total += E * 12 + T * 4 * 3  # edge triangles and owners; m, k, rest area out
    return total


def measure(subdivisions: int, device: str, frames: int, steps_per_frame: int) -> dict:
    t0 = time.perf_counter()
    mesh = cw.make_phantom(subdivisions=subdivisions)
    scene = cw.Scene(mesh=mesh, solver={"steps_per_frame": steps_per_frame})
    sim = cw.Simulation(scene, device=device)
    setup = time.perf_counter() - t0
    compile_before = sim.compile_time
    sim.step(steps_per_frame)  # captures the frame graph
    wp.synchronize_device(device)
    times = []
    for _ in range(frames):
        t = time.perf_counter()
        sim.step(steps_per_frame)
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t)
    per_step = float(np.median(times)) / steps_per_frame
    nbytes = compulsory_bytes(sim)
    return {
        "benchmark": "step",
        "device": device,
        "device_name": sim.device_name,
        "triangles": mesh.num_triangles,
        "vertices": mesh.num_vertices,
        "edges": sim.model.num_edges,
        "terms": list(sim.terms),
        "steps_per_frame": steps_per_frame,
        "frames_timed": frames,
        "us_per_step": per_step * 1e6,
        "ns_per_triangle_step": per_step * 1e9 / mesh.num_triangles,
        "compulsory_bytes_per_step": nbytes,
        "gb_per_s": nbytes / per_step / 1e9,
        "compile_s": compile_before,
        "graph_capture_s": sim.compile_time - compile_before,
        "setup_s": setup,
        "spread": float(np.max(times) / np.min(times)),
        "date": time.strftime("%Y-%m-%d"),
        "warp": wp.__version__,
        "host": platform.node(),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="5,7,8", help="phantom subdivision levels (5: 20k, 7: 330k, 8: 1.3M triangles)")
    parser.add_argument("--devices", default=None, help="comma-separated Warp devices (default: every device present)")
    parser.add_argument("--frames", type=int, default=None, help="timed frames (default 20 on GPU, 3 on CPU)")
    parser.add_argument("--steps-per-frame", type=int, default=None, help="steps per graph (default 100 on GPU, 10 on CPU)")
    parser.add_argument("--json", default=None, help="append JSON lines to this file instead of stdout")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    devices = args.devices.split(",") if args.devices else ["cpu"] + [d.alias for d in wp.get_cuda_devices()]
    rows = []
    for device in devices:
        gpu = device.startswith("cuda")
        for size in (int(s) for s in args.sizes.split(",")):
            frames = args.frames or (20 if gpu else 3)
            spf = args.steps_per_frame or (100 if gpu else 10)
            row = measure(size, device, frames, spf)
            rows.append(row)
            line = json.dumps(row)
            if args.json:
                with open(args.json, "a") as f:
                    f.write(line + "\n")
            else:
                print(line, flush=True)
    print(f"\n{'device':28s} {'triangles':>10s} {'us/step':>10s} {'ns/tri-step':>12s} {'GB/s':>8s} {'compile s':>10s}", file=sys.stderr)
    for r in rows:
        print(
            f"{r['device'] + ' ' + r['device_name']:28.28s} {r['triangles']:10d} {r['us_per_step']:10.2f} "
            f"{r['ns_per_triangle_step']:12.4f} {r['gb_per_s']:8.1f} {r['compile_s']:10.2f}",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
