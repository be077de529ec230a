"""Numerical error against run time: each Newmark integrator over a ladder of time steps.

For one scene (the phantom with the paper's parameters, or ``--stiff``: elastic
stiffness 100), every integrator runs at each dt of a ladder (0.8, 0.4, 0.2, ...)
to the same end time T, on every device present. Each run is compared with a
reference: the same model in float64 (``tests/reference.py``, explicit Newmark,
an implementation independent of the simulator) at a much smaller dt, the
ladder's smallest over ``--reference-factor``. Errors at T:

- ``position``: RMS over the vertices of |x - x_ref|, over the reference's
  bounding-box diagonal;
- ``area``: |A - A_ref| / A_ref of the final total area;
- ``mean_abs_H``: the same for the area-weighted mean absolute mean curvature.

The reference is float64 because a float32 run at a very small dt is not one:
once a step moves a vertex by only a few units in the last place of its
coordinates, rounding biases every step the same way (a float32 run, explicit
or implicit, at dt = 0.0016 on the 5,120-triangle phantom is 2.6e-5 of the
diagonal off after T = 20, more than the error at dt = 0.4). That floor is part
of what the simulator's runs show at their small dt.

Wall time is the stepping in steady state: the kernels are compiled and loaded
before the clock starts, graph capture (counted in ``Simulation.compile_time``)
is subtracted, and each frame ends with the stability monitor of
``step(check=True)`` (one device synchronisation, the energy summed on the
host), as in a real run. A run the monitor stops is recorded as unstable, with
the check that fired, and not timed.

The observed order of convergence of each integrator is the least-squares slope
of log error against log dt over the asymptotic range: walking down the ladder
while the error keeps falling (a local order of at least 1/2), the (up to) three
smallest dt whose error is above max(``--noise-floor``, 3 times the smallest
error). Below that, float32 rounding sets the error (about 3e-6 of the diagonal
on the default scene, 1e-5 with ``--stiff``, growing with the number of steps).
The table also gives the local order between neighbouring dt. Both Newmark variants (gamma = 1/2) are second
order for the mechanics (``--set growth_rate=0 --set elastic_relaxation_time=inf
--set bending_relaxation_time=inf --kick 0.5`` shows 2.00 for the explicit
integrator). With growth or plasticity on, the model as specified is first order
in dt: a step's forces and masses use the rest state (rest lengths, rest areas)
of the step's start, which is updated only after the step (docs/model.md, step
5), so the rest state lags by one step. (In float64, growth only: taking the
grown rest lengths and masses into the step instead makes it second order and
its error at dt = 0.8 150 times smaller.)

    python benchmarks/error_vs_time.py                              # phantom, 5,120 triangles, T = 20
    python benchmarks/error_vs_time.py --stiff --json stiff.json --plot stiff.png
    python benchmarks/error_vs_time.py --phantom-subdivisions 5 --devices cuda:0

Writes the results as JSON (``--json``), a log-log plot of error against seconds
(``--plot``, PNG; needs matplotlib: ``pip install matplotlib``) and prints a table.

``--set KEY=VALUE`` overrides a model key (``--set growth_rate=0``) and ``--kick S``
starts the surface with a smooth velocity (a stretching mode, S mm per time unit
at the extremities) and the acceleration consistent with it. With growth and
plasticity off and a kick, the error is that of the integrators alone.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

import cortexwarp as cw
from cortexwarp.device import available_devices

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import reference as float64_reference  # noqa: E402  (the tests' independent float64 model)

INTEGRATORS = ("newmark-explicit", "newmark-implicit")
METRICS = ("position", "area", "mean_abs_H")
STIFF_ELASTIC_STIFFNESS = 100.0


def _model_value(text: str):
    try:
        return float(text)
    except ValueError:
        return text


@functools.cache
def phantom(subdivisions: int) -> cw.TriangleMesh:
    return cw.make_phantom(subdivisions=subdivisions, shape="ellipsoid")


def build_scene(args, integrator: str, dt: float, steps: int) -> cw.Scene:
    """The benchmark's scene for one run: the phantom, the paper's model unless overridden."""
    model = {}
    if args.stiff:
        model["elastic_stiffness"] = STIFF_ELASTIC_STIFFNESS
    model.update(args.set)
    return cw.Scene(
        mesh=phantom(args.phantom_subdivisions),
        model=model,
        solver={"integrator": integrator, "dt": dt, "steps_per_frame": frame_length(steps)},
    )


def frame_length(steps: int, longest: int = 100) -> int:
    """The largest divisor of ``steps`` not above ``longest``: steps per frame (one graph each)."""
    return max(k for k in range(1, min(steps, longest) + 1) if steps % k == 0)


def steps_to(end_time: float, dt: float) -> int:
    steps = round(end_time / dt)
    if steps < 1 or abs(steps * dt - end_time) > 1e-9 * end_time:
        raise SystemExit(f"error: dt {dt:g} does not divide the end time {end_time:g}; valid: dt = T / n")
    return steps


def kick_velocity(x: np.ndarray, speed: float) -> np.ndarray:
    """(V, 3) smooth initial velocity: speed * (x, -y, 0) / R about the centroid, R the largest |coordinate|."""
    centred = x - x.mean(axis=0)
    return speed * np.stack([centred[:, 0], -centred[:, 1], np.zeros(len(x))], axis=1) / np.abs(centred).max()


def kick(sim: cw.Simulation, speed: float) -> None:
    """Start ``sim`` with the kick velocity and the acceleration consistent with it, a = F / m - c v."""
    velocity = kick_velocity(sim.mesh.vertices, speed)
    sim.device_state.v.assign(velocity.astype(np.float32))
    acceleration = sim.spring_forces() / sim.masses()[:, None] - sim.model.damping * velocity
    sim.device_state.a.assign(acceleration.astype(np.float32))


def reference_run(args, dt: float) -> dict:
    """The reference: the model in float64 (tests/reference.py, explicit Newmark) at ``dt``."""
    scene = build_scene(args, "newmark-explicit", dt, 1)
    mesh, model = scene.build_mesh(), scene.model
    sim = float64_reference.ReferenceSimulation(
        mesh.vertices,
        mesh.faces,
        elastic_stiffness=model.elastic_stiffness,
        elastic_relaxation_time=model.elastic_relaxation_time,
        bending_stiffness=model.bending_stiffness,
        bending_relaxation_time=model.bending_relaxation_time,
        growth_rate=model.growth_rate,
        carrying_capacity=model.carrying_capacity,
        density=model.density,
        damping=model.damping,
        dt=dt,
        gamma=scene.solver.gamma,
    )
    if args.kick:
        sim.v = kick_velocity(mesh.vertices, args.kick)
        sim.a = sim.spring_forces() / sim.masses[:, None] - sim.c * sim.v
    started = time.perf_counter()
    sim.step(steps_to(args.end_time, dt))
    seconds = time.perf_counter() - started
    if not np.all(np.isfinite(sim.x)):
        raise SystemExit(f"error: the float64 reference at dt {dt:g} blew up; raise --reference-factor")
    measures = float64_reference.measures(sim.x, mesh.faces)
    return {"positions": sim.x, "measures": measures, "seconds": seconds}


def run_once(args, integrator: str, dt: float, device: str) -> dict:
    """One run to the end time: final positions and measures, steady-state seconds, solver statistics."""
    steps = steps_to(args.end_time, dt)
    sim = cw.Simulation(build_scene(args, integrator, dt, steps), device=device)
    if args.kick:
        kick(sim, args.kick)
    per_frame = sim.steps_per_frame
    newton = {"failed_steps": 0, "max_iterations": 0, "cg_iterations": 0, "max_residual": 0.0}
    compile_before = sim.compile_time
    wp.synchronize_device(device)
    seconds = 0.0
    try:
        for _ in range(steps // per_frame):
            started = time.perf_counter()
            sim.step(per_frame, check=True)  # ends with a device synchronisation
            seconds += time.perf_counter() - started
            if integrator == "newmark-implicit":  # read outside the clock
                stats = sim.measures()
                newton["failed_steps"] += stats["newton_failed_steps"]
                newton["max_iterations"] = max(newton["max_iterations"], stats["newton_iterations"])
                newton["cg_iterations"] += stats["cg_iterations"]
                newton["max_residual"] = max(newton["max_residual"], stats["newton_residual"])
    except cw.NumericalError as error:
        return {"status": "unstable", "check": error.check, "step": error.step, "steps": steps}
    seconds -= sim.compile_time - compile_before
    result = {
        "status": "ok",
        "steps": steps,
        "seconds": seconds,
        "seconds_per_step": seconds / steps,
        "graph_capture_seconds": sim.compile_time - compile_before,
        "positions": sim.positions(),
        "measures": sim.measures(),
        "device_name": sim.device_name,
    }
    if integrator == "newmark-implicit":
        result["newton"] = newton
    return result


def errors(run: dict, reference: dict) -> dict:
    x, x_ref = run["positions"], reference["positions"]
    diagonal = float(np.linalg.norm(x_ref.max(axis=0) - x_ref.min(axis=0)))
    m, m_ref = run["measures"], reference["measures"]
    return {
        "position": float(np.sqrt(np.mean(np.sum((x - x_ref) ** 2, axis=1)))) / diagonal,
        "area": abs(m["area"] / m_ref["area"] - 1.0),
        "mean_abs_H": abs(m["mean_abs_mean_curvature"] / m_ref["mean_abs_mean_curvature"] - 1.0),
    }


def observed_order(points: list[tuple[float, float]], floor: float) -> float | None:
    """Slope of log error against log dt over the asymptotic range of ``points`` [(dt, error)].

    The range: walking down the ladder from the largest dt while the error keeps falling
    (local order at least 1/2; below that the float32 floor has been reached), the (up to)
    three smallest dt whose error is above max(``floor``, 3 times the smallest error).
    None when fewer than two points qualify.
    """
    points = sorted(((dt, e) for dt, e in points if math.isfinite(e)), reverse=True)
    if len(points) < 2:
        return None
    kept = points[:1]
    for dt, e in points[1:]:
        dt_last, e_last = kept[-1]
        if not (e > 0.0 and e_last > 0.0) or math.log(e_last / e) / math.log(dt_last / dt) < 0.5:
            break
        kept.append((dt, e))
    threshold = max(floor, 3.0 * min(e for _, e in points))
    usable = [p for p in kept if p[1] > threshold][-3:]
    if len(usable) < 2:
        return None
    slope = np.polyfit(np.log([p[0] for p in usable]), np.log([p[1] for p in usable]), 1)[0]
    return float(slope)


def local_orders(points: list[tuple[float, float]]) -> dict[float, float]:
    """log2-style order between each dt and the next smaller one of the ladder: {larger dt: order}."""
    points = sorted(points)
    out = {}
    for (dt_small, e_small), (dt_large, e_large) in zip(points, points[1:]):
        if e_small > 0.0 and e_large > 0.0:
            out[dt_large] = math.log(e_large / e_small) / math.log(dt_large / dt_small)
    return out


def plot(results: list[dict], path: str, title: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker
    except ImportError:
        print("the plot needs matplotlib: pip install matplotlib (skipped)", file=sys.stderr)
        return
    figure, axes = plt.subplots(1, len(METRICS), figsize=(5 * len(METRICS), 4.2), constrained_layout=True)
    labels = {"position": "RMS position error / diagonal", "area": "relative error of area", "mean_abs_H": "relative error of mean |H|"}
    lines = sorted({(r["integrator"], r["device"], r["device_name"]) for r in results})
    for ax, metric in zip(axes, METRICS):
        for integrator, device, name in lines:
            rows = sorted(
                (r for r in results if (r["integrator"], r["device"]) == (integrator, device) and r["status"] == "ok"),
                key=lambda r: r["dt"],
            )
            if not rows:
                continue
            seconds = [r["seconds"] for r in rows]
            values = [max(r["errors"][metric], 1e-12) for r in rows]
            label = f"{integrator.removeprefix('newmark-')} on {device}" + (f" ({name})" if name.lower() != device else "")
            (line,) = ax.loglog(seconds, values, "o-", label=label)
            for s, v, r in zip(seconds, values, rows):
                ax.annotate(f"{r['dt']:g}", (s, v), textcoords="offset points", xytext=(4, 3), fontsize=7, color=line.get_color())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("wall time of the stepping [s]")
        ax.set_ylabel(labels[metric])
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    figure.suptitle(title + " (labels: dt)")
    figure.savefig(path, dpi=120)
    print(f"plot written to {path}", file=sys.stderr)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stiff", action="store_true", help=f"elastic_stiffness {STIFF_ELASTIC_STIFFNESS:g} (default: the paper's 1)")
    parser.add_argument("--phantom-subdivisions", type=int, default=4, help="phantom resolution: 20 * 4^n triangles (default 4: 5,120)")
    parser.add_argument("--end-time", type=float, default=20.0, help="model time T every run reaches [time] (default 20)")
    parser.add_argument(
        "--dts",
        default="0.8,0.4,0.2,0.1,0.05,0.025,0.0125",
        help="comma-separated ladder of dt; each must divide T (default 0.8 down to 0.0125)",
    )
    parser.add_argument("--reference-factor", type=int, default=8, help="reference dt = smallest dt / this (default 8)")
    parser.add_argument("--integrators", default=",".join(INTEGRATORS), help="comma-separated (default both)")
    parser.add_argument("--devices", default=None, help="comma-separated Warp devices (default: every device present)")
    parser.add_argument("--noise-floor", type=float, default=1e-6, help="errors below this are left out of the order fit (default 1e-6)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a [model] key (repeatable)")
    parser.add_argument("--kick", type=float, default=0.0, metavar="S", help="initial stretching velocity [mm / time] (default 0)")
    parser.add_argument("--json", default=None, metavar="FILE", help="write the results to this JSON file")
    parser.add_argument("--plot", default="error_vs_time.png", metavar="FILE", help="PNG plot (default error_vs_time.png; '' for none)")
    args = parser.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set {item!r}: expected KEY=VALUE, e.g. growth_rate=0")
        overrides[key.strip()] = _model_value(value.strip())
    args.set = overrides

    wp.config.log_level = wp.LOG_WARNING
    devices = args.devices.split(",") if args.devices else available_devices()
    integrators = args.integrators.split(",")
    for name in integrators:
        if name not in INTEGRATORS:
            parser.error(f"--integrators: {name!r} is not one of {', '.join(INTEGRATORS)}")
    dts = sorted((float(s) for s in args.dts.split(",")), reverse=True)
    dt_reference = dts[-1] / args.reference_factor
    title = f"phantom {20 * 4**args.phantom_subdivisions} triangles{', stiff' if args.stiff else ''}, T = {args.end_time:g}"
    try:
        build_scene(args, integrators[0], dts[0], 1)
    except cw.CortexwarpError as error:
        raise SystemExit(f"error: {error}") from None

    # Compile and load every kernel (and warm caches) on every device before timing.
    for device in devices:
        for integrator in integrators:
            scene = build_scene(args, integrator, dts[-1], 2)
            cw.Simulation(scene, device=device).step(2)

    print(f"reference: float64 explicit Newmark, dt = {dt_reference:g}, {steps_to(args.end_time, dt_reference)} steps", file=sys.stderr)
    reference = reference_run(args, dt_reference)
    print(f"  {reference['seconds']:.3g} s", file=sys.stderr)

    results = []
    for device in devices:
        for integrator in integrators:
            for dt in dts:
                run = run_once(args, integrator, dt, device)
                row = {"integrator": integrator, "device": device, "dt": dt, "steps": run["steps"], "status": run["status"]}
                if run["status"] == "ok":
                    row.update(
                        device_name=run["device_name"],
                        seconds=run["seconds"],
                        seconds_per_step=run["seconds_per_step"],
                        graph_capture_seconds=run["graph_capture_seconds"],
                        errors=errors(run, reference),
                    )
                    if "newton" in run:
                        row["newton"] = run["newton"]
                else:
                    row.update(device_name=wp.get_device(device).name, check=run["check"], failed_step=run["step"])
                results.append(row)
                shown = f"position {row['errors']['position']:.3g}, {row['seconds']:.3g} s" if run["status"] == "ok" else "unstable"
                print(f"  {device} {integrator} dt {dt:g}: {shown}", file=sys.stderr, flush=True)

    orders = []
    for device in devices:
        for integrator in integrators:
            rows = [r for r in results if (r["device"], r["integrator"]) == (device, integrator) and r["status"] == "ok"]
            entry = {"device": device, "integrator": integrator}
            for metric in METRICS:
                points = [(r["dt"], r["errors"][metric]) for r in rows]
                entry[metric] = observed_order(points, args.noise_floor)
                entry[f"{metric}_local"] = {str(k): v for k, v in local_orders(points).items()}
            orders.append(entry)

    print_table(results, orders, title, dt_reference)
    if args.json:
        document = {
            "benchmark": "error_vs_time",
            "scene": {
                "phantom_subdivisions": args.phantom_subdivisions,
                "triangles": 20 * 4**args.phantom_subdivisions,
                "stiff": args.stiff,
                "model": build_scene(args, integrators[0], dts[0], 1).to_dict()["model"],
                "kick": args.kick,
            },
            "end_time": args.end_time,
            "dts": dts,
            "reference": {"model": "tests/reference.py, float64, explicit Newmark", "dt": dt_reference, "seconds": reference["seconds"]},
            "noise_floor": args.noise_floor,
            "runs": results,
            "orders": orders,
            "date": time.strftime("%Y-%m-%d"),
            "warp": wp.__version__,
            "host": platform.node(),
            "processor": platform.processor() or platform.machine(),
        }
        with open(args.json, "w") as f:
            json.dump(document, f, indent=1, default=float)
        print(f"results written to {args.json}", file=sys.stderr)
    if args.plot:
        plot(results, args.plot, title)
    return 0


def _format(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def print_table(results: list[dict], orders: list[dict], title: str, dt_reference: float) -> None:
    print(f"\n{title}; reference: float64 explicit Newmark at dt = {dt_reference:g}")
    header = f"{'device':8s} {'integrator':17s} {'dt':>7s} {'steps':>6s} {'seconds':>9s} {'position':>9s} {'area':>9s} {'mean|H|':>9s} {'order':>6s} {'newton':>10s}"
    print(header)
    print("-" * len(header))
    for orders_row in orders:
        device, integrator = orders_row["device"], orders_row["integrator"]
        local = orders_row["position_local"]
        for r in sorted((r for r in results if (r["device"], r["integrator"]) == (device, integrator)), key=lambda r: -r["dt"]):
            if r["status"] != "ok":
                print(f"{device:8s} {integrator:17s} {r['dt']:7g} {r['steps']:6d} {'unstable (' + r['check'] + ')':>39s}")
                continue
            e = r["errors"]
            newton = ""
            if "newton" in r:
                n = r["newton"]
                newton = f"{n['max_iterations']}it {n['failed_steps']}f"
            print(
                f"{device:8s} {integrator:17s} {r['dt']:7g} {r['steps']:6d} {r['seconds']:9.3g} {e['position']:9.2e} "
                f"{e['area']:9.2e} {e['mean_abs_H']:9.2e} {_format(local.get(str(r['dt'])), '6.2f'):>6s} {newton:>10s}"
            )
    print("\nobserved order (slope of log error / log dt over the asymptotic range, see the module docstring):")
    print(f"{'device':8s} {'integrator':17s} {'position':>9s} {'area':>9s} {'mean|H|':>9s}")
    for o in orders:
        print(f"{o['device']:8s} {o['integrator']:17s} " + " ".join(f"{_format(o[m]):>9s}" for m in METRICS))
    print("(order column above: local order between that dt and the next smaller one; newton: most iterations of a step, failed steps)")


if __name__ == "__main__":
    raise SystemExit(main())
