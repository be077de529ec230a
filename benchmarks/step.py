"""Time the simulation step: microseconds per step and nanoseconds per triangle-step.

For the phantom at several resolutions on every device present, with the
paper's parameters (dt capped by ``STABLE_MARGIN``), in steady state (frames
replayed as captured graphs), and the compile time apart. Prints one JSON
object per measurement (to stdout, or appended to ``--json FILE``) and a
table at the end.

    python benchmarks/step.py                        # 20k, 330k and 1.3M triangles on every device
    python benchmarks/step.py --sizes 5 --devices cpu
    python benchmarks/step.py --variants none,ellipsoid,mask,ellipsoid+self   # constrained steps

Variants (``--variants``, default ``none``): ``none`` is the unconstrained
step; ``ellipsoid`` adds the phantom's ellipsoid skull with an inner forbidden
ellipsoid, as in ``scenes/phantom-skull.toml``; ``mask`` the same region as a
voxel mask of 1 mm voxels (the route MRI segmentations take); ``+self`` adds
self-intersection as a run has it (the pair list rebuilt when a vertex has
moved far enough; ``builds_per_step`` says how often), ``+self-every``
rebuilds the list every step (the worst case), ``+self-contact`` grows the
surface fast into the skull for ``CONTACT_WARMUP`` time units first (untimed;
its area saturates at 10 times the initial one well before), so that it is
pressed against the skull and against itself, the same state at every size (``listed_per_triangle``
says how crowded the list is), and ``+thick`` adds a thickness of 0.2 mm.
``tests_per_step`` counts the tests of the list (one a step, one more per
correction pass) and ``fallbacks_per_step`` the steps that ended with every
moved vertex put back.
For self-intersection the split is measured too: the list's build (triangle
boxes, BVH refit, the BVH queries and distance tests), a step's first
test (every listed pair), a correction pass with nothing to do
(``idle_pass_us``) and a conditional graph node whose body does not run
(``conditional_node_us``), each timed alone as a captured graph of repeats;
and, over 20 more steps, where the time goes (:func:`work_profile`): the
correction passes' work per step (``work_per_step``: tests, pairs scanned
and tested, exact tests, distances, hits, each also by pass),
``loop_iterations_per_step`` and, on a GPU, each kernel's launches and GPU
time per step (``kernel_launches_per_step``, ``kernel_us_per_step``).

The bytes a step must move are counted from the arrays it reads and writes
(each read once, each written once); ``GB/s`` is that count over the measured
time, a lower bound on the traffic the step really causes.
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

import cortexwarp as cw
from cortexwarp.device import available_devices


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


VARIANTS = (
    "none", "ellipsoid", "mask", "ellipsoid+self", "ellipsoid+self-every", "ellipsoid+self-contact", "mask+self", "ellipsoid+thick",
)
COUNTERS = ("builds", "tests", "fallbacks")
"""The self-intersection correction's statistics (``IntersectionCorrection`` attributes) reported per step."""
CONTACT_WARMUP = 50.0
"""Model time [time units] of fast growth before ``+self-contact`` is timed: 10 frames of 100
steps at the paper's dt of 0.05, and as long in model time at a finer mesh's smaller dt."""
STABLE_MARGIN = 0.5
"""The step is the scene's dt (the paper's 0.05), or this fraction of the estimated stability
limit where that is smaller: finer phantoms are stiffer (the limit is 0.23 at 20k triangles,
0.028 at 330k, 0.010 at 1.3M), and an unstable run would time the arithmetic of an exploding
surface."""


def fast_growth(mesh: cw.TriangleMesh) -> dict:
    """The ``[model]`` of ``+self-contact``, as tests/test_skull.py's fast growth: 100 x the
    paper's rate, toward 10 x the mean triangle area."""
    p = mesh.vertices[mesh.faces]
    mean_area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).mean()
    return {"growth_rate": 0.2, "carrying_capacity": 10.0 * mean_area}


def skull_sections(variant: str, mesh: cw.TriangleMesh, folder: Path) -> dict:
    """The scene sections of a benchmark variant for the phantom ``mesh``."""
    sections = {}
    centre = mesh.vertices.mean(axis=0)
    reach = np.abs(mesh.vertices - centre).max(axis=0)
    outer, inner = 1.12 * reach, 0.35 * reach
    if variant.startswith("ellipsoid"):
        sections["skull"] = {
            "ellipsoid": {"center": list(centre), "radii": list(outer)},
            "inner_ellipsoid": {"center": list(centre), "radii": list(inner)},
        }
    elif variant.startswith("mask"):
        shape = np.ceil(2.3 * outer).astype(int)
        affine = np.eye(4)
        affine[:3, 3] = centre - (shape - 1) / 2.0
        index = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
        q = index @ affine[:3, :3].T + affine[:3, 3] - centre
        forbidden = (np.sum((q / outer) ** 2, axis=-1) > 1.0) | (np.sum((q / inner) ** 2, axis=-1) < 1.0)
        path = folder / f"mask-{len(mesh.faces)}.npz"
        np.savez(path, mask=forbidden, affine=affine)
        sections["skull"] = {"mask": str(path)}
    if variant.endswith(("+self", "+self-every", "+self-contact")):
        sections["self_intersection"] = {}
    elif variant.endswith("+thick"):
        sections["self_intersection"] = {"thickness": 0.2}
    return sections


