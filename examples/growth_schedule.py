"""A growth-rate schedule from Python: the cortex grows slowly, then fast in one half.

Steps the phantom frame by frame with ``sim.frames()``; at the middle frame it raises the
growth rate of the triangles on the +y side (the brain's left) to three times the rest,
without a recompile (the growth rate is a device array the compiled step reads), and at
the end prints the gyrification index of each frame and writes a picture of the folded
surface coloured by mean curvature.

    python examples/growth_schedule.py                     # 200 frames, 20,480 triangles
    python examples/growth_schedule.py --subdivisions 2 --frames 20 --out fold.png

Run it from the repository root (or with cortexwarp installed).
"""

from __future__ import annotations

import argparse

import numpy as np

import cortexwarp as cw
from cortexwarp.render import render, write_png


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subdivisions", type=int, default=5, help="phantom subdivisions (5: 20,480 triangles)")
    parser.add_argument("--frames", type=int, default=200, help="frames of solver.steps_per_frame steps")
    parser.add_argument("--rate", type=float, default=0.002, help="growth rate before the switch [1/time]")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    parser.add_argument("--out", default="growth_schedule.png", help="picture of the last frame (PNG)")
    args = parser.parse_args(argv)

    scene = cw.Scene(mesh={"phantom": {"subdivisions": args.subdivisions}}, model={"growth_rate": args.rate})
    sim = cw.Simulation(scene, device=args.device)
    initial_areas = sim.rest_areas()

    # Triangle centroids: the schedule speeds up growth on one side only.
    centroids = sim.mesh.vertices[sim.faces].mean(axis=1)
    left = centroids[:, 1] > 0.0
    gyrification = [sim.measures()["gyrification_index"]]
    for frame in sim.frames(args.frames):
        if frame.index == args.frames // 2:
            sim.set_parameters(growth_rate=np.where(left, 3.0 * args.rate, args.rate))
        gyrification.append(sim.measures()["gyrification_index"])

    for index in range(0, len(gyrification), max(1, len(gyrification) // 10)):
        print(f"frame {index:4d}  t = {index * sim.steps_per_frame * sim.dt:8.2f}  GI = {gyrification[index]:.4f}")
    mean_curvature = sim.measures(per_vertex=True)["mean_curvature"]
    write_png(args.out, render(sim.positions(), sim.faces, mean_curvature, camera="dorsal"))
    print(f"wrote {args.out}")
    return {"gyrification_index": gyrification, "growth": sim.rest_areas() / initial_areas, "left": left}


if __name__ == "__main__":
    main()
