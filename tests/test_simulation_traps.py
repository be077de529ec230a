"""Library traps: read-only parameters, whole step counts, captured graphs of bounded size."""

import numpy as np
import pytest
import warp as wp

import cortexwarp as cw
from cortexwarp import simulation

import reference as ref


def _scene(steps_per_frame=10, **solver):
    x, faces = ref.jittered_sphere(1, 3.0, 0.05, seed=3)
    model = {"growth_rate": 0.05, "damping": 0.5, "elastic_relaxation_time": 20.0}
    return cw.Scene(mesh=cw.TriangleMesh(x, faces), model=model, solver={"steps_per_frame": steps_per_frame, **solver})


@pytest.mark.parametrize("name", ["damping", "elastic_stiffness", "bending_stiffness", "density", "elastic_relaxation_time"])
def test_model_parameters_are_read_only_after_building(device, name):
    sim = cw.Simulation(_scene(), device=device)
    before = getattr(sim.model, name)
    with pytest.raises(AttributeError, match=f"set model.{name} in the scene"):
        setattr(sim.model, name, 2.0 * before + 1.0)
    assert getattr(sim.model, name) == before


def test_dt_and_steps_per_frame_are_read_only(device):
    sim = cw.Simulation(_scene(), device=device)
    for name in ("dt", "steps_per_frame"):
        with pytest.raises(AttributeError):
            setattr(sim, name, 1)


@pytest.mark.parametrize("n", [2.5, 2.0, "2", True, -1, None])
def test_step_refuses_what_is_not_a_whole_number_of_steps(device, n):
    sim = cw.Simulation(_scene(), device=device)
    with pytest.raises(cw.CortexwarpError, match="whole number of steps"):
        sim.step(n)
    assert sim.step_count == 0
    sim.step(np.int64(2))
    assert sim.step_count == 2


def test_graphs_hold_a_bounded_chunk_and_replay_the_same_trajectory(device, monkeypatch):
    # 10 steps a frame in chunks of 3: three chunks and a rest of one (an odd count, which flips
    # the ping-pong parity). The replayed run must equal plain launches bit for bit, and no
    # capture may record more than a chunk of steps.
    monkeypatch.setattr(simulation, "GRAPH_CHUNK", 3)
    recorded, capturing = [], []
    begin, end = wp.capture_begin, wp.capture_end
    monkeypatch.setattr(wp, "capture_begin", lambda *a, **k: (capturing.append(0), begin(*a, **k))[1])
    monkeypatch.setattr(wp, "capture_end", lambda *a, **k: (recorded.append(capturing.pop()), end(*a, **k))[1])
    plain = cw.Simulation(_scene(), device=device, graph=False)
    graphed = cw.Simulation(_scene(), device=device, graph=True)
    step = graphed.solver.step

    def counted(*args):
        if capturing:
            capturing[-1] += 1
        step(*args)

    graphed.solver.step = counted
    for n in (10, 20, 7, 13):
        plain.step(n)
        graphed.step(n)
        np.testing.assert_array_equal(graphed.positions(), plain.positions())
        np.testing.assert_array_equal(graphed.rest_lengths(), plain.rest_lengths())
    assert recorded and max(recorded) <= 3 and sorted(set(recorded)) == [1, 3]
