"""Stiff and extreme cases at full size: how each run ends, its energy and its wall time, on every device present.

Each case is a variation of the paper's scene on the full-size phantom (subdivisions 5,
20,480 triangles) or on a strip of aspect-ratio-100 triangles, run with both integrators
the way the command runs it: the stability monitor after every frame. A run either
completes or stops at the first :class:`~cortexwarp.NumericalError`. The expected outcome
of each case and the reason for it are in ``docs/extreme-cases.md``.

    python benchmarks/extreme.py                                  # every case, every device, 200 frames
    python benchmarks/extreme.py --frames 10 --devices cpu --json extreme.jsonl
    python benchmarks/extreme.py --cases "stiffness*,needle strip" --integrators newmark-explicit

Printed: a table (case, integrator, dt, outcome, final energy ratio, wall time). The
energy ratio is the total energy (kinetic + spring) over the monitor's energy floor, the
energy of the mesh with every spring strained about 4.5 %; a completed run of these
cases stays below 1, a blow-up passes it by orders of magnitude. The wall time is that
of the steps and the monitor, compiling and graph capture apart. With ``--json FILE``,
one JSON object per run is appended to FILE, with more: the estimated and the exact
stable dt of the explicit integrator at the initial state, the largest edge strain,
the final measures, the Newton statistics, the adaptive sub-step and the message of a
stopped run; the offset case also reports its deviation from the unshifted run.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

import cortexwarp as cw
from cortexwarp.device import available_devices

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from extreme_cases import energy_ratio, exact_stable_dt, max_strain, strip_mesh  # noqa: E402

EXPLICIT, IMPLICIT = "newmark-explicit", "newmark-implicit"
OFFSET = 1.0e4
"""[mm] added to every coordinate in the "offset 1e4" case."""


@dataclass(frozen=True)
class Case:
    name: str
    mesh: str = "phantom"
    """"phantom", "phantom6", "phantom7" (subdivisions), "needle", "cap" or "offset"."""
    model: dict = field(default_factory=dict)
    dt: float = 0.05
    integrators: tuple[str, ...] = (EXPLICIT, IMPLICIT)
    adaptive: bool = False
    capacity_per_area: float | None = None
    """carrying_capacity as this multiple of the mesh's mean initial triangle area."""
    compare_to: tuple[str, float] | None = None
    """(name, dt) of a case whose final state this one is compared with (same integrator and device)."""


CASES = [
    *(
        Case(f"stiffness {k:g}", model={"elastic_stiffness": k}, dt=dt)
        for k in (1.0, 100.0, 1e4)
        for dt in (0.05, 0.5)
    ),
    Case("stiffness 10000 adaptive", model={"elastic_stiffness": 1e4}, integrators=(EXPLICIT,), adaptive=True),
    Case("needle strip", mesh="needle"),
    Case("cap strip", mesh="cap"),
    Case("refined 4x", mesh="phantom6"),
    Case("refined 16x", mesh="phantom7"),
    Case("growth 0.1", model={"growth_rate": 0.1}),
    Case("capacity 100x area", capacity_per_area=100.0),
    Case("capacity area/100", capacity_per_area=0.01),
    Case("tau = dt", model={"elastic_relaxation_time": 0.05, "bending_relaxation_time": 0.05}),
    Case("tau = inf", model={"elastic_relaxation_time": math.inf, "bending_relaxation_time": math.inf}),
    Case("offset 1e4", mesh="offset", compare_to=("stiffness 1", 0.05)),
    Case("damping 0", model={"damping": 0.0}),
]


def build_mesh(kind: str) -> cw.TriangleMesh:
    if kind in ("needle", "cap"):
        return strip_mesh(kind, cells=200, rows=20)  # 8,000 triangles, 200 mm x 0.2 mm
    if kind.startswith("phantom"):
        return cw.make_phantom(subdivisions=int(kind[7:] or 5), shape="ellipsoid")
    base = cw.make_phantom(subdivisions=5, shape="ellipsoid")
    return cw.TriangleMesh(base.vertices + OFFSET, base.faces, name="phantom + 1e4 mm")


_exact_cache: dict[tuple[str, float], float] = {}


