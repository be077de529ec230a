"""The command end to end on a tiny scene, every output file read back; exit codes; cw.run."""

import csv
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest
import trimesh

import cortexwarp as cw
from cortexwarp.runner import FrameProgress, ProgressBar, resolve_out

FRAMES, STEPS_PER_FRAME, MESH_EVERY = 3, 5, 2
TINY = f"""
[mesh.phantom]
subdivisions = 1

[solver]
frames = {FRAMES}
steps_per_frame = {STEPS_PER_FRAME}

[output]
mesh_every = {MESH_EVERY}
formats = ["vtu", "ply"]
"""
# Stiff springs at twice the explicit stability limit: the run goes unstable in frame 2.
BLOW_UP = ["-o", "model.elastic_stiffness=1e3", "-o", "solver.dt=2.0"]


@pytest.fixture
def tiny(tmp_path):
    """The tiny scene file, in its own folder."""
    path = tmp_path / "scenes" / "tiny.toml"
    path.parent.mkdir()
    path.write_text(TINY)
    return path


def command(args, *, cwd, exe=None):
    """Run the command from ``cwd`` (not the repository)."""
    argv = [exe] if exe else [sys.executable, "-m", "cortexwarp"]
    return subprocess.run(argv + [str(a) for a in args], cwd=cwd, capture_output=True, text=True, timeout=600)


def own_lines(stderr):
    """stderr lines from cortexwarp: Warp's native notice of a missing CUDA driver left out."""
    return [line for line in stderr.splitlines() if not line.startswith("Warp CUDA warning")]


