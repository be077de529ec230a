"""frames.h5's commit marker (``frames_committed``): a frame whose datasets were extended and
filled but not committed (a run stopped between the two, or a power cut before the frame was
on the disk) is seen by no reader; the writer forces a frame to the disk before it commits it."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import h5py
import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp import figures, output
from cortexwarp.checkpoint import restart_of
from cortexwarp.errors import CortexwarpError, MeshError, WriteError
from cortexwarp.mesh import FRAMES_COMMITTED, run_frame
from cortexwarp.show import show

FRAMES, SPF = 3, 4


def tiny_scene(frames=FRAMES):
    return cw.Scene(
        mesh={"phantom": {"subdivisions": 1}},
        model={"growth_rate": 0.02},
        solver={"frames": frames, "steps_per_frame": SPF},
        output={"formats": [], "checkpoint_every": 1},
    )


@pytest.fixture(scope="module")
def committed(tmp_path_factory):
    """A finished run of FRAMES + 1 frames, and the same folder with one frame more whose
    datasets were all written (different values) but that was never committed."""
    root = tmp_path_factory.mktemp("commit")
    good = root / "good"
    cw.run(tiny_scene(), out=good, device="cpu")
    torn = root / "torn"
    shutil.copytree(good, torn)
    with h5py.File(torn / "frames.h5", "a") as f:
        assert f.attrs[FRAMES_COMMITTED] == FRAMES + 1
        for group in ("frames", "measures"):
            for ds in f[group].values():
                ds.resize(FRAMES + 2, axis=0)
                ds[FRAMES + 1] = 2 * ds[FRAMES] + 1  # what no committed frame holds
        assert f.attrs[FRAMES_COMMITTED] == FRAMES + 1
    return good, torn


def test_open_run_reads_only_committed_frames(committed):
    good, torn = committed
    with cw.open_run(good) as a, cw.open_run(torn) as b:
        assert len(b) == len(a) == FRAMES + 1
        np.testing.assert_array_equal(b.steps, a.steps)
        np.testing.assert_array_equal(b.times, a.times)
        np.testing.assert_array_equal(np.asarray(b.positions), np.asarray(a.positions))
        np.testing.assert_array_equal(b.positions[-1], a.positions[FRAMES])
        assert set(b.fields) == set(a.fields)
        for name in a.fields:
            np.testing.assert_array_equal(np.asarray(b.fields[name]), np.asarray(a.fields[name]))
        for name in a.measures:
            np.testing.assert_array_equal(b.measures[name], a.measures[name])
        with pytest.raises(IndexError):
            b.positions[FRAMES + 1]


def test_figures_read_only_committed_frames(committed):
    good, torn = committed
    a, b = figures.load_run(good), figures.load_run(torn)
    np.testing.assert_array_equal(b.frames, a.frames)
    np.testing.assert_array_equal(b.steps, a.steps)
    np.testing.assert_array_equal(b.mean_curvature, a.mean_curvature)
    np.testing.assert_array_equal(b.positions[-1], a.positions[-1])
    for name in a.measures:
        np.testing.assert_array_equal(b.measures[name], a.measures[name])


def test_a_restart_starts_from_the_last_committed_frame(committed):
    good, torn = committed
    mesh, frame = run_frame(torn / "frames.h5")
    assert frame == FRAMES
    with cw.open_run(good) as a:
        np.testing.assert_array_equal(mesh.vertices, a.positions[FRAMES].astype(np.float64))
    with pytest.raises(MeshError, match=f"valid: 0 to {FRAMES}"):
        run_frame(torn / "frames.h5", FRAMES + 1)
    scene = cw.Scene(mesh={"source": str(torn / "frames.h5")}, solver={"frames": 1, "steps_per_frame": SPF})
    mesh = scene.build_mesh()
    restart = restart_of(scene, mesh, exact=True)
    assert (restart.frame, restart.step) == (FRAMES, FRAMES * SPF)
    assert restart.checkpoint is not None and restart.checkpoint.frame == FRAMES


def test_show_draws_only_committed_frames(committed, tmp_path):
    good, torn = committed
    a = show(good, tmp_path / "a.png", size=(64, 48), device="cpu")
    b = show(torn, tmp_path / "b.png", size=(64, 48), device="cpu")
    assert a.read_bytes() == b.read_bytes()


def test_resume_drops_an_uncommitted_frame_and_writes_it_again(committed, tmp_path):
    """Extending the run with the uncommitted frame in its file: the frame is written again
    from the checkpoint, and the run is bit for bit one that was never stopped."""
    _, torn = committed
    out = tmp_path / "run"
    shutil.copytree(torn, out)
    cw.run(tiny_scene(FRAMES + 1), out=out, device="cpu", resume=True)
    reference = tmp_path / "reference"
    cw.run(tiny_scene(FRAMES + 1), out=reference, device="cpu")
    with cw.open_run(out) as run, cw.open_run(reference) as ref, h5py.File(out / "frames.h5", "r", locking=False) as f:
        assert len(run) == FRAMES + 2 and f.attrs[FRAMES_COMMITTED] == FRAMES + 2
        assert f["frames/positions"].shape[0] == FRAMES + 2
        np.testing.assert_array_equal(np.asarray(run.positions), np.asarray(ref.positions))
        for name in ref.measures:
            np.testing.assert_array_equal(run.measures[name], ref.measures[name])


def test_resume_refuses_a_checkpoint_past_the_committed_frames(committed, tmp_path):
    good, _ = committed
    out = tmp_path / "run"
    shutil.copytree(good, out)
    with h5py.File(out / "frames.h5", "a") as f:
        f.attrs.modify(FRAMES_COMMITTED, np.int64(FRAMES))  # frame FRAMES never committed
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with pytest.raises(CortexwarpError, match=f"holds {FRAMES} committed frames") as e:
        cw.run(tiny_scene(FRAMES + 1), out=out, device="cpu", resume=True)
    assert "\n" not in str(e.value)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def _writer(out, sim, scene):
    return output.RunWriter(
        out, faces=sim.faces, scene_toml=scene.to_toml(), scene=scene.to_dict(), frames=FRAMES,
        mesh_every=FRAMES, formats=(), device="cpu", device_name=sim.device_name,
    )


def test_each_frame_is_on_the_disk_before_it_is_committed(tmp_path, monkeypatch):
    """At some fsync of each frame's commit the file holds the frame's rows but not yet its
    marker (the rows are forced to the disk first), and at a later one the marker; once the
    commit is done, the marker equals the frames written."""
    seen = []

    def fsync(fd):
        h5 = writer._h5
        seen.append((h5["frames/positions"].shape[0], int(h5.attrs[FRAMES_COMMITTED])))
        real_fsync(fd)

    real_fsync = output.os.fsync
    scene = tiny_scene()
    sim = cw.Simulation(scene, device="cpu")
    writer = _writer(tmp_path / "run", sim, scene)
    monkeypatch.setattr(output.os, "fsync", fsync)
    measures = sim.measures(per_vertex=True)
    for frame in range(FRAMES + 1):
        seen.clear()
        writer.write_frame(step=frame * SPF, time=float(frame), positions=sim.positions(), measures=measures)
        writer.wait_committed()
        first_data = seen.index((frame + 1, frame))  # the frame's rows forced to the disk, not yet committed
        assert (frame + 1, frame + 1) in seen[first_data + 1 :]  # then its marker
        assert writer._h5.attrs[FRAMES_COMMITTED] == frame + 1 == writer.frames_written
    monkeypatch.undo()
    writer.close("completed")


@pytest.mark.parametrize("seen_by", ["the next frame", "close"])
def test_a_commit_that_fails_drops_its_frame_from_every_file(tmp_path, monkeypatch, seen_by):
    """The disk fails while frame 2 is committed: the write after it (or the close) reports it,
    and the run folder holds frames 0 and 1 alone, in frames.h5, measures.csv and run.json."""
    scene = tiny_scene()
    sim = cw.Simulation(scene, device="cpu")
    out = tmp_path / "run"
    writer = _writer(out, sim, scene)
    measures = sim.measures(per_vertex=True)

    def write(frame):
        writer.write_frame(step=frame * SPF, time=float(frame), positions=sim.positions(), measures=measures)

    write(0)
    write(1)
    writer.wait_committed()

    failed = threading.Event()

    def broken(fd):
        failed.set()
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(output.os, "fsync", broken)
    write(2)
    assert failed.wait(30)  # the commit, on the writer's thread, met the failing disk
    monkeypatch.undo()
    with pytest.raises(WriteError, match="frames.h5: cannot write: Input/output error") as e:
        if seen_by == "close":
            writer.close("completed")  # marks the run failed
        else:
            write(3)
    writer.close(f"failed: {e.value}")  # as cw.run closes after a failed write (after close: nothing)
    with cw.open_run(out) as run:
        assert len(run) == 2 and run.status.startswith("failed: ")
        np.testing.assert_array_equal(run.steps, [0, SPF])
    info = json.loads((out / "run.json").read_text())
    assert info["frames_written"] == 2 and info["steps"] == SPF
    assert (out / "measures.csv").read_text().count("\n") == 3  # the header and frames 0 and 1
    with h5py.File(out / "frames.h5", "r", locking=False) as f:
        assert f["frames/positions"].shape[0] == 2 and f.attrs[FRAMES_COMMITTED] == 2


def test_another_process_reads_only_committed_frames_while_a_commit_waits_on_the_disk(tmp_path, monkeypatch):
    """A run whose commit of frame 2 is held at its fsync: its rows are in the file, and a reader
    in another process (cw.open_run, as a running run is read) sees frames 0 and 1 alone."""
    scene = tiny_scene()
    sim = cw.Simulation(scene, device="cpu")
    out = tmp_path / "run"
    writer = _writer(out, sim, scene)
    measures = sim.measures(per_vertex=True)
    for frame in range(2):
        writer.write_frame(step=frame * SPF, time=float(frame), positions=sim.positions(), measures=measures)
    writer.wait_committed()
    held, real_fsync = threading.Event(), output.os.fsync
    monkeypatch.setattr(output.os, "fsync", lambda fd: (held.wait(60), real_fsync(fd)))
    writer.write_frame(step=2 * SPF, time=2.0, positions=sim.positions(), measures=measures)
    try:
        assert writer._h5["frames/positions"].shape[0] == 3
        reader = "import sys, cortexwarp as cw; run = cw.open_run(sys.argv[1]); print(len(run), run.steps.tolist())"
        env = dict(os.environ, PYTHONPATH=str(Path(cw.__file__).parents[1]))
        result = subprocess.run([sys.executable, "-c", reader, str(out)], capture_output=True, text=True, timeout=120, env=env)
        assert result.stdout.split("\n")[0] == f"2 [0, {SPF}]", result.stderr
    finally:
        held.set()
        writer.wait_committed()
        monkeypatch.undo()
        writer.close("completed")
    with cw.open_run(out) as run:
        assert len(run) == 3
