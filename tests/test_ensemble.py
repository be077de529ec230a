"""``cortexwarp reproduce --seeds``: the six paper scenes over two seeds as one sweep on a two-worker
cluster; each hypothesis's paired comparison recomputed from what the member runs wrote."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from cortexwarp import figures
from cortexwarp import reproduce as R
from cortexwarp.ensemble import member_name
from cortexwarp.stats import paired

pytest.importorskip("distributed")

SMALL = ["-o", "mesh.phantom.subdivisions=1", "-o", "solver.frames=3", "-o", "solver.steps_per_frame=4"]


def _strict(path: Path):
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_reproduce_across_seeds(dask_cluster, tmp_path):
    out = tmp_path / "rep"
    code = R.main(["--out", str(out), "--seeds", "2", "--device", "cpu", "--scheduler", dask_cluster[0].scheduler_address, "-q", *SMALL])
    assert code == 0
    summary = _strict(out / "summary.json")
    assert summary["seeds"] == 2 and summary["members_failed"] == []
    with open(out / "sweep.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["scene"], r["mesh.phantom.seed"]) for r in rows] == [(run, str(s)) for run in R.RUNS for s in (0, 1)]
    runs = {run: [figures.load_run(out / "members" / member_name(run, s)) for s in (0, 1)] for run in R.RUNS}
    # The seeds are different phantoms.
    assert not np.array_equal(runs["skull-m0.002"][0].positions[0], runs["skull-m0.002"][1].positions[0])
    h1, h2, h3 = summary["hypotheses"]
    k = {run: np.array([r.measures["mean_abs_gaussian_curvature"] for r in runs[run]]) for run in R.RUNS}
    rise = {run: (k[run][:, -1] - k[run][:, 0]) / 3 for run in ("skull-m0.002", "noskull-m0.002")}
    assert h1["comparisons"]["rise_skull_minus_noskull"] == paired(rise["skull-m0.002"], rise["noskull-m0.002"])
    h = {run: np.array([r.measures["mean_abs_mean_curvature"] for r in runs[run]]) for run in R.RUNS}
    gain = h["skull-m0.004"] - h["skull-m0.002"]
    assert h2["comparisons"]["gain_skull"] == paired(h["skull-m0.004"][:, -1], h["skull-m0.002"][:, -1])
    over = h2["over_frames"]
    assert over["frames"] == [0, 1, 2, 3]
    assert over["gain_skull"]["mean_difference"] == pytest.approx(gain.mean(axis=0).tolist(), abs=0, rel=1e-12)
    for (low, high), mean in zip(over["gain_skull"]["ci95"], over["gain_skull"]["mean_difference"]):
        assert low <= mean <= high
    # Per seed, hypothesis 3's correlations are those of the single-seed judgement.
    perturb = R.scene_dir() / "skull-perturbed.toml"
    patch = __import__("cortexwarp").load_scene(perturb).mesh.perturb
    for s in (0, 1):
        single = R.hypotheses({run: runs[run][s] for run in R.RUNS}, patch_center=patch.center, patch_radius=patch.radius)[2]["ours"]
        assert h3["ours"]["correlation_per_seed_skull"][s] == single["correlation_of_final_H_skull"]
        assert h3["ours"]["correlation_per_seed_noskull"][s] == single["correlation_of_final_H_noskull"]
    for h in (h1, h2, h3):
        assert h["verdict"] in ("reproduced", "not reproduced") and h["rule"] and h["seeds"] == 2
    for name in ("seeds.png", "hypothesis2.png", "figures/contact_sheet.png"):
        assert (out / name).stat().st_size > 10_000, name
    assert summary["runs"]["skull-m0.002"]["final_measures"]["area"]["mean"] == pytest.approx(
        float(np.mean([r.measures["area"][-1] for r in runs["skull-m0.002"]])), rel=1e-12)


def test_seeds_options_are_checked(tmp_path, capsys):
    assert R.main(["--out", str(tmp_path), "--seeds", "0"]) == 2
    assert R.main(["--out", str(tmp_path), "--seeds", "2", "--only", "skull-m0.002"]) == 2
    assert R.main(["--out", str(tmp_path), "--seeds", "2", "-o", "mesh.phantom.seed=3"]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 3 and all(line.startswith("cortexwarp: error: ") for line in lines)
    assert "--seeds" in lines[0] and "--only" in lines[1] and "mesh.phantom.seed" in lines[2]
