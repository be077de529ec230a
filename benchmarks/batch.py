"""Time batches of worlds: B phantoms stepped in the same launches (``cw.Batch``).

For B worlds of the 20,480-triangle phantom (subdivision level 5), each its
own seed of the phantom's shape variation, with the paper's parameters, in
steady state (frames replayed as one captured graph, the monitor off), on
every device present. Per batch: microseconds per batched step, aggregated
nanoseconds per triangle-step (the step over B times the triangles of a
world), throughput against B = 1 (B runs' steps per second over one run's),
the bytes of device memory per triangle the batch holds (model, states,
scratch, the worlds' own models for their measures and monitor), and the
milliseconds of one frame's stability check of all B worlds. One JSON object
per measurement (to stdout, or appended to ``--json FILE``), a table at the end.

    python benchmarks/batch.py --json batch.jsonl                   # B = 1, 16, 64, 256, 1024 on GPUs, 1, 4 on the CPU
    python benchmarks/batch.py --devices cpu --worlds 1,2,4 --json batch-cpu.jsonl
    python benchmarks/batch.py --variants none,ellipsoid --json batch.jsonl   # each world in its own skull too
    python benchmarks/batch.py --variants none,ellipsoid+self --worlds 1,16,64,256 --json batch.jsonl  # and self-intersection
    python benchmarks/batch.py --variants ellipsoid+self-contact --worlds 1,256 --json batch.jsonl  # pressed into contact
    python benchmarks/batch.py --variants phantom,phantom-skull --worlds 256 --devices cuda:0 --json batch.jsonl  # whole runs
    python benchmarks/batch.py --integrator newmark-implicit --json batch.jsonl  # implicit worlds (no skull)

Meshes: ``--seeds N`` distinct phantoms are built (each takes about a second
on the host) and world w has seed ``w % N``; worlds with equal seeds are
still separate worlds with their own state.
"""

from __future__ import annotations

import argparse
import gc
import platform
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

import cortexwarp as cw
from step import CONTACT_WARMUP, COUNTERS, emit, fast_growth, skull_sections  # benchmarks/step.py, beside this script


VARIANTS = ("none", "ellipsoid", "ellipsoid+self", "ellipsoid+self-contact", "phantom", "phantom-skull")
"""``none``: unconstrained worlds; ``ellipsoid``: each world in its own ellipsoid skull around an
inner forbidden ellipsoid, as ``benchmarks/step.py`` builds them (the mesh shrunk to fit where
it must, ``skull.fit = "shrink"``); ``ellipsoid+self``: that skull and each world's own
``[self_intersection]`` rule; ``ellipsoid+self-contact``: the same, grown fast into the skull and
into itself for ``CONTACT_WARMUP`` time units first (untimed), as ``benchmarks/step.py``'s
``+self-contact``. ``phantom`` and ``phantom-skull``: whole runs of ``scenes/phantom.toml`` and
``scenes/phantom-skull.toml`` (skull and self-intersection), world w with ``mesh.phantom.seed =
w % N``, every frame after the first two (the graph's capture and first replay) timed (``--frames``: that many),
at the scene's ``steps_per_frame``: what a run of the scene costs, from the free surface to the
folded one pressed into its skull and into itself."""
SCENE_VARIANTS = {"phantom": "phantom.toml", "phantom-skull": "phantom-skull.toml"}
SCENES = Path(__file__).resolve().parent.parent / "scenes"


