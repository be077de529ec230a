"""The run folder writer on synthetic frames: layout, dtypes, flush-as-you-go, endings."""

import csv
import json
import socket
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest

from cortexwarp.errors import CortexwarpError, WriteError
from cortexwarp.output import RunWriter, run_status

# An octahedron: 6 vertices, 8 outward-oriented triangles.
VERTICES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
FACES = np.array(
    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], dtype=np.int32
)
NAMES = ("area", "mean_abs_gaussian_curvature", "mean_abs_mean_curvature", "gyrification_index", "skull_violations")
SCENE_TOML = '[solver]\ndt = 0.05\nframes = 4\n\n[model]\nelastic_relaxation_time = inf\n'
SCENE = {"solver": {"dt": 0.05, "frames": 4}, "model": {"elastic_relaxation_time": float("inf")}, "mesh": {"source": Path("a/b.ply")}}
STEPS_PER_FRAME = 7
DT = 0.05


def frame_data(i):
    """Synthetic frame i: distinct positions, curvatures (one NaN), measures and counters."""
    rng = np.random.default_rng(i)
    positions = VERTICES * (1.0 + 0.1 * i) + rng.normal(scale=1e-3, size=VERTICES.shape)
    k = rng.normal(size=6).astype(np.float32)
    k[i % 6] = np.nan
    h = rng.normal(size=6).astype(np.float32)
    measures = {name: float(rng.normal()) for name in NAMES}
    measures["skull_violations"] = float(i)
    measures["gaussian_curvature"] = k
    measures["mean_curvature"] = h
    return i * STEPS_PER_FRAME, i * STEPS_PER_FRAME * DT, positions, measures


def make_writer(out, *, frames=4, mesh_every=2, formats=("vtu", "ply"), overwrite=False):
    return RunWriter(
        out,
        faces=FACES,
        scene_toml=SCENE_TOML,
        scene=SCENE,
        frames=frames,
        mesh_every=mesh_every,
        formats=formats,
        device="cpu",
        device_name="test cpu",
        overwrite=overwrite,
    )


def write_frames(writer, n):
    for i in range(n):
        step, time, positions, measures = frame_data(i)
        writer.write_frame(step=step, time=time, positions=positions, measures=measures)


