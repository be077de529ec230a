"""Checkpoints and --resume: a run stopped at any frame and resumed writes, bit for bit, the
frames of an uninterrupted run; resuming with a scene that would change the trajectory, or
from a missing, damaged or foreign checkpoint, is refused and touches nothing."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp import cli
from cortexwarp.checkpoint import checkpoint_path, latest_checkpoint, read_checkpoint

FRAMES, SPF, EVERY = 5, 6, 2
CASES = {
    "explicit": {},
    "implicit": {"solver": {"integrator": "newmark-implicit", "dt": 0.5}},
    "constrained": {
        "solver": {"adaptive": True},
        "self_intersection": {},
        "skull": {"ellipsoid": {"center": [0, 0, 0], "radii": [40, 40, 40]}},
    },
}


def scene(case="explicit", frames=FRAMES):
    sections = {k: dict(v) for k, v in CASES[case].items()}
    sections["solver"] = {"frames": frames, "steps_per_frame": SPF, **sections.get("solver", {})}
    return cw.Scene(
        mesh={"phantom": {"subdivisions": 1}},
        model={"growth_rate": 0.02},
        output={"mesh_every": 2, "checkpoint_every": EVERY},
        **sections,
    )


def stopped_run(sc, out, device, at):
    """A run stopped (as by Ctrl-C) right after frame ``at`` is on disk."""

    def stop(p):
        if p.frame == at:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cw.run(sc, out=out, device=device, progress=stop)


def frames_file(out):
    """Every dataset of frames.h5 as arrays, and measures.csv's text."""
    with h5py.File(out / "frames.h5", "r") as f:
        data = {}
        f.visititems(lambda name, obj: data.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return data, (out / "measures.csv").read_text()


def assert_same_run(out, reference):
    data, csv_text = frames_file(out)
    ref_data, ref_csv = frames_file(reference)
    assert sorted(data) == sorted(ref_data)
    for name in ref_data:
        np.testing.assert_array_equal(data[name], ref_data[name], err_msg=name)
    assert csv_text == ref_csv
    snapshots = sorted(p.name for p in (reference / "vtu").iterdir())
    assert sorted(p.name for p in (out / "vtu").iterdir()) == snapshots
    for name in snapshots:
        assert (out / "vtu" / name).read_bytes() == (reference / "vtu" / name).read_bytes(), name
    assert (out / "series.pvd").read_text() == (reference / "series.pvd").read_text()
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "completed" and info["frames_written"] == len(ref_data["frames/step"])


@pytest.mark.parametrize("case", sorted(CASES))
def test_resume_is_bit_for_bit_an_uninterrupted_run(tmp_path, device, case):
    sc = scene(case)
    reference = tmp_path / "reference"
    cw.run(sc, out=reference, device=device)
    out = tmp_path / "run"
    stopped_run(sc, out, device, at=3)  # frames 0-3 on disk, the last checkpoint after frame 2
    assert read_checkpoint(latest_checkpoint(out)).frame == 2
    result = cw.run(sc, out=out, device=device, resume=True)
    assert result.status == "completed" and result.frames_written == FRAMES + 1
    assert_same_run(out, reference)


def test_a_finished_run_grows_by_more_frames(tmp_path, device):
    longer = scene(frames=FRAMES + 3)
    reference = tmp_path / "reference"
    cw.run(longer, out=reference, device=device)
    out = tmp_path / "run"
    cw.run(scene(), out=out, device=device)
    assert read_checkpoint(latest_checkpoint(out)).frame == FRAMES  # the last frame always has one
    assert cli.main(["--out", str(out), "--device", device, "--resume", "-q", *overrides(longer)]) == 0
    assert_same_run(out, reference)


def overrides(sc):
    """-o arguments that make the default scene ``sc`` (the keys scene() sets)."""
    return [
        "-o", "mesh.phantom.subdivisions=1", "-o", "model.growth_rate=0.02", "-o", f"solver.frames={sc.solver.frames}",
        "-o", f"solver.steps_per_frame={SPF}", "-o", "output.mesh_every=2", "-o", f"output.checkpoint_every={EVERY}",
    ]


def snapshot(folder: Path) -> dict:
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def stopped(tmp_path):
    out = tmp_path / "run"
    stopped_run(scene(), out, "cpu", at=3)
    return out


def refused(out, capsys, *extra):
    """Resume from the command line: exit status 2, one line on stderr, the folder untouched."""
    before = snapshot(out)
    assert cli.main(["--out", str(out), "--device", "cpu", "--resume", *overrides(scene()), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert snapshot(out) == before
    return err[0]


def test_a_scene_that_changes_the_trajectory_is_refused_naming_the_keys(stopped, capsys):
    line = refused(stopped, capsys, "-o", "model.growth_rate=0.03", "-o", "solver.dt=0.04")
    differ = line.split("differs from the run's in ")[1].split(", which")[0]
    assert differ == "model.growth_rate, solver.dt"


@pytest.mark.parametrize("damage", ["missing", "truncated", "corrupted"])
def test_a_bad_checkpoint_is_one_line_and_touches_nothing(stopped, capsys, damage):
    path = latest_checkpoint(stopped)
    if damage == "missing":
        for p in path.parent.iterdir():
            p.unlink()
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        data = bytearray(path.read_bytes())
        data[len(data) // 3] ^= 0xFF
        path.write_bytes(bytes(data))
    line = refused(stopped, capsys)
    assert ("no checkpoint" if damage == "missing" else str(path)) in line


def test_a_checkpoint_of_another_device_kind_needs_asking(stopped, capsys):
    path = latest_checkpoint(stopped)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(bytes(arrays["meta"]))
    meta.update(device="cuda:0", device_name="NVIDIA H100 80GB HBM3")
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    line = refused(stopped, capsys)
    assert "cuda:0" in line and "--allow-device-change" in line
    assert cli.main(["--out", str(stopped), "--device", "cpu", "--resume", "--allow-device-change", "-q", *overrides(scene())]) == 0
    with cw.open_run(stopped) as run:
        assert run.status == "completed" and len(run) == FRAMES + 1