def measure(
    meshes: list, worlds: int, device: str, frames: int | None, steps_per_frame: int, variant: str = "none",
    integrator: str = "newmark-explicit", subdivisions: int = 5,
) -> dict:
    t0 = time.perf_counter()
    if variant in SCENE_VARIANTS:
        overrides = {"mesh.phantom.subdivisions": subdivisions, "solver.integrator": integrator}
        if variant == "phantom-skull":
            overrides["skull.fit"] = "shrink"  # another seed's lobes may reach past the scene's ellipsoid
        scenes = [
            cw.load_scene(SCENES / SCENE_VARIANTS[variant], overrides={**overrides, "mesh.phantom.seed": w % len(meshes)})
            for w in range(worlds)
        ]
        steps_per_frame = int(scenes[0].solver.steps_per_frame)
        frames = frames or int(scenes[0].solver.frames) - 2
    else:
        sections = [skull_sections(variant, mesh, Path(".")) for mesh in meshes]
        for section in sections:
            if "skull" in section:
                section["skull"]["fit"] = "shrink"  # the fetal phantom's lobes may reach past the ellipsoid
        contact = variant.endswith("-contact")
        scenes = [
            cw.Scene(
                mesh=meshes[w % len(meshes)], model=fast_growth(meshes[w % len(meshes)]) if contact else {},
                solver={"steps_per_frame": steps_per_frame, "integrator": integrator}, **sections[w % len(meshes)],
            )
            for w in range(worlds)
        ]
    batch = cw.Batch(scenes, device=device)
    setup = time.perf_counter() - t0
    compile_before = batch.compile_time
    batch.step(steps_per_frame, check=False)  # captures the frame graph
    batch.step(steps_per_frame, check=False)  # its first replay, which pays one-time costs (50 ms on a CPU)
    if variant.endswith("-contact"):
        for _ in range(int(np.ceil(CONTACT_WARMUP / (batch.dt[0] * steps_per_frame)))):
            batch.step(steps_per_frame, check=False)
    wp.synchronize_device(device)
    rules = batch.constraints.self_intersection if batch.constraints is not None else None
    si = rules.correction if rules is not None else None
    before = {name: getattr(si, name).numpy().copy() for name in COUNTERS} if si else {}
    times = []
    for _ in range(frames):
        t = time.perf_counter()
        batch.step(steps_per_frame, check=False)
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t)
    stats = batch.solver.world_stats()  # implicit: each world's iterations over every step so far
    steps = sum(st.get("steps", 0) for st in stats)
    per_world_step = {  # the self-intersection statistics of the timed steps, over every world
        f"{name}_per_world_step": float((getattr(si, name).numpy() - before[name]).sum()) / (worlds * frames * steps_per_frame)
        for name in COUNTERS
    } if si else {}
    listed = int(si.listed.numpy()[0]) / batch.model.num_triangles if si else None
    t = time.perf_counter()
    batch.step(0, check=True)  # the monitor of every world alone (and the copy of the state it keeps)
    checked = time.perf_counter() - t
    per_step = float(np.mean(times) if variant in SCENE_VARIANTS else np.median(times)) / steps_per_frame
    triangles = batch.model.num_triangles
    assert all(s == "running" for s in batch.status()), batch.status()
    row = {
        "benchmark": "batch",
        "variant": variant,
        "integrator": integrator,
        "device": device,
        "device_name": batch.device_name,
        "worlds": worlds,
        "triangles_per_world": triangles // worlds,
        "triangles": triangles,
        "distinct_meshes": min(len(meshes), worlds),
        "terms": list(batch.solver.terms.names()),
        "dt": batch.dt[0],
        "steps_per_frame": steps_per_frame,
        "frames_timed": frames,
        **per_world_step,
        "listed_per_triangle": listed,
        "us_per_batched_step": per_step * 1e6,
        "ns_per_triangle_step": per_step * 1e9 / triangles,
        "device_bytes_per_triangle": batch.device_bytes / triangles,
        "check_ms_per_frame": checked * 1e3,
        "cg_iterations_per_world_step": sum(st["cg_iterations"] for st in stats) / steps if steps else None,
        "compile_s": compile_before,
        "graph_capture_s": batch.compile_time - compile_before,
        "setup_s": setup,
        "spread": float(np.max(times) / np.min(times)),
        "date": time.strftime("%Y-%m-%d"),
        "warp": wp.__version__,
        "host": platform.node(),
    }
    del batch, scenes
    gc.collect()  # the next batch size starts with this one's device memory free
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", default=None, help="batch sizes B (default 1,16,64,256,1024 on GPUs, 1,4 on the CPU)")
    parser.add_argument("--subdivisions", type=int, default=5, help="phantom subdivision level (5: 20,480 triangles)")
    parser.add_argument("--seeds", type=int, default=16, help="distinct phantom seeds; world w has seed w %% N")
    parser.add_argument("--devices", default=None, help="comma-separated Warp devices (default: every device present)")
    parser.add_argument("--frames", type=int, default=None, help="timed frames (default 10 on GPU, 2 on CPU)")
    parser.add_argument("--steps-per-frame", type=int, default=None, help="steps per graph (default 100 on GPU, 5 on CPU)")
    parser.add_argument("--json", default=None, help="append JSON lines to this file instead of stdout")
    parser.add_argument("--variants", default="none", help=f"comma-separated: {', '.join(VARIANTS)}")
    parser.add_argument("--integrator", default="newmark-explicit", choices=("newmark-explicit", "newmark-implicit"))
    args = parser.parse_args(argv)
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; valid: {', '.join(VARIANTS)}")
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    devices = args.devices.split(",") if args.devices else ["cpu"] + [d.alias for d in wp.get_cuda_devices()]
    meshes = [cw.make_phantom(subdivisions=args.subdivisions, seed=s) for s in range(args.seeds)]
    rows = []
    for device in devices:
        gpu = device.startswith("cuda")
        sizes = args.worlds or ("1,16,64,256,1024" if gpu else "1,4")
        frames = args.frames or (10 if gpu else 2)
        spf = args.steps_per_frame or (100 if gpu else 5)
        for variant in variants:
            single = None  # us per step of B = 1 on this device, once measured
            for worlds in (int(b) for b in sizes.split(",")):
                timed = args.frames if variant in SCENE_VARIANTS else frames  # a whole run unless --frames
                row = measure(meshes, worlds, device, timed, spf, variant, args.integrator, args.subdivisions)
                if worlds == 1:
                    single = row["us_per_batched_step"]
                row["throughput_vs_1"] = worlds * single / row["us_per_batched_step"] if single else None
                rows.append(row)
                emit(row, args.json)
    print(
        f"\n{'device':28s} {'variant':10s} {'B':>5s} {'triangles':>10s} {'us/step':>10s} {'ns/tri-step':>12s} {'x B=1':>8s} "
        f"{'bytes/tri':>10s} {'check ms':>9s} {'setup s':>8s}",
        file=sys.stderr,
    )
    for r in rows:
        throughput = r["throughput_vs_1"] if r["throughput_vs_1"] is not None else float("nan")
        print(
            f"{r['device'] + ' ' + r['device_name']:28.28s} {r['variant']:10s} {r['worlds']:5d} {r['triangles']:10d} {r['us_per_batched_step']:10.2f} "
            f"{r['ns_per_triangle_step']:12.4f} {throughput:8.2f} {r['device_bytes_per_triangle']:10.1f} "
            f"{r['check_ms_per_frame']:9.2f} {r['setup_s']:8.1f}",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