def _graph_seconds(device: str, body, repeats: int = 50) -> float:
    """Seconds per call of ``body`` (launches only), replayed as one captured graph of ``repeats`` calls."""
    wp.capture_begin(device=device)
    try:
        for _ in range(repeats):
            body()
    finally:
        graph = wp.capture_end(device=device)
    wp.capture_launch(graph)
    wp.synchronize_device(device)
    t = time.perf_counter()
    wp.capture_launch(graph)
    wp.synchronize_device(device)
    return (time.perf_counter() - t) / repeats


def self_intersection_split(sim: cw.Simulation) -> dict:
    """Microseconds of one build of the pair list, of one test of the listed pairs, of a correction
    pass with nothing to do (a launch of the loop's last passes) and of a conditional graph node
    whose body does not run (the rebuild's and the loop's cost in a step that needs neither), at
    the current state."""
    si = sim.constraints.self_intersection.correction
    state, d = sim.device_state, sim.device
    off = wp.zeros(1, dtype=wp.int32, device=d)

    def build():  # the list stale, as a step that must rebuild it finds it
        si.invalidate()
        si._build_list(state.x, state.x)

    def test():  # a step's first test (every listed pair), at the start of a step: nothing in contact
        si._pass(state.x, state.x, state.v, sim.constraints.constrained, sim.constraints.moved, si.FIRST_TEST)

    def idle_pass():  # the ring's slot 1 is empty after a first test
        si._pass(state.x, state.x, state.v, sim.constraints.constrained, sim.constraints.moved, si.LOOP_PASSES[1])

    def conditional_node():
        wp.capture_if(off, build)

    build()
    split = {"build_us": _graph_seconds(d, build) * 1e6, "test_us": _graph_seconds(d, test) * 1e6}
    split["idle_pass_us"] = _graph_seconds(d, idle_pass) * 1e6
    split["conditional_node_us"] = _graph_seconds(d, conditional_node) * 1e6
    si.again.zero_()
    return split


PROFILED_STEPS = 20
"""Steps that :func:`work_profile` counts (and, on a GPU, times kernel by kernel)."""


def work_profile(sim: cw.Simulation, steps: int = PROFILED_STEPS) -> dict:
    """Where a constrained step's time goes, per step over ``steps`` more steps from the current
    state (run after the timing: it advances the state).

    ``work_per_step``: the correction passes' work (``IntersectionCorrection.count_work``: tests,
    pairs scanned and tested, exact tests, distances, hits, by pass), and
    ``loop_iterations_per_step``, iterations of the correction loop's conditional node (three
    passes each). On a GPU, ``kernel_launches_per_step`` and ``kernel_us_per_step``, by kernel:
    the launches and their GPU time, from plain launches timed by Warp (a graph's kernels are
    not seen one by one; Warp's own kernels, the BVH refit's, are listed as builtin), so the
    difference between their sum and ``us_per_step`` is what the graph's launches and
    conditional nodes cost."""
    si = sim.constraints.self_intersection.correction
    use_graph = sim._use_graph
    sim._use_graph = False  # plain launches: each kernel seen and timed on its own
    try:
        si.count_work(True)
        sim.step(steps)
        work = si.work_counts()
        si.count_work(False)
        out = {"work_per_step": {k: (v / steps if isinstance(v, int) else [c / steps for c in v]) for k, v in work.items()}}
        out["loop_iterations_per_step"] = (work["passes"] + work["idle_passes"] + work["fallback_passes"] - steps) / 3 / steps
        if wp.get_device(sim.device).is_cuda:
            try:
                wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN)
                sim.step(steps)
                results = wp.timing_end()
            except Exception as error:  # the profile is extra: keep the row's other figures
                out["kernel_timing_error"] = repr(error)
                results = []
            launches, us = {}, {}
            for r in results:
                launches[r.name] = launches.get(r.name, 0) + 1 / steps
                us[r.name] = us.get(r.name, 0.0) + r.elapsed * 1e3 / steps
            out["kernel_launches_per_step"] = launches
            out["kernel_us_per_step"] = us
    finally:
        sim._use_graph = use_graph
    return out


