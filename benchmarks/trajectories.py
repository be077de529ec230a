"""Frames of small single runs, to compare two checkouts bit for bit on one device.

Runs a fixed set of small phantom scenes (explicit and implicit; without
constraints, with an ellipsoid skull, a voxel-mask skull and
self-intersection; plasticity and growth on and off) with ``cw.Simulation``,
five frames each, and saves every frame's positions to an ``.npz``. Run it
with each checkout's package on the path, then compare:

    PYTHONPATH=/path/to/old python benchmarks/trajectories.py --device cuda --out old.npz
    PYTHONPATH=.            python benchmarks/trajectories.py --device cuda --out new.npz
    python benchmarks/trajectories.py --compare old.npz new.npz      # exit 1 if any scene differs

Only ``cw.Scene``, ``cw.Simulation``, ``step`` and ``positions`` are used, so an
older checkout runs it too.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np


def scenes(folder: Path):
    """(name, scene) pairs: the runs compared."""
    import cortexwarp as cw

    def fast_growth(mesh):
        p = mesh.vertices[mesh.faces]
        mean_area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).mean()
        return {"growth_rate": 0.2, "carrying_capacity": 10.0 * mean_area}

    mesh = cw.make_phantom(subdivisions=2, seed=2)
    centre = mesh.vertices.mean(axis=0)
    reach = np.abs(mesh.vertices - centre).max(axis=0)
    shape = np.ceil(2.4 * reach).astype(int) + 4
    affine = np.eye(4)
    affine[:3, 3] = centre - (shape - 1) / 2.0
    index = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    np.savez(folder / "mask.npz", mask=np.sum(((index + affine[:3, 3] - centre) / (1.1 * reach)) ** 2, axis=-1) > 1.0, affine=affine)
    skulls = {
        "none": None,
        "ellipsoid": {
            "ellipsoid": {"center": list(centre), "radii": list(1.05 * reach)},
            "inner_ellipsoid": {"center": list(centre), "radii": list(0.2 * reach)},
            "fit": "shrink",
        },
        "mask": {"mask": str(folder / "mask.npz"), "fit": "shrink"},
    }
    for integrator in ("newmark-explicit", "newmark-implicit"):
        for skull_name, skull in skulls.items():
            for si in (None, {}):
                name = f"{integrator}-{skull_name}" + ("-self" if si is not None else "")
                yield name, cw.Scene(mesh=mesh, model=fast_growth(mesh), skull=skull, self_intersection=si,
                                     solver={"integrator": integrator, "steps_per_frame": 20})
    for sub in (1, 2):
        yield f"paper-{sub}", cw.Scene(mesh={"phantom": {"subdivisions": sub, "seed": sub}}, solver={"steps_per_frame": 20})
    yield "relax", cw.Scene(
        mesh={"phantom": {"subdivisions": 1}},
        model={"growth_rate": 0.0, "damping": 0.0, "elastic_relaxation_time": float("inf"), "bending_relaxation_time": float("inf")},
        solver={"steps_per_frame": 20},
    )


def record(device: str, out: str, frames: int = 5) -> None:
    import cortexwarp as cw

    arrays = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, scene in scenes(Path(tmp)):
            sim = cw.Simulation(scene, device=device)
            positions = [sim.positions()]
            for _ in range(frames):
                sim.step(sim.steps_per_frame, check=True)
                positions.append(sim.positions())
            arrays[name] = np.stack(positions)
            print(name, file=sys.stderr)
    np.savez(out, **arrays)


def compare(a: str, b: str) -> int:
    old, new = np.load(a), np.load(b)
    differ = 0
    for name in sorted(set(old.files) | set(new.files)):
        same = name in old.files and name in new.files and old[name].tobytes() == new[name].tobytes()
        differ += not same
        print(f"{name:40s} {'same' if same else 'DIFFERENT'}")
    return 1 if differ else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="Warp device (default cpu)")
    parser.add_argument("--out", help="the .npz to write")
    parser.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two recordings instead")
    args = parser.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    if not args.out:
        parser.error("give --out FILE or --compare A B")
    record(args.device, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
