"""The command never destroys a run folder, ends cleanly on every stop signal, and fails in one
line on a full disk: each case on what the run left on disk."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp import cli, output
from cortexwarp.errors import WriteError

TINY = ["-o", "mesh.phantom.subdivisions=1", "-o", "solver.frames=2", "-o", "solver.steps_per_frame=3"]
REPO = Path(__file__).resolve().parent.parent


def main(args, capsys):
    """The command in this process: (exit status, stderr lines)."""
    code = cli.main([str(a) for a in args])
    return code, capsys.readouterr().err.splitlines()


def snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_finished_run_is_replaced_only_with_overwrite(tmp_path, device, capsys):
    out = tmp_path / "R"
    assert main(["--device", device, "-q", "--out", out, *TINY], capsys) == (0, [])
    before = snapshot(out)
    assert {"frames.h5", "measures.png", "run.log", "final.ply"} <= {str(p) for p in before}
    code, err = main(["--device", device, "-q", "--out", out, *TINY, "-o", "solver.frames=1"], capsys)
    assert code == 2 and len(err) == 1 and "--overwrite" in err[0] and str(out) in err[0]
    assert snapshot(out) == before
    code, err = main(["--device", device, "-q", "--out", out, *TINY, "-o", "solver.frames=1", "--overwrite"], capsys)
    assert (code, err) == (0, [])
    with cw.open_run(out) as run:
        assert len(run) == 2 and run.status == "completed"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_an_empty_out_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "final.ply").write_text("mine")
    code, err = main(["--device", "cpu", "-q", "--out", "", *TINY], capsys)
    assert code == 2 and len(err) == 1 and "--out" in err[0] and "empty" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["final.ply"]


def test_a_full_disk_is_one_line_exit_1_and_keeps_every_frame(tmp_path, device, monkeypatch, capsys):
    # The disk fills after three frames: the fourth is refused before HDF5 touches it.
    out = tmp_path / "R"
    real = shutil.disk_usage
    writes = []

    def usage(path):
        writes.append(path)
        total, used, free = real(path)
        return type(real(path))(total, used, free if len(writes) <= 3 else 1000)

    monkeypatch.setattr(output.shutil, "disk_usage", usage)
    code, err = main(["--device", device, "-q", "--out", out, *TINY, "-o", "solver.frames=6"], capsys)
    assert code == 1 and len(err) == 1, err
    assert err[0].startswith(f"cortexwarp: error: {out / 'frames.h5'}: cannot write frame 3: no space left on the device")
    info = json.loads((out / "run.json").read_text())
    assert info["status"].startswith("failed: ") and "no space left" in info["status"] and info["frames_written"] == 3
    with cw.open_run(out) as run:
        assert len(run) == 3 and np.isfinite(run.positions[2]).all()
        np.testing.assert_array_equal(run.steps, [0, 3, 6])
    assert len((out / "measures.csv").read_text().splitlines()) == 4
    assert not (out / ".reserve").exists() and not (out / ".lock").exists()


def test_a_real_full_disk(tmp_path, device, capsys):
    # A 2 MiB tmpfs where this test may mount one (root on Linux); elsewhere the patched test above stands.
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        args = ["--device", device, "-q", "--out", disk / "R", *TINY, "-o", "mesh.phantom.subdivisions=3"]
        code, err = main(args + ["-o", "solver.frames=400", "-o", "solver.steps_per_frame=1", "-o", "output.mesh_every=1"], capsys)
        assert code == 1 and len(err) == 1 and "no space left on the device" in err[0], err
        info = json.loads((disk / "R" / "run.json").read_text())
        with cw.open_run(disk / "R") as run:
            assert info["status"].startswith("failed: ") and 3 <= len(run) == info["frames_written"] < 401
            assert np.isfinite(run.positions[-1]).all()
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_write_errors_name_the_file(tmp_path):
    writer = output.RunWriter(
        tmp_path, faces=np.array([[0, 1, 2]]), scene_toml="", scene={}, frames=1, mesh_every=1, formats=("vtu",),
        device="cpu", device_name="cpu",
    )
    measures = {"gaussian_curvature": np.zeros(3), "mean_curvature": np.zeros(3), "area": 1.0}
    writer.write_frame(step=0, time=0.0, positions=np.eye(3), measures=measures)

    def fail(*args, **kwargs):
        raise OSError(5, "Input/output error")

    writer._csv_file.flush = fail
    with pytest.raises(WriteError, match=r"measures.csv: cannot write: Input/output error") as caught:
        writer.write_frame(step=1, time=1.0, positions=np.eye(3), measures=measures)
    assert caught.value.exit_code == 1
    del writer._csv_file.flush
    writer.close(f"failed: {caught.value}")
    with cw.open_run(tmp_path) as run:
        assert len(run) == 1 and run.status.startswith("failed: ")


def _start(args, tmp_path, **kwargs):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    argv = [sys.executable, "-m", "cortexwarp", *map(str, args)]
    return subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def _wait_for_frames(proc, csv, n, timeout=300):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if csv.exists() and len(csv.read_text().splitlines()) > n:
            return
        time.sleep(0.05)
    raise AssertionError(proc.communicate()[1])


def _check_interrupted(out, name):
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "interrupted" and info["signal"] == name and info["frames_written"] >= 3
    with h5py.File(out / "frames.h5", "r") as f:
        n = f["frames/positions"].shape[0]
        assert n == info["frames_written"]
        assert all(ds.shape[0] == n for group in ("frames", "measures") for ds in f[group].values())
    assert len((out / "measures.csv").read_text().splitlines()) == n + 1
    assert (out / "measures.png").is_file() and "ended: interrupted by " + name in (out / "run.log").read_text()
    assert output.run_status(out) == "interrupted"


@pytest.mark.parametrize("signum, background", [(signal.SIGTERM, False), (signal.SIGHUP, False), (signal.SIGINT, True)])
def test_every_stop_signal_ends_the_run_cleanly(tmp_path, device, monkeypatch, capsys, signum, background):
    # The signal arrives while frame 3 is being written (held back until it is whole), in this
    # process; SIGINT as a background job gets it: ignored by the parent.
    from cortexwarp import runner, signals

    write = runner._write_frame

    def write_and_signal(writer, sim):
        if writer.frames_written == 3:
            with signals.deferred():  # as if the signal came while frame 3 is written
                os.kill(os.getpid(), signum)
                return write(writer, sim)
        return write(writer, sim)

    monkeypatch.setattr(runner, "_write_frame", write_and_signal)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if background else None
    try:
        out = tmp_path / "R"
        code, err = main(["--device", device, "-q", "--out", out, *TINY, "-o", "solver.frames=50"], capsys)
    finally:
        if background:
            signal.signal(signal.SIGINT, previous)
    name = signal.Signals(signum).name
    assert code == 128 + signum and err == [f"cortexwarp: interrupted by {name}; every finished frame is in {out}"]
    _check_interrupted(out, name)
    assert json.loads((out / "run.json").read_text())["frames_written"] == 4
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the command put the handlers back


def test_sigterm_from_a_scheduler(tmp_path, device):
    out = tmp_path / "R"
    args = ["--device", device, "-q", "--out", out, *TINY, "-o", "solver.frames=1000000", "-o", "output.mesh_every=1000"]
    proc = _start(args, tmp_path)
    try:
        _wait_for_frames(proc, out / "measures.csv", 3)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    lines = [line for line in stderr.splitlines() if not line.startswith("Warp CUDA warning")]
    assert proc.returncode == 143 and lines == [f"cortexwarp: interrupted by SIGTERM; every finished frame is in {out}"]
    _check_interrupted(out, "SIGTERM")


@pytest.mark.parametrize("command", ["fit", "sweep"])
def test_fit_and_sweep_end_on_sigterm_like_a_run(tmp_path, monkeypatch, capsys, command):
    # The scheduler's SIGTERM while the work runs: one line, exit status 143, as for a run.
    from cortexwarp import fit, sweeps

    def stopped(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("SIGTERM did not stop the command")

    if command == "fit":
        monkeypatch.setattr(fit, "load_fit", lambda path: None)
        monkeypatch.setattr(fit, "fit", stopped)
        argv = ["fit", str(tmp_path / "fit.toml"), "--out", str(tmp_path / "F"), "--device", "cpu", "-q"]
    else:
        monkeypatch.setattr(sweeps, "sweep", stopped)
        argv = ["sweep", str(tmp_path / "sweep.toml"), "--out", str(tmp_path / "S"), "-q"]
    code, err = main(argv, capsys)
    assert code == 143 and len(err) == 1 and err[0].startswith("cortexwarp: interrupted by SIGTERM")
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def _slow_hulls(monkeypatch, threads: int, seconds: float = 0.05):
    """Hulls slower than a frame's steps, on ``threads`` host threads: the regime of a fast GPU."""
    from cortexwarp import measure, runner

    hull = measure._gyrification_index

    def slow(area, positions):
        time.sleep(seconds)
        return hull(area, positions)

    monkeypatch.setattr(measure, "_gyrification_index", slow)
    monkeypatch.setattr(runner, "hull_threads", lambda: threads)


