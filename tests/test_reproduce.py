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


def _fake_runs(rise_skull, rise_free):
    """Six loaded runs as ``hypotheses`` reads them: mean |K| rising linearly by the given amounts
    per frame, the other measures and the H maps alike in every run."""
    from types import SimpleNamespace

    import numpy as np

    rng = np.random.default_rng(0)
    positions = rng.normal(size=(1, 50, 3)) * 40.0
    H = rng.normal(size=(1, 50))
    runs = {}
    for name in R.RUNS:
        rise = rise_skull if name.startswith("skull") else rise_free
        K = 0.05 + rise * np.arange(5)
        measures = {"mean_abs_gaussian_curvature": K, "mean_abs_mean_curvature": np.full(5, 0.3)}
        runs[name] = SimpleNamespace(measures=measures, mean_curvature=H, positions=positions)
    return runs


@pytest.mark.parametrize(
    "rise_skull, rise_free, verdict",
    [(0.01, 0.01, "not reproduced"), (0.0, 0.0, "not reproduced"), (-0.01, -0.01, "not reproduced"),
     (0.02, 0.01, "reproduced"), (0.01, -0.01, "reproduced"), (0.01, 0.0, "reproduced"), (0.014, 0.01, "not reproduced")],
)
def test_hypothesis_1_is_judged_on_the_rises(rise_skull, rise_free, verdict):
    first = R.hypotheses(_fake_runs(rise_skull, rise_free), patch_center=[0, 0, 0], patch_radius=1.0)[0]
    assert first["verdict"] == verdict
    ratio = first["ours"]["ratio"]
    assert ratio is None if rise_free <= 0 else ratio == pytest.approx(rise_skull / rise_free)
    json.dumps(first, allow_nan=False)  # strict JSON


def test_reproduce_refuses_a_file_as_out_and_reruns_runs_made_with_other_overrides(tmp_path, device):
    (tmp_path / "file").write_text("")
    with pytest.raises(cw.CortexwarpError, match="is a file"):
        R.reproduce(tmp_path / "file", device=device, only=["noskull-m0.002"])
    tiny = ["mesh.phantom.subdivisions=1", "solver.frames=1", "solver.steps_per_frame=2"]
    R.reproduce(tmp_path, device=device, overrides=tiny, only=["noskull-m0.002"])
    folder = tmp_path / "noskull-m0.002"
    with pytest.raises(cw.CortexwarpError, match="--overwrite"):
        R.reproduce(tmp_path, device=device, overrides=tiny, only=["noskull-m0.002"])
    R.reproduce(tmp_path, device=device, overrides=tiny[:2] + ["solver.steps_per_frame=3"], only=["noskull-m0.002"], reuse=True)
    with cw.open_run(folder) as run:
        assert list(run.steps) == [0, 3]  # --reuse ran it again: the steps differ from the run on disk
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["overrides"][-1] == "solver.steps_per_frame=3"
    assert (folder / "measures.png").is_file()


def test_reproduce_help_is_plain_text():
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", "from cortexwarp.cli import main; main(['reproduce', '--help'])"],
                            capture_output=True, text=True, cwd=str(__import__("pathlib").Path(__file__).parent.parent))
    assert result.returncode == 0 and "usage: cortexwarp reproduce" in result.stdout
    assert "``" not in result.stdout and "--overwrite" in result.stdout and "exit status" in result.stdout


@pytest.mark.parametrize("signum", [__import__("signal").SIGINT, __import__("signal").SIGTERM])
def test_reproduce_stops_cleanly_on_a_signal_even_as_a_background_job(tmp_path, monkeypatch, capsys, signum):
    import os
    import signal

    from cortexwarp import runner

    def run(scene, **kwargs):
        os.kill(os.getpid(), signum)
        raise AssertionError("the signal did not stop the run")

    monkeypatch.setattr(runner, "run", run)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as the shell starts a job with &
    try:
        code = R.main(["--out", str(tmp_path), "--device", "cpu", "--only", "noskull-m0.002", "-q"])
    finally:
        signal.signal(signal.SIGINT, previous)
    err = capsys.readouterr().err.splitlines()
    name = signal.Signals(signum).name
    assert code == 128 + signum and len(err) == 1 and err[0].startswith(f"cortexwarp reproduce: interrupted by {name}")