def strict_json(path):
    def no_constant(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(Path(path).read_text(), parse_constant=no_constant)


def reference_frames(scene, device, frames=FRAMES):
    """Positions and measures per frame from the library, stepping as the command does."""
    sim = cw.Simulation(scene, device=device)
    out = []
    for frame in range(frames + 1):
        if frame:
            sim.step(scene.solver.steps_per_frame)
        out.append((sim.step_count, sim.time, sim.positions(), sim.measures(per_vertex=True)))
    return sim, out


def test_command_end_to_end(tiny, tmp_path, device):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out = tmp_path / "out"
    result = command([tiny, "--device", device, "--out", out], cwd=elsewhere)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr

    scene = cw.load_scene(tiny)
    initial = scene.build_mesh()
    sim, ref = reference_frames(scene, device)
    nv, nt = len(initial.vertices), len(initial.faces)
    assert nt == 80

    # frames.h5
    with h5py.File(out / "frames.h5", "r") as f:
        np.testing.assert_array_equal(f["mesh/faces"][()], initial.faces)
        assert f["mesh/faces"].dtype == np.int32
        pos = f["frames/positions"][()]
        assert pos.dtype == np.float32 and pos.shape == (FRAMES + 1, nv, 3)
        # frame 0 is the initial mesh, to the float32 rounding of positions stored relative to its centroid
        ulp = np.spacing(np.float32(np.abs(initial.vertices).max()))
        np.testing.assert_allclose(pos[0], initial.vertices, rtol=0, atol=2 * ulp)
        np.testing.assert_array_equal(f["frames/step"][()], np.arange(FRAMES + 1) * STEPS_PER_FRAME)
        assert f["frames/step"].dtype == np.int64 and f["frames/time"].dtype == np.float64
        np.testing.assert_allclose(f["frames/time"][()], np.arange(FRAMES + 1) * STEPS_PER_FRAME * scene.solver.dt, rtol=1e-12)
        assert not np.allclose(pos[-1], pos[0])  # the surface did move
        curvature = {}
        for name in ("gaussian_curvature", "mean_curvature"):
            curvature[name] = f[f"frames/{name}"][()]
            assert curvature[name].dtype == np.float32 and curvature[name].shape == (FRAMES + 1, nv)
        for name in cw.MEASURE_NAMES:
            assert f[f"measures/{name}"].dtype == np.float64
        measures = {name: f[f"measures/{name}"][()] for name in f["measures"]}
        assert set(cw.MEASURE_NAMES) <= set(measures)
        for frame, (step, t, positions, m) in enumerate(ref):
            np.testing.assert_allclose(pos[frame], positions, rtol=0, atol=1e-4)
            for name in cw.MEASURE_NAMES:
                np.testing.assert_allclose(measures[name][frame], m[name], rtol=1e-6)
            for name in ("gaussian_curvature", "mean_curvature"):
                np.testing.assert_allclose(curvature[name][frame], m[name], rtol=1e-4, atol=1e-6)
        scene_text = f.attrs["scene"]
    assert tomllib.loads(scene_text)["solver"]["steps_per_frame"] == STEPS_PER_FRAME
    resolved = tmp_path / "resolved.toml"
    resolved.write_text(scene_text)
    assert cw.load_scene(resolved) == scene

    # measures.csv
    with open(out / "measures.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0])[:3] == ["frame", "step", "time"] and set(cw.MEASURE_NAMES) <= set(rows[0])
    assert [int(r["frame"]) for r in rows] == list(range(FRAMES + 1))
    assert [int(r["step"]) for r in rows] == [s for s, _, _, _ in ref]
    for r, frame in zip(rows, range(FRAMES + 1)):
        assert float(r["time"]) == pytest.approx(ref[frame][1], rel=1e-12)
        for name in measures:
            assert float(r[name]) == measures[name][frame]

    # series.pvd and its snapshots
    datasets = ET.parse(out / "series.pvd").getroot().find("Collection").findall("DataSet")
    snapshot_frames = [0, 2, 3]
    assert [d.get("file") for d in datasets] == [f"vtu/frame_{i:05d}.vtu" for i in snapshot_frames]
    for d, frame in zip(datasets, snapshot_frames):
        assert float(d.get("timestep")) == pytest.approx(ref[frame][1])
        vtu = meshio.read(out / d.get("file"))
        np.testing.assert_array_equal(vtu.points, pos[frame])
        np.testing.assert_array_equal(vtu.cells_dict["triangle"], initial.faces)
        for name in ("gaussian_curvature", "mean_curvature"):
            np.testing.assert_array_equal(vtu.point_data[name], curvature[name][frame])
        ply = meshio.read(out / f"ply/frame_{frame:05d}.ply")
        np.testing.assert_array_equal(ply.points, pos[frame])

    # final.ply
    final = trimesh.load(out / "final.ply", process=False)
    assert final.vertices.shape == (nv, 3) and final.faces.shape == (nt, 3)
    np.testing.assert_array_equal(final.faces, initial.faces)
    np.testing.assert_allclose(final.vertices, ref[-1][2], rtol=0, atol=1e-4)
    final_curvature = meshio.read(out / "final.ply").point_data
    np.testing.assert_array_equal(final_curvature["mean_curvature"], curvature["mean_curvature"][-1])

    # run.json
    info = strict_json(out / "run.json")
    assert info["status"] == "completed"
    assert info["steps"] == FRAMES * STEPS_PER_FRAME and info["frames_written"] == FRAMES + 1
    assert info["device"]["alias"] == sim.device and info["device"]["name"] == sim.device_name
    assert info["versions"]["cortexwarp"] == cw.__version__
    assert info["versions"]["numpy"] == np.__version__ and info["versions"]["warp"]
    assert info["compile_time"] >= 0 and info["run_time"] > 0
    assert info["wall_time"] == pytest.approx(info["compile_time"] + info["run_time"])
    assert info["scene"] == json.loads(json.dumps(scene.to_dict()))
    assert info["final_measures"] == {name: measures[name][-1] for name in measures}

    # what it printed
    assert str(out) in result.stdout
    for name in cw.MEASURE_NAMES:
        assert name in result.stdout
    progress = [line for line in own_lines(result.stderr) if line.startswith("frame ")]
    assert progress[0].startswith(f"frame 0/{FRAMES}") and progress[-1].startswith(f"frame {FRAMES}/{FRAMES}")
    assert "steps/s" in progress[-1] and "ETA" in progress[-1] and "mean|H|" in progress[-1]


def test_quiet_prints_nothing(tiny, tmp_path, device):
    result = command([tiny, "--device", device, "--out", tmp_path / "out", "--quiet"], cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout == "" and own_lines(result.stderr) == []
    assert strict_json(tmp_path / "out" / "run.json")["status"] == "completed"


def test_without_scene_file_overrides_and_default_folder(tmp_path, device):
    """No SCENE: the built-in scene with -o overrides, into runs/default of the current directory."""
    overrides = [
        "mesh.phantom.subdivisions=1",
        "solver.frames=2",
        "solver.steps_per_frame=3",
        "model.growth_rate=0.004",
        'output.formats=["ply"]',
        "output.mesh_every=5",
    ]
    args = ["--device", device, "-q"] + [x for o in overrides for x in ("-o", o)]
    result = command(args, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    out = tmp_path / "runs" / "default"
    with h5py.File(out / "frames.h5", "r") as f:
        assert f["frames/positions"].shape[0] == 3
        np.testing.assert_array_equal(f["frames/step"][()], [0, 3, 6])
        scene = tomllib.loads(f.attrs["scene"])
    assert scene["model"]["growth_rate"] == 0.004 and scene["mesh"]["phantom"]["subdivisions"] == 1
    assert strict_json(out / "run.json")["scene"]["model"]["growth_rate"] == 0.004
    assert not (out / "series.pvd").exists() and not (out / "vtu").exists()
    assert sorted(p.name for p in (out / "ply").iterdir()) == ["frame_00000.ply", "frame_00002.ply"]


def bad_mesh(tmp_path):
    path = tmp_path / "broken.ply"
    path.write_text("ply\nformat ascii 1.0\nthis is not a mesh\n")
    return path


@pytest.mark.parametrize(
    "case, expect",
    [
        ("unknown key", ["model.growth_rat", "growth_rate"]),
        ("bad value", ["solver.dt"]),
        ("missing scene", ["missing.toml", "not found"]),
        ("bad mesh file", ["broken.ply"]),
        ("bad device", ["cuda:7", "cpu"]),
        ("malformed override", ["KEY=VALUE"]),
        ("mesh outside the skull", ["tiny.toml", "skull", "vertices", 'skull.fit = "shrink"']),
        ("missing mask", ["skull.mask", "nomask.npz"]),
    ],
)
def test_bad_input_exits_2_with_one_line(tiny, tmp_path, device, case, expect):
    out = tmp_path / "out"
    args = {
        "unknown key": [tiny, "-o", "model.growth_rat=0.004"],
        "bad value": [tiny, "-o", "solver.dt=-1"],
        "missing scene": [tmp_path / "missing.toml"],
        "bad mesh file": [tiny, "-o", f"mesh.source={bad_mesh(tmp_path)}"],
        "bad device": [tiny, "--device", "cuda:7"],
        "malformed override": [tiny, "-o", "solver.dt"],
        "mesh outside the skull": [tiny, "-o", "skull.ellipsoid.center=[0, 0, 0]", "-o", "skull.ellipsoid.radii=[20, 20, 20]"],
        "missing mask": [tiny, "-o", f"skull.mask={tmp_path / 'nomask.npz'}"],
    }[case]
    if case != "bad device":
        args += ["--device", device]
    result = command(args + ["--out", out], cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    lines = own_lines(result.stderr)
    assert len(lines) == 1 and lines[0].startswith("cortexwarp: error: "), result.stderr
    for word in expect:
        assert word in lines[0]
    assert "Traceback" not in result.stderr and result.stdout == ""
    assert not out.exists()  # nothing is written for bad input


def first_bad_step(scene, device):
    """The failing step of ``scene`` on ``device`` as the library finds it frame by frame, and its frame."""
    sim = cw.Simulation(scene, device=device)
    with pytest.raises(cw.NumericalError) as caught:
        for _ in range(FRAMES):
            sim.step(scene.solver.steps_per_frame, check=True)
    step = caught.value.step
    frame = math.ceil(step / scene.solver.steps_per_frame)
    assert caught.value.frame == frame
    assert 2 <= frame <= FRAMES  # at least two finished frames to keep
    return step, frame


def test_numerical_failure_exits_3_and_keeps_frames(tiny, tmp_path, device):
    scene = cw.load_scene(tiny, overrides=BLOW_UP[1::2])
    bad_step, bad_frame = first_bad_step(scene, device)

    out = tmp_path / "out"
    result = command([tiny, "--device", device, "--out", out, "-q", *BLOW_UP], cwd=tmp_path)
    assert result.returncode == 3, result.stderr
    lines = own_lines(result.stderr)
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert lines[0].startswith("cortexwarp: error: numerical instability at frame")
    assert f"step {bad_step}" in lines[0] and f"frame {bad_frame}" in lines[0] and str(out) in lines[0]

    with h5py.File(out / "frames.h5", "r") as f:
        pos = f["frames/positions"][()]
        assert pos.shape[0] == bad_frame and np.isfinite(pos).all()
        np.testing.assert_array_equal(f["frames/step"][()], np.arange(bad_frame) * scene.solver.steps_per_frame)
        assert all(f[f"measures/{name}"].shape == (bad_frame,) for name in cw.MEASURE_NAMES)
    with open(out / "measures.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == bad_frame
    info = strict_json(out / "run.json")
    assert info["status"].startswith("failed: numerical instability") and f"step {bad_step}" in info["status"]
    assert info["frames_written"] == bad_frame
    assert not (out / "final.ply").exists()
    assert [d.get("file") for d in ET.parse(out / "series.pvd").getroot().iter("DataSet")] == ["vtu/frame_00000.vtu"]


def test_interrupt_exits_130_and_keeps_frames(tiny, tmp_path, device):
    out = tmp_path / "out"
    args = [sys.executable, "-m", "cortexwarp", tiny, "--device", device, "--out", out, "-q"]
    args += ["-o", "solver.frames=1000000", "-o", "output.mesh_every=1000"]
    proc = subprocess.Popen([str(a) for a in args], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "measures.csv").exists() and len((out / "measures.csv").read_text().splitlines()) >= 4:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()[1]
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert own_lines(stderr) == [f"cortexwarp: interrupted by SIGINT; every finished frame is in {out}"]
    info = strict_json(out / "run.json")
    assert info["status"] == "interrupted" and info["signal"] == "SIGINT"
    with h5py.File(out / "frames.h5", "r") as f:
        n = f["frames/positions"].shape[0]
        assert n == info["frames_written"] >= 3
        assert all(ds.shape[0] == n for group in ("frames", "measures") for ds in f[group].values())
        np.testing.assert_array_equal(f["frames/step"][()], np.arange(n) * STEPS_PER_FRAME)
    with open(out / "measures.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == n
    assert not (out / "final.ply").exists()


def test_console_script(tiny, tmp_path, device):
    exe = shutil.which("cortexwarp") or str(Path(sys.executable).with_name("cortexwarp"))
    assert os.access(exe, os.X_OK), "the cortexwarp console script is not installed"
    result = command([tiny, "--device", device, "--out", tmp_path / "out", "-q"], cwd=tmp_path, exe=exe)
    assert result.returncode == 0, result.stderr
    with h5py.File(tmp_path / "out" / "frames.h5", "r") as f:
        assert f["frames/positions"].shape[0] == FRAMES + 1
    version = command(["--version"], cwd=tmp_path, exe=exe)
    assert version.returncode == 0 and version.stdout.strip() == f"cortexwarp {cw.__version__}"


def test_library_run(tiny, tmp_path, device):
    # This module imported cortexwarp.runner and cortexwarp.cli before: cw.run must be the function.
    assert callable(cw.run), "cw.run is not the function run()"
    scene = cw.load_scene(tiny)
    seen = []
    result = cw.run(scene, out=tmp_path / "lib", device=device, progress=seen.append)
    _, ref = reference_frames(scene, device)
    assert result.out == (tmp_path / "lib").absolute() and result.status == "completed"
    assert result.frames_written == FRAMES + 1 and result.steps == FRAMES * STEPS_PER_FRAME
    assert result.compile_time >= 0 and result.run_time > 0
    assert result.wall_time == pytest.approx(result.compile_time + result.run_time)
    assert set(result.measures) >= set(cw.MEASURE_NAMES)
    for name in cw.MEASURE_NAMES:
        assert result.measures[name] == pytest.approx(ref[-1][3][name], rel=1e-6)
    assert [p.frame for p in seen] == list(range(FRAMES + 1))
    assert [p.step for p in seen] == [s for s, _, _, _ in ref]
    assert all(p.frames == FRAMES for p in seen)
    assert seen[0].steps_per_second is None and all(p.steps_per_second > 0 and p.eta >= 0 for p in seen[1:])
    assert seen[-1].eta == 0
    with h5py.File(result.out / "frames.h5", "r") as f:
        for name in cw.MEASURE_NAMES:
            np.testing.assert_array_equal(f[f"measures/{name}"][()], [p.measures[name] for p in seen])

    failing = scene.with_overrides(BLOW_UP[1::2])
    bad_step, bad_frame = first_bad_step(failing, device)
    with pytest.raises(cw.NumericalError) as caught:
        cw.run(failing, out=tmp_path / "nan", device=device)
    assert (caught.value.step, caught.value.frame) == (bad_step, bad_frame)
    assert f"step {bad_step}" in str(caught.value) and f"frame {bad_frame}" in str(caught.value)
    assert strict_json(tmp_path / "nan" / "run.json")["status"].startswith("failed: numerical instability")


def test_run_folder_resolution(tiny, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_out(cw.Scene()) == tmp_path / "runs" / "default"
    assert resolve_out(cw.load_scene(tiny)) == tmp_path / "runs" / "tiny"
    assert resolve_out(cw.load_scene(tiny), "x/y") == tmp_path / "x" / "y"
    in_file = tmp_path / "scenes" / "with_dir.toml"
    in_file.write_text(TINY + 'dir = "../results/r1"\n')
    assert resolve_out(cw.load_scene(in_file)) == tmp_path / "results" / "r1"


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def _progress(frame, frames=100):
    m = {"area": 1234.5, "mean_abs_mean_curvature": 0.0123}
    return FrameProgress(frame, frames, 10 * frame, 0.5 * frame, m, None if frame == 0 else 1000.0, None if frame == 0 else 90.0)


def test_progress_bar_in_a_log_writes_about_every_tenth():
    log = io.StringIO()
    bar = ProgressBar(log)
    for frame in range(101):
        bar(_progress(frame))
    bar.finish()
    lines = log.getvalue().splitlines()
    assert [int(line.split()[1].split("/")[0]) for line in lines] == list(range(0, 101, 10))
    assert "\r" not in log.getvalue()
    assert "1,000 steps/s" in lines[5] and "ETA 1m30s" in lines[5] and "area 1234.5" in lines[5] and "mean|H| 0.0123" in lines[5]


def test_progress_bar_on_a_terminal_redraws_one_line():
    term = _Terminal()
    bar = ProgressBar(term)
    for frame in range(4):
        bar(_progress(frame, frames=3))
    bar.finish()
    text = term.getvalue()
    assert text.count("\r") == 4 and text.endswith("\n") and text.count("\n") == 1
    assert text.rstrip().split("\r")[-1].startswith("frame 3/3 [####################] 100%")


def test_subcommands_are_dispatched(tmp_path):
    for sub in ("phantom", "reproduce"):
        result = command([sub, "--help"], cwd=tmp_path)
        assert result.returncode == 0 and f"cortexwarp {sub}" in result.stdout
    bad = command(["reproduce", "--only", "skull-m0.003", "--out", tmp_path / "r", "--device", "cpu"], cwd=tmp_path)
    lines = own_lines(bad.stderr)
    assert bad.returncode == 2 and len(lines) == 1 and "skull-m0.003" in lines[0] and "Traceback" not in bad.stderr
