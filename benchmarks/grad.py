"""Time one gradient of a whole run against one forward run of the same steps.

For the phantom (the default scene: the paper's parameters, no constraints) at several
resolutions: the forward run as ``cw.Simulation`` steps it (frames replayed as captured graphs)
and the gradient of a loss of the final positions with respect to the per-triangle growth rate
(``cortexwarp.gradient.RunGradient``: the checkpointed forward pass, then each segment recomputed
and run back through its adjoint, as captured graphs). Both are timed after a first call that
compiles kernels and captures graphs (timed apart as ``*_first_s``). Each size runs in a process
of its own, the gradient first, so the device's memory high-water mark (``peak_device_bytes``,
CUDA only) is that of one gradient (with its model and constraints); ``*_cpu_s`` are the process's CPU times
(the fair measure on a shared CPU host, where wall time depends on the load); ``memory_bytes`` is what the checkpoints and the recorded segment hold.
One JSON object per line goes to ``--json FILE`` (appended) and to stdout.

    python benchmarks/grad.py --json grad.jsonl                                  # 5k, 20k, 330k on the first GPU, 20,000 steps
    python benchmarks/grad.py --device cpu --sizes 4,5 --steps 200 --json grad-cpu.jsonl
    python benchmarks/grad.py --scene scenes/phantom-skull.toml --sizes 5 --json grad.jsonl   # with constraints
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STABLE_MARGIN = 0.5
"""The step is the scene's dt, or this fraction of the estimated stability limit where that is
smaller (finer phantoms are stiffer; as in ``step.py``)."""


def measure(subdivisions: int, steps: int, device: str, scene_file: str | None, checkpoint_every: int | None) -> dict:
    """One size: forward and gradient wall times, memory; run in a fresh process."""
    sys.path.insert(0, str(ROOT))
    import warp as wp

    import cortexwarp as cw
    from cortexwarp.gradient import RunGradient, VertexDistance

    from cortexwarp.device import resolve_device
    from step import commit  # benchmarks/step.py, beside this script

    scene = cw.load_scene(scene_file) if scene_file else cw.Scene()
    scene = scene.with_overrides({"mesh.phantom.subdivisions": subdivisions})
    device = resolve_device(device)
    cuda = wp.get_device(device).is_cuda

    def sync():
        wp.synchronize_device(device)

    # The gradient first, so that the memory pool's high-water mark is the gradient's.
    engine = RunGradient(scene, steps=steps, device=device, checkpoint_every=checkpoint_every)
    if engine.dt > STABLE_MARGIN * engine.sim.stable_dt:  # finer phantoms are stiffer: keep the step stable
        scene = scene.with_overrides({"solver.dt": STABLE_MARGIN * engine.sim.stable_dt})
        del engine
        engine = RunGradient(scene, steps=steps, device=device, checkpoint_every=checkpoint_every)
    loss = {steps: VertexDistance(engine.sim.mesh.vertices * 1.01)}
    started = time.perf_counter()
    engine(loss)
    sync()
    gradient_first = time.perf_counter() - started
    started, cpu = time.perf_counter(), time.process_time()
    g = engine(loss)
    sync()
    gradient, gradient_cpu = time.perf_counter() - started, time.process_time() - cpu
    peak = wp.get_mempool_used_mem_high(device) if cuda and wp.is_mempool_enabled(device) else None

    sim = cw.Simulation(scene, device=device)
    started = time.perf_counter()
    sim.step(sim.steps_per_frame)  # compiles, captures the frame graph
    sync()
    forward_first = time.perf_counter() - started
    started, cpu = time.perf_counter(), time.process_time()
    sim.step(steps)
    sync()
    forward, forward_cpu = time.perf_counter() - started, time.process_time() - cpu
    result = {
        "benchmark": "grad",
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
        "commit": commit(),
        "device": device,
        "card": wp.get_device(device).name,
        "warp": wp.__version__,
        "host": platform.node(),
        "scene": scene_file or "default",
        "triangles": engine.model.num_triangles,
        "steps": steps,
        "dt": engine.dt,
        "checkpoint_every": g.checkpoint_every,
        "forward_s": forward,
        "gradient_s": gradient,
        "ratio": gradient / forward,
        "forward_cpu_s": forward_cpu,
        "gradient_cpu_s": gradient_cpu,
        "forward_first_s": forward_first,
        "gradient_first_s": gradient_first,
        "memory_bytes": engine.memory,
        "peak_device_bytes": peak,
        "max_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "loss": g.loss,
    }
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="4,5,7", help="phantom subdivisions (4: 5,120, 5: 20,480, 7: 327,680 triangles)")
    parser.add_argument("--steps", type=int, default=20000, help="steps of the run (default 20,000)")
    parser.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda if available, else cpu)")
    parser.add_argument("--scene", default=None, help="a scene file instead of the default scene (its phantom's size is set)")
    parser.add_argument("--checkpoint-every", type=int, default=None, help="steps per checkpoint (default sqrt(steps))")
    parser.add_argument("--json", default=None, metavar="FILE", help="append one JSON line per size to FILE")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        print(json.dumps(measure(args.child, args.steps, args.device, args.scene, args.checkpoint_every)))
        return 0
    for size in (int(s) for s in args.sizes.split(",")):
        command = [sys.executable, __file__, "--child", str(size), "--steps", str(args.steps)]
        for flag, value in (("--device", args.device), ("--scene", args.scene), ("--checkpoint-every", args.checkpoint_every)):
            if value is not None:
                command += [flag, str(value)]
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode != 0:
            print(done.stderr, file=sys.stderr)
            return done.returncode
        line = done.stdout.strip().splitlines()[-1]
        print(line, flush=True)
        if args.json:
            with open(args.json, "a") as f:
                f.write(line + "\n")
        r = json.loads(line)
        print(f"# {r['triangles']:,} triangles, {r['steps']:,} steps on {r['card']}: forward {r['forward_s']:.3f} s, "
              f"gradient {r['gradient_s']:.3f} s ({r['ratio']:.2f}x), memory {r['memory_bytes'] / 2**20:.0f} MiB"
              + (f", device peak {r['peak_device_bytes'] / 2**20:.0f} MiB" if r["peak_device_bytes"] else ""), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