def strict_json(path):
    def no_constant(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(Path(path).read_text(), parse_constant=no_constant)


def pvd_files(out):
    root = ET.parse(out / "series.pvd").getroot()
    assert root.tag == "VTKFile" and root.get("type") == "Collection"
    sets = root.find("Collection").findall("DataSet")
    return [(float(d.get("timestep")), d.get("file")) for d in sets]


def check_frames(out, n):
    """frames.h5 holds exactly the first n synthetic frames, with the contract's dtypes and shapes."""
    with h5py.File(out / "frames.h5", "r", locking=False) as f:
        assert f.attrs["scene"] == SCENE_TOML
        assert f["mesh/faces"].dtype == np.int32 and f["mesh/faces"].shape == (8, 3)
        np.testing.assert_array_equal(f["mesh/faces"][()], FACES)
        pos = f["frames/positions"]
        assert pos.dtype == np.float32 and pos.shape == (n, 6, 3)
        assert pos.maxshape == (None, 6, 3) and pos.chunks == (1, 6, 3)
        assert f["frames/step"].dtype == np.int64 and f["frames/step"].shape == (n,)
        assert f["frames/time"].dtype == np.float64 and f["frames/time"].shape == (n,)
        for name in ("gaussian_curvature", "mean_curvature"):
            assert f[f"frames/{name}"].dtype == np.float32 and f[f"frames/{name}"].shape == (n, 6)
        assert sorted(f["measures"]) == sorted(NAMES)
        for name in NAMES:
            assert f[f"measures/{name}"].dtype == np.float64 and f[f"measures/{name}"].shape == (n,)
        for i in range(n):
            step, time, positions, measures = frame_data(i)
            np.testing.assert_array_equal(pos[i], positions.astype(np.float32))
            assert f["frames/step"][i] == step
            assert f["frames/time"][i] == time
            np.testing.assert_array_equal(f["frames/gaussian_curvature"][i], measures["gaussian_curvature"])
            np.testing.assert_array_equal(f["frames/mean_curvature"][i], measures["mean_curvature"])
            for name in NAMES:
                assert f[f"measures/{name}"][i] == measures[name]


def check_csv(out, n):
    with open(out / "measures.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["frame", "step", "time", *NAMES]
    assert len(rows) == n + 1
    for i, row in enumerate(rows[1:]):
        step, time, _, measures = frame_data(i)
        assert int(row[0]) == i and int(row[1]) == step and float(row[2]) == time
        assert [float(x) for x in row[3:]] == [measures[name] for name in NAMES]


def test_completed_run_writes_every_file(tmp_path):
    out = tmp_path / "deep" / "run"
    writer = make_writer(out)
    write_frames(writer, 5)
    writer.close("completed", compile_time=1.5, run_time=2.5, wall_time=4.0)

    check_frames(out, 5)
    check_csv(out, 5)

    snapshots = pvd_files(out)
    assert snapshots == [(0.0, "vtu/frame_00000.vtu"), (2 * STEPS_PER_FRAME * DT, "vtu/frame_00002.vtu"), (4 * STEPS_PER_FRAME * DT, "vtu/frame_00004.vtu")]
    for i in (0, 2, 4):
        _, _, positions, measures = frame_data(i)
        for mesh in (meshio.read(out / f"vtu/frame_{i:05d}.vtu"), meshio.read(out / f"ply/frame_{i:05d}.ply")):
            np.testing.assert_allclose(mesh.points, positions, rtol=1e-6)
            np.testing.assert_array_equal(mesh.cells_dict["triangle"], FACES)
            for name in ("gaussian_curvature", "mean_curvature"):
                np.testing.assert_array_equal(mesh.point_data[name], measures[name])
    assert sorted(p.name for p in (out / "vtu").iterdir()) == ["frame_00000.vtu", "frame_00002.vtu", "frame_00004.vtu"]
    assert sorted(p.name for p in (out / "ply").iterdir()) == ["frame_00000.ply", "frame_00002.ply", "frame_00004.ply"]

    final = meshio.read(out / "final.ply")
    _, _, positions, measures = frame_data(4)
    np.testing.assert_array_equal(final.points, positions)  # float64, exact
    np.testing.assert_array_equal(final.point_data["mean_curvature"], measures["mean_curvature"])

    info = strict_json(out / "run.json")
    assert info["status"] == "completed"
    assert info["frames_written"] == 5 and info["steps"] == 4 * STEPS_PER_FRAME
    assert (info["compile_time"], info["run_time"], info["wall_time"]) == (1.5, 2.5, 4.0)
    assert info["device"] == {"alias": "cpu", "name": "test cpu"}
    assert set(info["versions"]) >= {"cortexwarp", "warp", "numpy", "python"}
    assert info["versions"]["numpy"] == np.__version__
    assert info["scene"] == {"solver": {"dt": 0.05, "frames": 4}, "model": {"elastic_relaxation_time": "inf"}, "mesh": {"source": "a/b.ply"}}
    assert info["final_measures"] == {name: frame_data(4)[3][name] for name in NAMES}
    assert info["started"] and info["finished"]


def test_last_frame_always_snapshotted(tmp_path):
    writer = make_writer(tmp_path, frames=3, mesh_every=2, formats=("vtu",))
    write_frames(writer, 4)
    writer.close("completed")
    assert [rel for _, rel in pvd_files(tmp_path)] == ["vtu/frame_00000.vtu", "vtu/frame_00002.vtu", "vtu/frame_00003.vtu"]
    assert not (tmp_path / "ply").exists()


def test_no_snapshot_formats(tmp_path):
    writer = make_writer(tmp_path, formats=())
    write_frames(writer, 5)
    writer.close("completed")
    assert not (tmp_path / "series.pvd").exists() and not (tmp_path / "vtu").exists()
    assert (tmp_path / "final.ply").exists()


def test_run_json_says_running_from_the_start(tmp_path):
    writer = make_writer(tmp_path)
    info = strict_json(tmp_path / "run.json")
    assert info["status"] == "running" and info["frames_written"] == 0
    write_frames(writer, 1)
    writer.close("completed")


def test_readable_while_writing_and_after_a_crash(tmp_path):
    """A writer process holds the files after 3 frames, then dies without closing them."""
    script = textwrap.dedent(
        f"""
        import os, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from pathlib import Path
        from test_output import make_writer, write_frames
        writer = make_writer(Path({str(tmp_path)!r}))
        write_frames(writer, 3)
        print("ready", flush=True)
        sys.stdin.readline()
        os._exit(1)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        check_frames(tmp_path, 3)  # while the writer still holds frames.h5
        check_csv(tmp_path, 3)
        info = strict_json(tmp_path / "run.json")
        assert info["pid"] == proc.pid and info["host"] == socket.gethostname()
        assert run_status(tmp_path) == "running"
        assert [rel for _, rel in pvd_files(tmp_path)] == ["vtu/frame_00000.vtu", "vtu/frame_00002.vtu"]
    finally:
        proc.stdin.close()
        assert proc.wait(timeout=60) == 1
    check_frames(tmp_path, 3)
    check_csv(tmp_path, 3)
    assert strict_json(tmp_path / "run.json")["status"] == "running"
    assert run_status(tmp_path) == "killed"  # run.json says running, its process is gone
    assert not (tmp_path / "final.ply").exists()
    resumed = RunWriter(
        tmp_path, faces=FACES, scene_toml=SCENE_TOML, scene=SCENE, frames=4, mesh_every=2, formats=("vtu",),
        device="cpu", device_name="test cpu", resume_frame=1,
    )
    resumed.close("interrupted")
    assert strict_json(tmp_path / "run.json")["resumed"][-1]["after"] == "killed"  # --resume says how the run before ended
    assert "the run before was killed" in (tmp_path / "run.log").read_text()


@pytest.mark.parametrize(
    "error, status", [(RuntimeError("solver diverged"), "failed: solver diverged"), (KeyboardInterrupt(), "interrupted")]
)
def test_failed_or_interrupted_run_keeps_finished_frames(tmp_path, error, status):
    with pytest.raises(type(error)):
        with make_writer(tmp_path) as writer:
            write_frames(writer, 3)
            raise error
    check_frames(tmp_path, 3)
    check_csv(tmp_path, 3)
    info = strict_json(tmp_path / "run.json")
    assert info["status"] == status and info["frames_written"] == 3 and info["steps"] == 2 * STEPS_PER_FRAME
    assert not (tmp_path / "final.ply").exists()


@pytest.mark.parametrize("cut", ["_h5", "_csv_file"])
def test_frame_cut_off_midway_is_dropped(tmp_path, cut):
    """An interrupt while a frame is being written (frames.h5 grown, or its csv line
    written, but not flushed) leaves exactly the finished frames in both files."""
    writer = make_writer(tmp_path)
    write_frames(writer, 2)
    writer.wait_committed()  # the last frame's commit flushes on its own thread

    def interrupted_flush():
        raise KeyboardInterrupt

    target = getattr(writer, cut)
    target.flush = interrupted_flush
    with pytest.raises(KeyboardInterrupt):
        write_frames(writer, 1)
    del target.flush
    writer.close("interrupted")
    check_frames(tmp_path, 2)
    check_csv(tmp_path, 2)
    assert strict_json(tmp_path / "run.json")["frames_written"] == 2


def test_an_earlier_run_is_refused_without_overwrite_and_touches_nothing(tmp_path):
    with make_writer(tmp_path) as first:
        write_frames(first, 5)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    with pytest.raises(CortexwarpError) as caught:
        make_writer(tmp_path)
    assert "--overwrite" in str(caught.value) and "completed" in str(caught.value) and str(tmp_path) in str(caught.value)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


def test_overwrite_replaces_only_the_earlier_runs_files_once_the_new_one_has_frames(tmp_path):
    with make_writer(tmp_path) as first:
        write_frames(first, 5)  # snapshots 0, 2, 4 and final.ply
    (tmp_path / "vtu" / "notes.txt").write_text("keep")
    (tmp_path / "mine.txt").write_text("keep")
    # A notebook holding the old run open (HDF5's own file lock included), in another process.
    hold = "import h5py, sys; f = h5py.File(sys.argv[1], 'r'); n = f['frames/positions'].shape[0]; print(n, flush=True); sys.stdin.readline(); print(f['frames/positions'][:].shape[0])"
    reader = subprocess.Popen([sys.executable, "-c", hold, str(tmp_path / "frames.h5")], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert reader.stdout.readline().strip() == "5"
    second = make_writer(tmp_path, frames=1, mesh_every=1, overwrite=True)
    write_frames(second, 1)
    check_frames(tmp_path, 5)  # while it runs, the old run is whole where it was
    assert strict_json(tmp_path / "run.json")["status"] == "completed"
    second.close("interrupted")
    check_frames(tmp_path, 1)
    assert strict_json(tmp_path / "run.json")["status"] == "interrupted"
    assert sorted(p.name for p in (tmp_path / "vtu").iterdir()) == ["frame_00000.vtu", "notes.txt"]
    assert not (tmp_path / "final.ply").exists() and not (tmp_path / "ply" / "frame_00004.ply").exists()
    assert (tmp_path / "mine.txt").read_text() == "keep" and (tmp_path / "vtu" / "notes.txt").read_text() == "keep"
    out, _ = reader.communicate("\n", timeout=60)
    assert reader.returncode == 0 and out.strip() == "5"  # the reader still reads the old run whole
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


@pytest.mark.parametrize("frames_written", [0, 2])
def test_a_replacing_run_that_fails_to_write_leaves_the_earlier_run_whole(tmp_path, monkeypatch, frames_written):
    with make_writer(tmp_path) as first:
        write_frames(first, 5)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    second = make_writer(tmp_path, overwrite=True)
    write_frames(second, frames_written)
    monkeypatch.setattr(second._h5, "flush", lambda: (_ for _ in ()).throw(OSError(28, "No space left on device")))
    with pytest.raises(WriteError, match="frames.h5: cannot write: no space left"):
        write_frames(second, 1)
    second.close(f"failed: {second._write_error}")
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


def test_unwritable_folder_is_a_clear_error(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(CortexwarpError, match="cannot write the run folder"):
        make_writer(tmp_path / "file" / "run")


def test_measure_names_must_not_change(tmp_path):
    writer = make_writer(tmp_path)
    write_frames(writer, 1)
    step, time, positions, measures = frame_data(1)
    del measures["skull_violations"]
    with pytest.raises(ValueError, match="skull_violations"):
        writer.write_frame(step=step, time=time, positions=positions, measures=measures)
    measures = dict(frame_data(1)[3], gaussian_curvature=np.zeros(5))
    with pytest.raises(ValueError, match="gaussian_curvature"):
        writer.write_frame(step=step, time=time, positions=positions, measures=measures)
    writer.close("failed: test")
    check_frames(tmp_path, 1)


def test_a_second_run_into_a_folder_being_written_is_refused_and_touches_nothing(tmp_path):
    out = tmp_path / "run"
    first = make_writer(out)
    write_frames(first, 3)
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    with pytest.raises(CortexwarpError) as caught:
        make_writer(out)
    assert "another run is writing" in str(caught.value) and str(out) in str(caught.value)
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    first.close("completed")  # the first run ends unharmed
    check_frames(out, 3)
    assert not (out / ".lock").exists()
    make_writer(out, overwrite=True).close("completed")  # free again once it is done
