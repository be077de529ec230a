"""Library control between frames: sim.frames(), sim.state()/set_state() bit for bit, and
growth parameters changed between frames without a recompile."""

from __future__ import annotations

import numpy as np
import pytest

import cortexwarp as cw

SPF = 4
CASES = {
    "explicit": {},
    "implicit": {"solver": {"integrator": "newmark-implicit", "dt": 0.5}},
    "constrained": {"self_intersection": {}, "skull": {"ellipsoid": {"center": [0, 0, 0], "radii": [40, 40, 40]}}},
}


def scene(case="explicit", **model):
    sections = {k: dict(v) for k, v in CASES[case].items()}
    sections["solver"] = {"steps_per_frame": SPF, **sections.get("solver", {})}
    return cw.Scene(mesh={"phantom": {"subdivisions": 1}}, model={"growth_rate": 0.05, **model}, **sections)


def trajectory(sim, frames):
    return [(f.index, f.step, sim.positions(), sim.rest_areas(), sim.measures()) for f in sim.frames(frames)]


@pytest.mark.parametrize("case", sorted(CASES))
def test_set_state_continues_bit_for_bit(device, case):
    """A fresh simulation given another's state() takes exactly the steps the other takes next."""
    sc = scene(case)
    first = cw.Simulation(sc, device=device)
    list(first.frames(2))
    saved = first.state()
    expected = trajectory(first, 2)
    second = cw.Simulation(sc, device=device)
    second.set_state(saved)
    got = trajectory(second, 2)
    for (i, step, x, area, m), (j, step2, x2, area2, m2) in zip(expected, got):
        assert (i, step) == (j, step2) == (j, j * SPF)
        np.testing.assert_array_equal(x2, x)
        np.testing.assert_array_equal(area2, area)
        assert m2 == m


def test_state_is_a_copy_and_set_state_checks_shapes(device):
    sim = cw.Simulation(scene(), device=device)
    saved = sim.state()
    np.testing.assert_array_equal(saved.positions, sim.positions())
    saved.x[:] = 0.0  # a host copy: the simulation is untouched
    assert np.all(np.abs(sim.positions() - sim.mesh.vertices) <= 1e-5 * np.abs(sim.mesh.vertices).max())
    v = np.random.default_rng(1).normal(size=(len(sim.faces) // 2 + 2, 3))
    sim.set_state(velocities=v, positions=sim.mesh.vertices * 1.01)
    np.testing.assert_array_equal(sim.velocities(), v.astype(np.float32))
    np.testing.assert_allclose(sim.positions(), sim.mesh.vertices * 1.01, rtol=0, atol=1e-6 * np.abs(sim.mesh.vertices).max())
    with pytest.raises(ValueError, match="velocities must have shape"):
        sim.set_state(velocities=v[:-1])
    with pytest.raises(ValueError, match="finite"):
        sim.set_state(positions=np.full_like(v, np.nan))


def _logistic(a0, m, k, t):
    return k / (1.0 + (k / a0 - 1.0) * np.exp(-m * t))


def test_growth_rate_schedule_between_frames_without_recompile(device):
    """m = 0.05 for two frames, then a per-triangle m: the rest areas follow the exact logistic
    law piece by piece, and the frame graph captured for the first piece serves the second."""
    sc = scene(elastic_relaxation_time=float("inf"), bending_relaxation_time=float("inf"))
    sim = cw.Simulation(sc, device=device)
    a0, k = sim.rest_areas(), sc.model.carrying_capacity
    m2 = np.linspace(0.0, 0.2, len(sim.faces))
    t1 = 2 * SPF * sc.solver.dt
    for frame in sim.frames(4):
        if frame.index == 1:
            compiled = sim.compile_time
        if frame.index == 2:
            sim.set_parameters(growth_rate=m2)
    assert sim.compile_time == compiled  # no new kernel, no new graph after frame 1
    expected = _logistic(_logistic(a0, 0.05, k, t1), m2, k, t1)
    np.testing.assert_allclose(sim.rest_areas(), expected, rtol=2e-5)
    assert np.ptp(sim.rest_areas() / a0) > 0.05  # the per-triangle rates made a difference
    with pytest.raises(ValueError, match="one per triangle"):
        sim.set_parameters(growth_rate=m2[:-1])
    with pytest.raises(ValueError, match="> 0"):
        sim.set_parameters(carrying_capacity=0.0)
    no_growth = cw.Simulation(scene(growth_rate=0.0), device=device)
    with pytest.raises(ValueError, match="compiled without growth"):
        no_growth.set_parameters(growth_rate=0.01)


def test_growth_schedule_example(tmp_path):
    """examples/growth_schedule.py: after the switch the left side's rest areas move further
    toward the carrying capacity than the right's."""
    import runpy
    from pathlib import Path

    example = runpy.run_path(str(Path(__file__).parents[1] / "examples" / "growth_schedule.py"))
    out = tmp_path / "fold.png"
    result = example["main"](["--subdivisions", "1", "--frames", "4", "--device", "cpu", "--out", str(out)])
    assert len(result["gyrification_index"]) == 5
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    change, left = np.abs(np.log(result["growth"])), result["left"]
    assert change[left].min() > change[~left].max()
