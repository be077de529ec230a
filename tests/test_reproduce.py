"""``cortexwarp reproduce`` end to end on a small phantom and few frames: every run folder, figure
and summary entry is there (the full-size claims are checked by running the command)."""

import json

import pytest

import cortexwarp as cw
from cortexwarp import reproduce as R

SMALL = ["mesh.phantom.subdivisions=2", "solver.frames=4", "solver.steps_per_frame=5"]


def test_reproduce_writes_every_run_figure_and_verdict(device, tmp_path):
    summary = R.reproduce(tmp_path, device=device, overrides=SMALL)
    for name in R.RUNS:
        folder = tmp_path / name
        for file in ("frames.h5", "measures.csv", "run.json", "measures.png", "final.ply"):
            assert (folder / file).is_file(), f"{name}/{file}"
        assert set(summary["runs"][name]["final_measures"]) >= set(cw.MEASURE_NAMES)
    for figure in ("figure3.png", "figure4.png", "figure5.png", "figure6.png"):
        assert (tmp_path / figure).stat().st_size > 10_000
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["runs"].keys() == set(R.RUNS)
    assert [h["hypothesis"] for h in on_disk["hypotheses"]] == [1, 2, 3]
    for h in on_disk["hypotheses"]:
        assert h["claim"] and h["rule"] and h["verdict"] in ("reproduced", "not reproduced")
        assert all(isinstance(v, (int, float, str)) for v in h["ours"].values())
    # --reuse keeps completed runs (resuming, or runs made side by side) and gives the same summary.
    stamps = {name: (tmp_path / name / "frames.h5").stat().st_mtime_ns for name in R.RUNS}
    again = R.reproduce(tmp_path, device=device, overrides=SMALL, reuse=True)
    assert stamps == {name: (tmp_path / name / "frames.h5").stat().st_mtime_ns for name in R.RUNS}
    assert again["hypotheses"] == summary["hypotheses"]
    # The skull runs kept the rules on every frame.
    for name in ("skull-m0.002", "skull-perturbed"):
        assert on_disk["runs"][name]["final_measures"]["skull_violations"] == 0
        assert on_disk["runs"][name]["final_measures"]["self_intersections"] == 0


def test_every_paper_scene_has_the_papers_parameters():
    for name in R.RUNS:
        scene = cw.load_scene(R.scene_dir() / f"{name}.toml")
        m, s = scene.model, scene.solver
        assert (m.elastic_stiffness, m.elastic_relaxation_time, m.bending_stiffness, m.bending_relaxation_time) == (1, 1000, 5, 1000)
        assert m.carrying_capacity == 3 and s.dt == 0.05 and s.frames == 200 and s.steps_per_frame == 100
        assert m.growth_rate == (0.004 if "m0.004" in name else 0.002)
        assert (scene.skull is not None) == name.startswith("skull")
        assert scene.self_intersection is not None and scene.self_intersection.enabled
        assert (scene.mesh.perturb is not None) == name.endswith("perturbed")


def test_unknown_run_is_a_clear_error(tmp_path):
    with pytest.raises(cw.CortexwarpError) as caught:
        R.reproduce(tmp_path, only=["skull-m0.003"])
    assert "skull-m0.003" in str(caught.value) and "skull-m0.002" in str(caught.value)