def run_case(case: Case, integrator: str, device: str, mesh: cw.TriangleMesh, frames: int, steps_per_frame: int,
             *, exact: bool) -> tuple[dict, np.ndarray]:
    """One run: the JSON record and the final positions."""
    solver = {"integrator": integrator, "dt": case.dt, "frames": frames, "steps_per_frame": steps_per_frame,
              "adaptive": case.adaptive}
    model = dict(case.model)
    if case.capacity_per_area is not None:
        p = mesh.vertices[mesh.faces]
        area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        model["carrying_capacity"] = case.capacity_per_area * float(np.mean(area))
    sim = cw.Simulation(cw.Scene(mesh=mesh, model=model, solver=solver), device=device)
    compile_before = sim.compile_time
    record = {
        "benchmark": "extreme",
        "case": case.name,
        "integrator": integrator,
        "dt": case.dt,
        "adaptive": case.adaptive,
        "model": {k: (v if math.isfinite(v) else str(v)) for k, v in model.items()},
        "device": device,
        "device_name": sim.device_name,
        "triangles": int(len(mesh.faces)),
        "frames": frames,
        "steps_per_frame": steps_per_frame,
        "stable_dt_estimate": sim.stable_dt,
        "stable_dt_exact": None,
    }
    if exact:
        key = (case.name, case.dt)
        if key not in _exact_cache:
            _exact_cache[key] = exact_stable_dt(sim)
        record["stable_dt_exact"] = _exact_cache[key]
    ratios = []
    error = None
    started = time.perf_counter()
    try:
        for _ in range(frames):
            sim.step(steps_per_frame, check=True)
            ratios.append(energy_ratio(sim))
    except cw.NumericalError as e:
        error = e
    wp.synchronize_device(device)
    wall = time.perf_counter() - started - (sim.compile_time - compile_before)
    measures = sim.measures()
    record.update(
        {
            "outcome": "completed" if error is None else "stopped",
            "check": None if error is None else error.check,
            "stop_frame": None if error is None else error.frame,
            "stop_step": None if error is None else error.step,
            "message": None if error is None else str(error),
            "steps": sim.step_count,
            "frames_completed": len(ratios),
            "energy_ratio": energy_ratio(sim),
            "max_energy_ratio": max(ratios) if ratios else None,
            "max_strain": max_strain(sim),
            "measures": {k: float(v) for k, v in measures.items()},
            "wall_s": wall,
            "compile_s": sim.compile_time,
            "date": time.strftime("%Y-%m-%d"),
            "warp": wp.__version__,
            "host": platform.node(),
        }
    )
    return record, sim.positions()


def compare(record: dict, positions: np.ndarray, base: dict, base_positions: np.ndarray, shift: float) -> None:
    """Add the deviation of ``record`` from ``base`` (run on the unshifted mesh) to ``record``."""
    if record["steps"] != base["steps"]:
        return
    d = positions - shift - base_positions
    record["vs"] = {
        "case": base["case"],
        "rms_position_mm": float(np.sqrt(np.mean(d**2))),
        "max_position_mm": float(np.max(np.abs(d))),
        "float32_spacing_mm": float(np.spacing(np.float32(shift))),
        "measures_relative": {k: record["measures"][k] / base["measures"][k] - 1.0 for k in cw.MEASURE_NAMES},
    }


def outcome_text(r: dict) -> str:
    if r["outcome"] == "completed":
        return "completed" + (f" (sub-step {r['measures']['dt']:.3g})" if r["adaptive"] else "")
    return f"stopped: {r['check']} at {r['stop_frame']}/{r['stop_step']}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", default=None, help="comma-separated Warp devices (default: every device present)")
    parser.add_argument("--frames", type=int, default=200, help="frames per run (default 200, the paper's)")
    parser.add_argument("--steps-per-frame", type=int, default=100, help="steps per frame (default 100)")
    parser.add_argument("--cases", default=None,
                        help="comma-separated case names, or parts of names ending in '*' (default: all)")
    parser.add_argument("--integrators", default=f"{EXPLICIT},{IMPLICIT}", help="comma-separated integrators")
    parser.add_argument("--no-exact", action="store_true", help="skip the exact stable dt (a Lanczos eigenvalue solve per case)")
    parser.add_argument("--json", default=None, help="append one JSON object per run to this file")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    devices = args.devices.split(",") if args.devices else available_devices()
    wanted = args.cases.split(",") if args.cases else None
    integrators = args.integrators.split(",")
    def chosen(name: str) -> bool:
        return wanted is None or any(name == w or (w.endswith("*") and w[:-1] in name) for w in (w.strip() for w in wanted))

    cases = [c for c in CASES if chosen(c.name)]
    header = f"{'case':26s} {'integrator':17s} {'dt':>6s} {'outcome':34s} {'energy ratio':>12s} {'wall s':>8s}"
    print(f"{len(cases)} cases, {args.frames} frames x {args.steps_per_frame} steps, devices {', '.join(devices)}")
    rows = []
    meshes: dict[str, cw.TriangleMesh] = {}
    for device in devices:
        print(f"\n{device}: {wp.get_device(device).name}\n{header}", flush=True)
        finals: dict[tuple, tuple[dict, np.ndarray]] = {}
        for case in cases:
            if case.mesh not in meshes:
                meshes[case.mesh] = build_mesh(case.mesh)
            for integrator in (i for i in case.integrators if i in integrators):
                record, positions = run_case(case, integrator, device, meshes[case.mesh], args.frames,
                                             args.steps_per_frame, exact=not args.no_exact)
                base = finals.get((*case.compare_to, integrator)) if case.compare_to else None
                if base is not None:
                    compare(record, positions, *base, shift=OFFSET)
                finals[(case.name, case.dt, integrator)] = (record, positions)
                rows.append(record)
                print(
                    f"{case.name:26s} {integrator:17s} {case.dt:6g} {outcome_text(record):34s} "
                    f"{record['energy_ratio']:12.3g} {record['wall_s']:8.2f}",
                    flush=True,
                )
                if args.json:
                    with open(args.json, "a") as f:
                        f.write(json.dumps(record) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