def measure(subdivisions: int, device: str, frames: int, steps_per_frame: int, variant: str = "none", folder: Path = Path(".")) -> dict:
    t0 = time.perf_counter()
    mesh = cw.make_phantom(subdivisions=subdivisions, shape="ellipsoid")
    model = fast_growth(mesh) if variant.endswith("-contact") else {}
    sections = skull_sections(variant, mesh, folder)
    scene = cw.Scene(mesh=mesh, model=model, solver={"steps_per_frame": steps_per_frame}, **sections)
    sim = cw.Simulation(scene, device=device)
    if sim.dt > STABLE_MARGIN * sim.stable_dt:  # finer meshes are stiffer: keep the step stable
        dt = STABLE_MARGIN * sim.stable_dt
        scene = cw.Scene(mesh=mesh, model=model, solver={"steps_per_frame": steps_per_frame, "dt": dt}, **sections)
        sim = cw.Simulation(scene, device=device)
    si = sim.constraints.self_intersection.correction if sim.constraints and sim.constraints.self_intersection else None
    if variant.endswith("-every"):
        si.rebuild_every_step = True
    setup = time.perf_counter() - t0
    compile_before = sim.compile_time
    sim.step(steps_per_frame)  # captures the frame graph
    warmup_frames = int(np.ceil(CONTACT_WARMUP / (sim.dt * steps_per_frame))) if variant.endswith("-contact") else 0
    for _ in range(warmup_frames):
        sim.step(steps_per_frame)
    wp.synchronize_device(device)
    before = {name: int(getattr(si, name).numpy()[0]) for name in COUNTERS} if si else {}
    times = []
    for _ in range(frames):
        t = time.perf_counter()
        sim.step(steps_per_frame)
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t)
    per_step_counts = {
        f"{name}_per_step": (int(getattr(si, name).numpy()[0]) - before[name]) / (steps_per_frame * frames) if si else None
        for name in COUNTERS
    }
    listed = int(si.listed.numpy()[0]) / mesh.num_triangles if si else None
    per_step = float(np.median(times)) / steps_per_frame
    nbytes = compulsory_bytes(sim)
    split = self_intersection_split(sim) if si else {}
    profile = work_profile(sim) if si else {}
    return {
        "benchmark": "step",
        "variant": variant,
        **per_step_counts,
        "listed_per_triangle": listed,
        **split,
        **profile,
        "device": device,
        "device_name": sim.device_name,
        "triangles": mesh.num_triangles,
        "vertices": mesh.num_vertices,
        "edges": sim.model.num_edges,
        "terms": list(sim.terms),
        "dt": sim.dt,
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


@functools.cache
def commit() -> str | None:
    """The short commit of the checkout the benchmarks run from (None outside a git checkout)."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parent,
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def emit(row: dict, path: str | None) -> None:
    """Write a result as one JSON line, with the checkout's :func:`commit`: appended to the file
    ``path``, or to stdout."""
    line = json.dumps({**row, "commit": commit()})
    if path:
        with open(path, "a") as f:
            f.write(line + "\n")
    else:
        print(line, flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="5,7,8", help="phantom subdivision levels (5: 20k, 7: 330k, 8: 1.3M triangles)")
    parser.add_argument("--devices", default=None, help="comma-separated Warp devices (default: every device present)")
    parser.add_argument("--frames", type=int, default=None, help="timed frames (default 20 on GPU, 3 on CPU)")
    parser.add_argument("--steps-per-frame", type=int, default=None, help="steps per graph (default 100 on GPU, 10 on CPU)")
    parser.add_argument("--json", default=None, help="append JSON lines to this file instead of stdout")
    parser.add_argument("--variants", default="none", help=f"comma-separated constraint variants: {', '.join(VARIANTS)}")
    args = parser.parse_args(argv)
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; valid: {', '.join(VARIANTS)}")
    folder = Path(tempfile.mkdtemp(prefix="cortexwarp-bench-"))
    wp.config.log_level = wp.LOG_WARNING
    devices = args.devices.split(",") if args.devices else available_devices()
    rows = []
    for device in devices:
        gpu = device.startswith("cuda")
        for size in (int(s) for s in args.sizes.split(",")):
            frames = args.frames or (20 if gpu else 3)
            spf = args.steps_per_frame or (100 if gpu else 10)
            for variant in variants:
                row = measure(size, device, frames, spf, variant, folder)
                rows.append(row)
                emit(row, args.json)
    print(
        f"\n{'device':28s} {'variant':16s} {'triangles':>10s} {'us/step':>10s} {'x none':>7s} {'ns/tri-step':>12s} "
        f"{'GB/s':>8s} {'build us':>9s} {'test us':>9s} {'compile s':>10s}",
        file=sys.stderr,
    )
    base = {(r["device"], r["triangles"]): r["us_per_step"] for r in rows if r["variant"] == "none"}
    for r in rows:
        ratio = r["us_per_step"] / base[(r["device"], r["triangles"])] if (r["device"], r["triangles"]) in base else float("nan")
        print(
            f"{r['device'] + ' ' + r['device_name']:28.28s} {r['variant']:16s} {r['triangles']:10d} {r['us_per_step']:10.2f} "
            f"{ratio:7.2f} {r['ns_per_triangle_step']:12.4f} {r['gb_per_s']:8.1f} {r.get('build_us', float('nan')):9.2f} "
            f"{r.get('test_us', float('nan')):9.2f} {r['compile_s']:10.2f}",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
