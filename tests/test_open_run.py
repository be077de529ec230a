"""cw.open_run: a run folder read back matches what the simulation computed, frame by frame."""

import csv

import h5py
import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp.errors import CortexwarpError

FRAMES, STEPS_PER_FRAME = 3, 4


def tiny_scene():
    return cw.Scene(
        mesh={"phantom": {"subdivisions": 1}},
        solver={"frames": FRAMES, "steps_per_frame": STEPS_PER_FRAME},
        output={"formats": []},
    )


def test_open_run_gives_back_every_frame(tmp_path, device):
    scene = tiny_scene()
    out = tmp_path / "run"
    cw.run(scene, out=out, device=device)
    sim = cw.Simulation(scene, device=device)
    with cw.open_run(out) as run:
        assert run.status == "completed" and len(run) == FRAMES + 1
        assert run.scene == scene
        np.testing.assert_array_equal(run.faces, sim.faces)
        np.testing.assert_array_equal(run.steps, np.arange(FRAMES + 1) * STEPS_PER_FRAME)
        np.testing.assert_array_equal(run.times, run.steps * scene.solver.dt)
        assert run.positions.shape == (FRAMES + 1, len(sim.positions()), 3)
        for frame in range(FRAMES + 1):
            if frame:
                sim.step(STEPS_PER_FRAME, check=True)
            measures = sim.measures(per_vertex=True)
            np.testing.assert_array_equal(run.positions[frame], sim.positions().astype(np.float32))
            np.testing.assert_array_equal(run.mean_curvature[frame], measures["mean_curvature"].astype(np.float32))
            np.testing.assert_array_equal(run.gaussian_curvature[frame], measures["gaussian_curvature"].astype(np.float32))
            for name, values in run.measures.items():
                assert values[frame] == pytest.approx(float(measures[name]), rel=1e-6), name
        # Negative indices, slices and the whole array agree with each other.
        np.testing.assert_array_equal(run.positions[-1], run.positions[FRAMES])
        np.testing.assert_array_equal(run.positions[1:3], np.stack([run.positions[1], run.positions[2]]))
        np.testing.assert_array_equal(run.positions[::2], np.asarray(run.positions)[::2])
        with pytest.raises(IndexError):
            run.positions[FRAMES + 1]
        # measures.csv and the DataFrame say the same as frames.h5.
        with open(out / "measures.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        table = run.to_pandas()
        assert list(table["frame"]) == list(range(FRAMES + 1))
        for name, values in run.measures.items():
            np.testing.assert_array_equal(values, [float(r[name]) for r in rows])
            np.testing.assert_array_equal(table[name].to_numpy(), values)


def test_a_frame_cut_off_midway_is_left_out(tmp_path):
    """A dataset one frame longer than the others (a run stopped mid-frame) reads as the common frames."""
    scene = tiny_scene()
    out = tmp_path / "run"
    cw.run(scene, out=out, device="cpu")
    with h5py.File(out / "frames.h5", "a") as f:
        ds = f["frames/positions"]
        ds.resize(ds.shape[0] + 1, axis=0)
    with cw.open_run(out) as run:
        assert len(run) == FRAMES + 1 and len(run.positions) == FRAMES + 1
        assert all(len(v) == FRAMES + 1 for v in run.measures.values())


@pytest.mark.parametrize("damage", ["no folder", "no frames.h5", "not hdf5", "bad run.json"])
def test_unreadable_run_folder_is_one_clear_error(tmp_path, damage):
    out = tmp_path / "run"
    if damage != "no folder":
        out.mkdir()
        (out / "run.json").write_text("{" if damage == "bad run.json" else "{}")
        if damage in ("not hdf5", "bad run.json"):
            (out / "frames.h5").write_bytes(b"not an HDF5 file")
    with pytest.raises(CortexwarpError) as e:
        cw.open_run(out)
    assert str(out) in str(e.value) and "\n" not in str(e.value)
