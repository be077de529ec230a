"""The stability monitor of Simulation.step(check=True) and adaptive sub-stepping."""

import numpy as np
import pytest

import cortexwarp as cw

TINY = {"source": "phantom", "phantom": {"subdivisions": 1}}


def scene(**solver):
    # Stiff springs: the explicit limit is about 0.96 here (sim.stable_dt).
    return cw.Scene(mesh=TINY, model={"elastic_stiffness": 1e3}, solver={"steps_per_frame": 5, **solver})


def test_explicit_past_its_limit_stops_with_the_step_and_options(device):
    sim = cw.Simulation(scene(dt=2.0), device=device)
    assert 0.5 < sim.stable_dt < 2.0
    with pytest.raises(cw.NumericalError) as caught:
        for _ in range(4):
            sim.step(5, check=True)
    e = caught.value
    assert e.check == "displacement" and e.frame == (e.step - 1) // 5 + 1
    text = str(e)
    assert "\n" not in text and f"step {e.step}" in text and f"frame {e.frame}" in text
    for option in ("-o solver.dt=", "-o solver.integrator=newmark-implicit", "-o solver.adaptive=true"):
        assert option in text
    # The state is left after the last good step: finite, and one step short of the failure.
    assert sim.step_count == e.step - 1 and np.isfinite(sim.positions()).all()


def test_stopping_step_is_the_first_bad_one(device):
    # The per-step checks name the first bad step: a replay passes up to the step before it.
    # (The energy check, once per call, is set out of reach to isolate them.)
    sim = cw.Simulation(scene(dt=2.0, max_energy_growth=1e30), device=device)
    with pytest.raises(cw.NumericalError) as caught:
        sim.step(20, check=True)
    bad, check = caught.value.step, caught.value.check
    assert check in ("displacement", "non-finite") and bad > 1
    replay = cw.Simulation(scene(dt=2.0, max_energy_growth=1e30), device=device)
    replay.step(bad - 1, check=True)
    with pytest.raises(cw.NumericalError) as again:
        replay.step(1, check=True)
    assert (again.value.step, again.value.check) == (bad, check)


def test_within_the_limit_runs_clean(device):
    sim = cw.Simulation(scene(dt=0.5), device=device)
    for _ in range(4):
        sim.step(5, check=True)
    assert np.isfinite(sim.positions()).all()


def test_adaptive_substeps_finish_and_record_dt(device):
    sim = cw.Simulation(scene(dt=2.0, adaptive=True), device=device)
    dts = []
    for _ in range(4):
        sim.step(5, check=True)
        dts.append(sim.measures()["dt"])
    assert sim.step_count == 20 and sim.time == pytest.approx(40.0)
    assert dts[0] == 2.0 and min(dts) < 2.0 and all(2.0 / d in (1, 2, 4, 8, 16, 32, 64) for d in dts)
    assert [d for _, d in sim.dt_history] == dts
    assert np.isfinite(sim.positions()).all()


def test_implicit_is_stable_where_explicit_is_not(device):
    sim = cw.Simulation(scene(dt=2.0, integrator="newmark-implicit"), device=device)
    for _ in range(4):
        sim.step(5, check=True)
    assert np.isfinite(sim.positions()).all()
    assert sim.measures()["newton_failed_steps"] == 0


def test_per_vertex_measures_are_copies(device):
    sim = cw.Simulation(scene(dt=0.5), device=device)
    first = sim.measures(per_vertex=True)
    kept = {k: first[k].copy() for k in ("gaussian_curvature", "mean_curvature", "vertex_area")}
    sim.step(5)
    sim.measures(per_vertex=True)
    for name, values in kept.items():
        np.testing.assert_array_equal(first[name], values, err_msg=name)
