"""``cortexwarp reproduce``: the paper's three experiments on the fetal phantom, their figures and verdicts.

    python -m cortexwarp reproduce [--out DIR] [--device D] [-o KEY=VALUE ...] [--only NAMES] [--reuse] [--quiet]

Runs every scene of ``scenes/paper/`` (the paper's parameters, with and without
the skull, m = 0.002 and 0.004, original and perturbed), each into
``DIR/<name>/`` with the usual outputs and a ``measures.png``; then writes the
figures 3 to 6 and ``DIR/summary.json``: each run's final measures, and each
hypothesis with the paper's claim, our numbers and the verdict. ``-o``
overrides apply to every run (the tests use a small phantom and few frames).

    python -m cortexwarp reproduce --seeds N [--scheduler ADDRESS] [--workers N] [--batch B] ...

runs the six scenes over phantom seeds 0 .. N-1 as one sweep on Dask and judges
each hypothesis across the seeds (:mod:`cortexwarp.ensemble`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from .errors import CortexwarpError
from .paper import FAR_FROM_PATCH, RUNS, correlation, scene_dir

__all__ = ["RUNS", "hypotheses", "main", "reproduce", "scene_dir"]

def _final(run) -> dict:
    return {name: float(values[-1]) for name, values in run.measures.items()}


def hypotheses(runs: dict, *, patch_center, patch_radius: float) -> list[dict]:
    """The paper's three hypotheses, each with its claim, our numbers and a verdict, from loaded runs."""
    out = []
    sk, no = runs["skull-m0.002"].measures, runs["noskull-m0.002"].measures
    k = "mean_abs_gaussian_curvature"
    rise_skull = (sk[k][-1] - sk[k][0]) / max(len(sk[k]) - 1, 1)
    rise_free = (no[k][-1] - no[k][0]) / max(len(no[k]) - 1, 1)
    ratio = rise_skull / rise_free if rise_free > 0 else math.inf
    out.append({
        "hypothesis": 1,
        "claim": "the skull's constraint changes folding: with the skull, sulci appear earlier and deeper and "
                 "mean |K| rises much faster",
        "ours": {
            "mean_abs_K_rise_per_frame_skull": rise_skull,
            "mean_abs_K_rise_per_frame_noskull": rise_free,
            "ratio": ratio,
            "final_mean_abs_K_skull": float(sk[k][-1]),
            "final_mean_abs_K_noskull": float(no[k][-1]),
        },
        "rule": "reproduced if mean |K| rises at least 1.5 times faster with the skull",
        "verdict": "reproduced" if ratio >= 1.5 else "not reproduced",
    })
    h = "mean_abs_mean_curvature"
    H = {name: float(runs[name].measures[h][-1]) for name in RUNS[:4]}
    gain_skull = H["skull-m0.004"] - H["skull-m0.002"]
    gain_free = H["noskull-m0.004"] - H["noskull-m0.002"]
    out.append({
        "hypothesis": 2,
        "claim": "folding depends on the growth rate: m 0.002 -> 0.004 deepens sulci, makes gyri smaller, "
                 "mean |H| 0.31 -> 0.35 with the skull, much less effect without",
        "ours": {f"final_mean_abs_H_{name}": value for name, value in H.items()}
        | {"gain_skull": gain_skull, "gain_noskull": gain_free},
        "rule": "reproduced if mean |H| grows with m with the skull, and by more than without it",
        "verdict": "reproduced" if gain_skull > 0 and gain_skull > gain_free else "not reproduced",
    })
    correlations = {}
    for side in ("skull", "noskull"):
        original = runs[f"{side}-m0.002"]
        perturbed = runs[f"{side}-perturbed"]
        if original.mean_curvature.shape != perturbed.mean_curvature.shape:
            raise CortexwarpError(f"{side}: the original and perturbed runs have different meshes")
        far = np.linalg.norm(original.positions[0] - np.asarray(patch_center), axis=1) > FAR_FROM_PATCH * patch_radius
        correlations[side] = correlation(original.mean_curvature[-1][far], perturbed.mean_curvature[-1][far])
    out.append({
        "hypothesis": 3,
        "claim": "a small change of initial geometry (a patch pushed about 2 mm in) changes the folding pattern "
                 "over the whole cortex, more so with the skull",
        "ours": {
            "far_from_patch": f"vertices more than {FAR_FROM_PATCH:g} patch radii from the patch centre",
            "correlation_of_final_H_skull": correlations["skull"],
            "correlation_of_final_H_noskull": correlations["noskull"],
        },
        "rule": "reproduced if the final H maps far from the patch decorrelate (correlation < 0.9) with the "
                "skull, and more than without it",
        "verdict": "reproduced"
        if correlations["skull"] < 0.9 and correlations["skull"] < correlations["noskull"]
        else "not reproduced",
    })
    return out


