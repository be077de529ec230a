"""``cortexwarp reproduce --seeds N``: the paper's six scenes over N phantom seeds, one sweep, each
hypothesis judged across seeds.

Member ``<run>,seed=<s>`` is ``scenes/paper/<run>.toml`` with ``mesh.phantom.seed = s``; the
runs of one seed are compared with each other (a paired design: the seed's phantom is the
same in the six runs). For every comparison the summary gives the mean paired difference,
its bootstrap 95% interval and the p-value of a paired t-test (:func:`cortexwarp.stats.paired`).
Hypothesis 2 is judged at every frame as well as at the last one.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .errors import CortexwarpError

__all__ = ["SEED_KEY", "hypotheses_across_seeds", "member_name", "reproduce_seeds"]

SEED_KEY = "mesh.phantom.seed"


def member_name(run: str, seed: int) -> str:
    """The folder name of one run and seed under ``DIR/members/``."""
    return f"{run},seed={seed}"


def _overrides(overrides: Sequence[str] | Mapping[str, Any] | None) -> dict[str, Any]:
    """``-o`` strings (``KEY=VALUE``, VALUE read as TOML) as a mapping; problems raise SceneError."""
    from .overrides import _parse_overrides

    if not overrides:
        return {}
    if isinstance(overrides, Mapping):
        return dict(overrides)
    layer, problems = _parse_overrides(list(overrides))
    if problems:
        from .errors import SceneError

        raise SceneError(problems)

    def flat(table, prefix=""):
        for key, value in table.items():
            if isinstance(value, dict):
                yield from flat(value, f"{prefix}{key}.")
            else:
                yield f"{prefix}{key}", value

    return dict(flat(layer))


def _series(runs: Mapping[str, list], name: str) -> dict[str, np.ndarray]:
    """run -> (N, F) array of a measure over frames, one row per seed (frames cut to the shortest run)."""
    frames = min(len(r.measures[name]) for rs in runs.values() for r in rs)
    return {run: np.array([r.measures[name][:frames] for r in rs]) for run, rs in runs.items()}


def _band(values: np.ndarray) -> dict[str, list]:
    """Per frame of a (N, F) array: the mean and the Student-t 95% interval across the N rows."""
    from .stats import mean_interval

    stats = [mean_interval(values[:, f]) for f in range(values.shape[1])]
    return {"mean": [s[0] for s in stats], "low": [s[1] for s in stats], "high": [s[2] for s in stats]}


def _above_zero(comparison: Mapping) -> bool:
    low = comparison["ci95"][0]
    return low is not None and low > 0


def _below_zero(comparison: Mapping) -> bool:
    high = comparison["ci95"][1]
    return high is not None and high < 0


def _spans(frames: Sequence[int]) -> list[list[int]]:
    """Consecutive frame numbers as [first, last] spans."""
    spans: list[list[int]] = []
    for f in frames:
        if spans and f == spans[-1][1] + 1:
            spans[-1][1] = f
        else:
            spans.append([f, f])
    return spans


def hypotheses_across_seeds(runs: Mapping[str, list], *, patch_center, patch_radius: float) -> list[dict]:
    """The paper's three hypotheses judged across seeds, from loaded runs.

    Args:
        runs: run name (each of :data:`cortexwarp.paper.RUNS`) -> its runs, one per seed,
            in the same seed order for every run (:class:`cortexwarp.figures.Run`).
        patch_center, patch_radius: the perturbed patch (hypothesis 3 compares far from it).
    """
    from .paper import FAR_FROM_PATCH, correlation
    from .stats import paired

    out = []
    seeds = len(runs["skull-m0.002"])
    k = _series(runs, "mean_abs_gaussian_curvature")
    frames = k["skull-m0.002"].shape[1]
    rise = {name: (k[name][:, -1] - k[name][:, 0]) / max(frames - 1, 1) for name in ("skull-m0.002", "noskull-m0.002")}
    ratio = np.where(rise["noskull-m0.002"] > 0, rise["skull-m0.002"] / np.where(rise["noskull-m0.002"] > 0, rise["noskull-m0.002"], 1), np.inf)
    h1 = paired(rise["skull-m0.002"], rise["noskull-m0.002"])
    mean_ratio = float(np.mean(ratio))
    out.append({
        "hypothesis": 1,
        "claim": "the skull's constraint changes folding: with the skull, sulci appear earlier and deeper and "
                 "mean |K| rises much faster",
        "seeds": seeds,
        "ours": {
            "mean_abs_K_rise_per_frame_skull": float(np.mean(rise["skull-m0.002"])),
            "mean_abs_K_rise_per_frame_noskull": float(np.mean(rise["noskull-m0.002"])),
            "ratio_mean_over_seeds": mean_ratio,
            "ratio_per_seed": ratio.tolist(),
        },
        "comparisons": {"rise_skull_minus_noskull": h1},
        "rule": "reproduced if mean |K| rises at least 1.5 times faster with the skull (mean of the per-seed ratios) "
                "and the paired difference of the rises has its 95% interval above 0",
        "verdict": "reproduced" if mean_ratio >= 1.5 and _above_zero(h1) else "not reproduced",
    })

    h = _series(runs, "mean_abs_mean_curvature")
    frames = min(v.shape[1] for v in h.values())
    gain_skull = h["skull-m0.004"][:, :frames] - h["skull-m0.002"][:, :frames]
    gain_free = h["noskull-m0.004"][:, :frames] - h["noskull-m0.002"][:, :frames]

    def at(f):
        return {
            "gain_skull": paired(h["skull-m0.004"][:, f], h["skull-m0.002"][:, f]),
            "gain_skull_minus_gain_noskull": paired(gain_skull[:, f], gain_free[:, f]),
        }

    per_frame = [at(f) for f in range(frames)]
    last = per_frame[-1]
    holds = [f for f, c in enumerate(per_frame) if _above_zero(c["gain_skull"]) and _above_zero(c["gain_skull_minus_gain_noskull"])]
    out.append({
        "hypothesis": 2,
        "claim": "folding depends on the growth rate: m 0.002 -> 0.004 deepens sulci, makes gyri smaller, "
                 "mean |H| 0.31 -> 0.35 with the skull, much less effect without",
        "seeds": seeds,
        "ours": {f"final_mean_abs_H_{name}": float(np.mean(h[name][:, frames - 1])) for name in
                 ("skull-m0.002", "skull-m0.004", "noskull-m0.002", "noskull-m0.004")},
        "comparisons": last,
        "over_frames": {
            "frames": list(range(frames)),
            "gain_skull": {key: [c["gain_skull"][key] for c in per_frame] for key in ("mean_difference", "ci95", "p_value")},
            "gain_skull_minus_gain_noskull": {
                key: [c["gain_skull_minus_gain_noskull"][key] for c in per_frame] for key in ("mean_difference", "ci95", "p_value")},
            "frames_where_reproduced": _spans(holds),
        },
        "rule": "reproduced if mean |H| grows with m with the skull (paired difference m 0.004 - m 0.002, 95% "
                "interval above 0) and by more than without it (difference of the gains, 95% interval above 0); "
                "judged at the last frame, and listed per frame in over_frames",
        "verdict": "reproduced" if _above_zero(last["gain_skull"]) and _above_zero(last["gain_skull_minus_gain_noskull"]) else "not reproduced",
        "verdict_over_frames": f"reproduced at {len(holds)} of {frames} frames",
    })

    correlations: dict[str, list[float]] = {"skull": [], "noskull": []}
    for side in correlations:
        for original, perturbed in zip(runs[f"{side}-m0.002"], runs[f"{side}-perturbed"]):
            if original.mean_curvature.shape[1] != perturbed.mean_curvature.shape[1]:
                raise CortexwarpError(f"{original.folder} and {perturbed.folder}: the original and perturbed runs have different meshes")
            far = np.linalg.norm(original.positions[0] - np.asarray(patch_center), axis=1) > FAR_FROM_PATCH * patch_radius
            correlations[side].append(correlation(original.mean_curvature[-1][far], perturbed.mean_curvature[-1][far]))
    h3 = paired(correlations["skull"], correlations["noskull"])
    mean_skull = float(np.mean(correlations["skull"]))
    out.append({
        "hypothesis": 3,
        "claim": "a small change of initial geometry (a patch pushed about 2 mm in) changes the folding pattern "
                 "over the whole cortex, more so with the skull",
        "seeds": seeds,
        "ours": {
            "far_from_patch": f"vertices more than {FAR_FROM_PATCH:g} patch radii from the patch centre",
            "correlation_of_final_H_skull": mean_skull,
            "correlation_of_final_H_noskull": float(np.mean(correlations["noskull"])),
            "correlation_per_seed_skull": correlations["skull"],
            "correlation_per_seed_noskull": correlations["noskull"],
        },
        "comparisons": {"correlation_skull_minus_noskull": h3},
        "rule": "reproduced if the final H maps far from the patch decorrelate with the skull (mean correlation < 0.9) "
                "and more than without it (paired difference of the correlations, 95% interval below 0)",
        "verdict": "reproduced" if mean_skull < 0.9 and _below_zero(h3) else "not reproduced",
    })
    return out


def reproduce_seeds(
    out,
    seeds: int,
    *,
    device: str | None = None,
    overrides=None,
    scheduler: str | None = None,
    workers: int | None = None,
    batch: int | None = None,
    reuse: bool = False,
    quiet: bool = True,
) -> dict:
    """Run the six paper scenes over ``seeds`` phantom seeds as one sweep into ``out``, write the
    figures and ``summary.json``; return the summary.

    ``out/members/<run>,seed=<s>/`` holds each run, ``out/sweep.csv`` one row per run and seed;
    ``out/seeds.png`` the four measures against frame (mean and 95% interval across seeds per
    run), ``out/hypothesis2.png`` the growth-rate effect over frames with its 95% intervals,
    ``out/figures/contact_sheet.png`` the final surfaces.
    ``reuse``: keep members already completed (resume).
    """
    from . import figures
    from .output import _jsonable, _replace_text
    from .paper import RUNS, scene_dir
    from .sweeps import Member, members_sweep, sweep

    if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1:
        raise CortexwarpError(f"--seeds: must be a whole number of at least 1, got {seeds!r}")
    out = Path(out).absolute()
    fixed = _overrides(overrides)
    if SEED_KEY in fixed:
        raise CortexwarpError(f"-o {SEED_KEY}: --seeds sets the seed of each run; leave it out")
    folder = scene_dir()
    members = [Member(member_name(run, s), folder / f"{run}.toml", {**fixed, SEED_KEY: s}) for run in RUNS for s in range(seeds)]
    result = sweep(
        members_sweep(members, axes={SEED_KEY: list(range(seeds))}), out, scheduler=scheduler, workers=workers, batch=batch,
        device=device, resume=reuse, overwrite=not reuse, quiet=quiet,
    )
    failed = [row["member"] for row in result.rows if row["status"] != "done"]
    summary: dict[str, Any] = {
        "seeds": seeds,
        "overrides": list(overrides or []) if not isinstance(overrides, Mapping) else dict(overrides),
        "date": time.strftime("%Y-%m-%d"),
        "device": None,
        "members_failed": failed,
        "runs": {},
        "hypotheses": None,
    }
    from .stats import mean_interval

    loaded = {}
    for run in RUNS:
        done = [s for s in range(seeds) if member_name(run, s) not in failed]
        loaded[run] = [figures.load_run(out / "members" / member_name(run, s)) for s in done]
        finals = {}
        for name in loaded[run][0].measures if loaded[run] else []:
            mean, low, high = mean_interval([r.measures[name][-1] for r in loaded[run]])
            finals[name] = {"mean": mean, "ci95": [low, high]}
        summary["runs"][run] = {"seeds_done": done, "final_measures": finals}
    info = json.loads((out / "members" / member_name(RUNS[0], 0) / "run.json").read_text()) if not failed else None
    summary["device"] = (info or {}).get("device")
    if not failed:
        scene = members[RUNS.index("skull-perturbed") * seeds].scene()
        perturb = scene.mesh.perturb
        summary["hypotheses"] = hypotheses_across_seeds(loaded, patch_center=perturb.center, patch_radius=perturb.radius)
        figures.seeds_figure(loaded, out / "seeds.png")
        h2 = summary["hypotheses"][1]["over_frames"]
        figures.difference_figure(
            h2["frames"],
            {"mean |H|: m 0.004 - m 0.002, with the skull": h2["gain_skull"],
             "the same with the skull - without it": h2["gain_skull_minus_gain_noskull"]},
            out / "hypothesis2.png",
            title=f"Hypothesis 2 over frames: paired differences across {seeds} seeds, bootstrap 95% intervals",
            ylabel="difference of mean |H| [1/mm]",
        )
    _replace_text(out / "summary.json", json.dumps(_jsonable(_strict(summary)), indent=2, allow_nan=False) + "\n")
    return summary


def _strict(value: Any) -> Any:
    """``value`` with every non-finite number as None (JSON null): a mean over one seed has no interval."""
    if isinstance(value, Mapping):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_strict(v) for v in value]
    if isinstance(value, (float, np.floating)) and not math.isfinite(value):
        return None
    return value
