"""``cortexwarp reproduce``: the paper's three experiments on the fetal phantom, their figures and verdicts.

    python -m cortexwarp reproduce [--out DIR] [--device D] [-o KEY=VALUE ...] [--only NAMES] [--reuse] [--overwrite] [--quiet]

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
import sys
import time
from pathlib import Path

import numpy as np

from .errors import CortexwarpError, print_error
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
    # Judged on the rises themselves: a ratio has no meaning where the free run does not rise
    # (it is then None), and two runs that rise alike, or not at all, reproduce nothing.
    ratio = rise_skull / rise_free if rise_free > 0 else None
    faster = rise_skull > 0 and rise_skull >= 1.5 * max(rise_free, 0.0)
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
        "rule": "reproduced if mean |K| rises with the skull, at least 1.5 times faster than without it "
                "(ratio: null where it does not rise without the skull)",
        "verdict": "reproduced" if faster else "not reproduced",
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


def _reusable(folder: Path, scene) -> bool:
    """Whether ``folder`` holds a completed run of exactly ``scene`` (its overrides included)."""
    from .output import _jsonable

    try:
        info = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError):
        return False
    return info.get("status") == "completed" and info.get("scene") == _jsonable(scene.to_dict())


def reproduce(
    out, *, device: str | None = None, overrides=None, only=None, reuse: bool = False, overwrite: bool = False,
    quiet: bool = True,
) -> dict:
    """Run the paper's scenes into ``out``, write the figures and ``summary.json``; return the summary.

    ``only``: the run names to do (default all; the figures and hypotheses need all six).
    ``reuse``: keep a run whose folder already holds a completed run of the same scene, the
    overrides included (resuming, or runs made by several processes side by side), instead
    of running it again; a run made otherwise is run again (replaced).
    ``overwrite``: replace the runs already in ``out``; without it (or ``reuse``) a run folder
    that holds a run is an input error.
    """
    from . import figures
    from .cli import draw_measures, run_json_stamp
    from .device import resolve_device
    from .runner import run
    from .scene import load_scene

    device = resolve_device(device)
    out = Path(out).resolve()
    if out.exists() and not out.is_dir():
        raise CortexwarpError(f"--out {out}: is a file; name a folder for the runs and figures")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CortexwarpError(f"--out {out}: cannot create the folder: {e.strerror or e}") from None
    folder = scene_dir()
    names = list(only) if only else list(RUNS)
    unknown = [n for n in names if n not in RUNS]
    if unknown:
        raise CortexwarpError(f"--only: unknown runs {unknown}; valid: {', '.join(RUNS)}")
    scenes = {name: load_scene(folder / f"{name}.toml", overrides=overrides) for name in names}
    summary = {"runs": {}, "hypotheses": None, "device": None, "overrides": list(overrides or []), "date": time.strftime("%Y-%m-%d")}
    for name, scene in scenes.items():
        if not (reuse and _reusable(out / name, scene)):
            if not quiet:
                print(f"cortexwarp reproduce: {name}", file=sys.stderr)
            before = run_json_stamp(out / name)
            try:
                run(scene, out=out / name, device=device, quiet=quiet, overwrite=overwrite or reuse)
            finally:
                draw_measures(out / name, before)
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
    from .output import _jsonable

    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2, allow_nan=False) + "\n")
    return summary


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="cortexwarp reproduce",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run the paper's three experiments on the fetal phantom (the six scenes of scenes/paper/:\n"
        "with and without the skull, m = 0.002 and 0.004, original and perturbed), each into DIR/<name>/,\n"
        "then draw figures 3 to 6 and write DIR/summary.json with each hypothesis and its verdict.",
        epilog="exit status: 0 done, 1 write error, 2 bad input, 3 numerical failure, 130/143/129 interrupted\n"
        "by SIGINT/SIGTERM/SIGHUP (the runs finished so far are kept; --reuse resumes)",
    )
    parser.add_argument("--out", metavar="DIR", default="runs/reproduce", help="output folder (default runs/reproduce)")
    parser.add_argument("--device", metavar="DEVICE", help="cpu, cuda or cuda:N (default: cuda if available, else cpu)")
    parser.add_argument("-o", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scene key in every run (repeatable)")
    parser.add_argument("--only", metavar="NAMES", help=f"comma-separated runs (default all: {', '.join(RUNS)})")
    parser.add_argument("--reuse", action="store_true",
                        help="keep runs already completed in DIR with the same scene and overrides (resume)")
    parser.add_argument("--overwrite", action="store_true", help="replace runs already in DIR")
    parser.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    seeds = parser.add_argument_group("across seeds (one sweep on Dask: docs/sweeps.md)")
    seeds.add_argument("--seeds", type=int, metavar="N", help="run the six scenes over phantom seeds 0 .. N-1 and judge each hypothesis across them")
    seeds.add_argument("--scheduler", metavar="ADDRESS", help="with --seeds: a running Dask scheduler (default: a local cluster)")
    seeds.add_argument("--workers", type=int, metavar="N", help="with --seeds: workers of the local cluster")
    seeds.add_argument("--batch", type=int, metavar="B", help="with --seeds: runs per Dask task")
    args = parser.parse_args(argv)
    from . import signals

    with signals.handled():
        try:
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
                    reuse=args.reuse, overwrite=args.overwrite, quiet=args.quiet,
                )
        except CortexwarpError as e:
            print_error(e)
            return e.exit_code
        except KeyboardInterrupt as e:
            return signals.report(e, command="cortexwarp reproduce", where=f"; the runs finished so far are in {args.out} (--reuse resumes)")
    if not args.quiet:
        for h in summary["hypotheses"] or []:
            print(f"hypothesis {h['hypothesis']}: {h['verdict']}")
        print(f"summary: {Path(args.out) / 'summary.json'}")
    return 0