def _completed(folder: Path) -> bool:
    try:
        return json.loads((folder / "run.json").read_text()).get("status") == "completed"
    except (OSError, ValueError):
        return False


def reproduce(out, *, device: str | None = None, overrides=None, only=None, reuse: bool = False, quiet: bool = True) -> dict:
    """Run the paper's scenes into ``out``, write the figures and ``summary.json``; return the summary.

    ``only``: the run names to do (default all; the figures and hypotheses need all six).
    ``reuse``: keep a run whose folder already holds a completed run (resuming, or runs made
    by several processes side by side) instead of running it again.
    """
    from . import figures
    from .runner import run
    from .scene import load_scene
    from .device import resolve_device

    device = resolve_device(device)
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    folder = scene_dir()
    names = list(only) if only else list(RUNS)
    unknown = [n for n in names if n not in RUNS]
    if unknown:
        raise CortexwarpError(f"--only: unknown runs {unknown}; valid: {', '.join(RUNS)}")
    scenes = {name: load_scene(folder / f"{name}.toml", overrides=overrides) for name in names}
    summary = {"runs": {}, "hypotheses": None, "device": None, "overrides": list(overrides or []), "date": time.strftime("%Y-%m-%d")}
    for name, scene in scenes.items():
        if not (reuse and _completed(out / name)):
            if not quiet:
                print(f"cortexwarp reproduce: {name}", file=sys.stderr)
            run(scene, out=out / name, device=device, quiet=quiet)
        record = json.loads((out / name / "run.json").read_text())
        summary["device"] = record.get("device")
        summary["runs"][name] = {
            "final_measures": _final(figures.load_run(out / name)),
            "wall_s": record.get("wall_time"),
        }
    if set(names) == set(RUNS):
        loaded = {name: figures.load_run(out / name) for name in RUNS}
        perturb = scenes["skull-perturbed"].mesh.perturb
        figures.figure3(loaded["skull-m0.002"], loaded["noskull-m0.002"], out / "figure3.png", device=device)
        figures.figure4(loaded["skull-m0.002"], loaded["noskull-m0.002"], out / "figure4.png")
        figures.figure5({n: loaded[n] for n in RUNS[:4]}, out / "figure5.png", device=device)
        figures.figure6(
            loaded["skull-m0.002"], loaded["skull-perturbed"], out / "figure6.png",
            patch_center=perturb.center, patch_radius=perturb.radius, device=device,
        )
        summary["hypotheses"] = hypotheses(loaded, patch_center=perturb.center, patch_radius=perturb.radius)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="cortexwarp reproduce", description=__doc__.splitlines()[0])
    parser.add_argument("--out", metavar="DIR", default="runs/reproduce", help="output folder (default runs/reproduce)")
    parser.add_argument("--device", metavar="DEVICE", help="cpu, cuda or cuda:N (default: cuda if available, else cpu)")
    parser.add_argument("-o", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scene key in every run (repeatable)")
    parser.add_argument("--only", metavar="NAMES", help=f"comma-separated runs (default all: {', '.join(RUNS)})")
    parser.add_argument("--reuse", action="store_true", help="keep runs already completed in DIR (resume)")
    parser.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    seeds = parser.add_argument_group("across seeds (one sweep on Dask: docs/sweeps.md)")
    seeds.add_argument("--seeds", type=int, metavar="N", help="run the six scenes over phantom seeds 0 .. N-1 and judge each hypothesis across them")
    seeds.add_argument("--scheduler", metavar="ADDRESS", help="with --seeds: a running Dask scheduler (default: a local cluster)")
    seeds.add_argument("--workers", type=int, metavar="N", help="with --seeds: workers of the local cluster")
    seeds.add_argument("--batch", type=int, metavar="B", help="with --seeds: runs per Dask task")
    args = parser.parse_args(argv)
    try:
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING
        if args.seeds is not None:
            if args.only:
                raise CortexwarpError("--only and --seeds: the hypotheses across seeds need all six runs; leave --only out")
            from .ensemble import reproduce_seeds

            summary = reproduce_seeds(
                args.out, args.seeds, device=args.device, overrides=args.overrides, scheduler=args.scheduler,
                workers=args.workers, batch=args.batch, reuse=args.reuse, quiet=args.quiet,
            )
        else:
            summary = reproduce(
                args.out, device=args.device, overrides=args.overrides, only=args.only.split(",") if args.only else None,
                reuse=args.reuse, quiet=args.quiet,
            )
    except CortexwarpError as e:
        for line in str(e).splitlines() or [""]:
            print(f"cortexwarp: error: {line}", file=sys.stderr)
        return e.exit_code
    if not args.quiet:
        for h in summary["hypotheses"] or []:
            print(f"hypothesis {h['hypothesis']}: {h['verdict']}")
        print(f"summary: {Path(args.out) / 'summary.json'}")
    return 0