def test_slow_hulls_run_ahead_and_every_frame_is_written_in_order(tmp_path, device, monkeypatch):
    # Where a hull takes longer than a frame's steps, the run keeps several hulls going and
    # writes each frame once its hull is done, at most hull_threads frames late: the files are
    # those of a run that waits for each hull, and the progress reports each frame in order.
    scene = cw.load_scene(REPO / "scenes" / "phantom.toml", overrides={
        "mesh.phantom.subdivisions": 1, "solver.frames": 8, "solver.steps_per_frame": 2,
    })
    cw.run(scene, out=tmp_path / "plain", device=device)
    _slow_hulls(monkeypatch, threads=3)
    stepped, lags, written = [0], [], []
    begin = cw.Simulation.begin_step

    def counting(self, n):
        stepped[0] += 1  # frames whose steps have started
        return begin(self, n)

    def progress(p):
        written.append(p.frame)
        lags.append(stepped[0] - p.frame)

    monkeypatch.setattr(cw.Simulation, "begin_step", counting)
    cw.run(scene, out=tmp_path / "ahead", device=device, progress=progress)
    assert written == list(range(9))
    assert 2 <= max(lags) <= 3  # frames written during later frames' steps, at most hull_threads late
    with h5py.File(tmp_path / "plain" / "frames.h5") as a, h5py.File(tmp_path / "ahead" / "frames.h5") as b:
        np.testing.assert_array_equal(a["frames/positions"][()], b["frames/positions"][()])
        for name in cw.MEASURE_NAMES:
            np.testing.assert_array_equal(a[f"measures/{name}"][()], b[f"measures/{name}"][()])
    assert (tmp_path / "plain" / "measures.csv").read_bytes() == (tmp_path / "ahead" / "measures.csv").read_bytes()


def test_a_run_stopped_with_hulls_pending_writes_every_frame_it_finished(tmp_path, device, monkeypatch):
    scene = cw.load_scene(REPO / "scenes" / "phantom.toml", overrides={
        "mesh.phantom.subdivisions": 1, "solver.frames": 8, "solver.steps_per_frame": 2,
    })
    _slow_hulls(monkeypatch, threads=3)
    calls = [0]
    begin = cw.Simulation.begin_step

    def interrupted(self, n):
        calls[0] += 1
        if calls[0] == 6:
            raise KeyboardInterrupt
        return begin(self, n)

    monkeypatch.setattr(cw.Simulation, "begin_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        cw.run(scene, out=tmp_path / "out", device=device)
    with h5py.File(tmp_path / "out" / "frames.h5") as f:
        np.testing.assert_array_equal(f["frames/step"][()], np.arange(6) * 2)  # frames 0-5: all that were stepped
        assert np.isfinite(f["measures/gyrification_index"][()]).all()
    assert json.loads((tmp_path / "out" / "run.json").read_text())["status"] == "interrupted"
