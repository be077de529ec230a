"""Nothing is lost: a run killed with SIGKILL at random moments keeps every file readable
(frames.h5, measures.csv, the .vtu series, run.json), losing at most the frame it was
writing; each --resume then continues it, and the end result is bit for bit the run that
was never killed."""

from __future__ import annotations

import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest

import cortexwarp as cw

FRAMES = 40
TINY = f"""
[mesh.phantom]
subdivisions = 1

[model]
growth_rate = 0.02

[solver]
frames = {FRAMES}
steps_per_frame = 10

[output]
mesh_every = 1
checkpoint_every = 3
"""
KILLS = 3


def command(args, cwd):
    env = dict(os.environ, PYTHONPATH=str(Path(cw.__file__).parents[1]))
    return subprocess.Popen(
        [sys.executable, "-m", "cortexwarp", *map(str, args)], cwd=cwd, env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )


def frames_on_disk(out: Path) -> int:
    try:
        with h5py.File(out / "frames.h5", "r", locking=False) as f:
            return f["frames/step"].shape[0] if "frames/step" in f else 0
    except (OSError, KeyError, RuntimeError):  # caught in the middle of the run's flush: try again
        return 0


def read_back(out: Path, reference, status: str) -> int:
    """Read every file of a killed run; each holds a prefix of the reference run's frames.
    Returns the frames in frames.h5."""
    with cw.open_run(out) as run:
        n = len(run)
        assert run.status == status
        np.testing.assert_array_equal(np.asarray(run.positions), reference["positions"][:n])
        for name, values in run.measures.items():
            np.testing.assert_array_equal(values, reference["measures"][name][:n])
    with h5py.File(out / "frames.h5", "r", locking=False) as f:
        assert f.attrs["frames_committed"] == n  # never a frame committed before its data were whole
    with open(out / "measures.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0][:3] == ["frame", "step", "time"]
    complete = [r for r in rows[1:] if len(r) == len(rows[0])]
    assert len(rows) - 1 - len(complete) <= 1  # at most the row being written is cut off
    assert [int(r[0]) for r in complete] == list(range(len(complete)))
    assert abs(len(complete) - n) <= 1
    json.loads((out / "run.json").read_text())  # whole JSON
    if (out / "series.pvd").is_file():
        for d in ET.parse(out / "series.pvd").getroot().iter("DataSet"):
            mesh = meshio.read(out / d.get("file"))
            frame = int(Path(d.get("file")).stem.split("_")[1])
            np.testing.assert_array_equal(mesh.points, reference["positions"][frame])
    return n


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="SIGKILL is POSIX")
def test_killed_at_random_moments_and_resumed(tmp_path):
    scene_file = tmp_path / "tiny.toml"
    scene_file.write_text(TINY)
    reference_out = tmp_path / "reference"
    cw.run(cw.load_scene(scene_file), out=reference_out, device="cpu")
    with cw.open_run(reference_out) as ref:
        reference = {"positions": np.asarray(ref.positions), "measures": ref.measures}
    out = tmp_path / "run"
    rng = random.Random(19)
    args = [scene_file, "--device", "cpu", "--out", out, "-q"]
    kills = 0
    for attempt in range(KILLS):
        process = command(args + (["--resume"] if attempt else []), tmp_path)
        start = frames_on_disk(out)
        target = start + rng.randint(1, 6)
        while process.poll() is None and frames_on_disk(out) < target:
            time.sleep(0.002)
        time.sleep(rng.uniform(0.0, 0.02))  # somewhere inside the next frame
        killed = process.poll() is None
        if killed:
            process.send_signal(signal.SIGKILL)
            kills += 1
        process.wait()
        n = read_back(out, reference, "killed" if killed else "completed")
        assert n >= start  # nothing already on disk was lost
    assert kills >= KILLS - 1
    final = command(args + ["--resume"], tmp_path)
    assert final.wait() == 0, final.stderr.read()
    with cw.open_run(out) as run, cw.open_run(reference_out) as ref:
        assert run.status == "completed" and len(run) == FRAMES + 1
        np.testing.assert_array_equal(np.asarray(run.positions), np.asarray(ref.positions))
        for name in ref.measures:
            np.testing.assert_array_equal(run.measures[name], ref.measures[name])
    assert (out / "measures.csv").read_text() == (reference_out / "measures.csv").read_text()
