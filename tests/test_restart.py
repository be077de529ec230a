"""Restart from a frame of another run: [mesh] source = "<run>/frames.h5", frame = N."""

from __future__ import annotations

import json

import numpy as np
import pytest

import cortexwarp as cw

SPF = 6


def source_run(tmp_path, device, checkpoint_every=2):
    out = tmp_path / "a"
    scene = cw.Scene(
        mesh={"phantom": {"subdivisions": 1}},
        model={"growth_rate": 0.02},
        solver={"frames": 5, "steps_per_frame": SPF},
        output={"formats": [], "checkpoint_every": checkpoint_every},
    )
    cw.run(scene, out=out, device=device)
    return out


def branch(source, frame, frames, **model):
    mesh = {"source": str(source / "frames.h5")}
    if frame is not None:
        mesh["frame"] = frame
    return cw.Scene(
        mesh=mesh, model={"growth_rate": 0.02, **model}, solver={"frames": frames, "steps_per_frame": SPF},
        output={"formats": []},
    )


def test_a_branch_from_a_checkpointed_frame_continues_the_source_run(tmp_path, device):
    """With the same parameters, a run from frame 2 (which has a checkpoint) retraces frames 2-5
    of the source run, to float32 rounding of the positions moved to the new run's origin."""
    source = source_run(tmp_path, device)
    out = tmp_path / "b"
    cw.run(branch(source, 2, 3), out=out, device=device)
    with cw.open_run(source) as a, cw.open_run(out) as b:
        assert len(b) == 4
        scale = np.abs(a.positions[0]).max()
        for j in range(4):
            np.testing.assert_allclose(b.positions[j], a.positions[2 + j], rtol=0, atol=1e-6 * scale)
        np.testing.assert_array_equal(b.steps, np.arange(4) * SPF)  # its own clock, from 0
    info = json.loads((out / "run.json").read_text())
    assert info["source"] == {
        "run": str(source), "frame": 2, "step": 2 * SPF, "time": 2 * SPF * 0.05,
        "rest_state": "checkpoint", "checkpoint": str(source / "checkpoints" / "frame_00002.npz"),
    }


def test_a_frame_without_checkpoint_starts_stress_free_at_rest(tmp_path, device):
    source = source_run(tmp_path, device)
    sim = cw.Simulation(branch(source, 3, 1, growth_rate=0.0), device=device)
    with cw.open_run(source) as a:
        np.testing.assert_allclose(sim.positions(), a.positions[3], rtol=0, atol=1e-6 * np.abs(a.positions[3]).max())
    assert sim.restart.checkpoint is None and sim.restart.provenance()["rest_state"] == "measured on the frame"
    assert np.all(sim.velocities() == 0.0)
    # Rest lengths are the frame's own edge lengths: no spring force at the start.
    x = sim.positions()
    edges = sim.mesh.topology.edges
    np.testing.assert_allclose(sim.rest_lengths(), np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1), rtol=1e-6)


def test_the_last_frame_by_default_and_bad_frames(tmp_path):
    source = source_run(tmp_path, "cpu", checkpoint_every=0)
    sim = cw.Simulation(branch(source, None, 1), device="cpu")
    assert sim.restart.frame == 5
    with pytest.raises(cw.MeshError, match="mesh.frame = 9: no such frame; valid: 0 to 5"):
        branch(source, 9, 1).build_mesh()
    with pytest.raises(cw.SceneError, match="mesh.frame: applies only to a run's frames.h5"):
        cw.Scene(mesh={"frame": 2}).build_mesh()
