"""cw.Batch: a world in a batch gives bit for bit what its scene gives alone on the same device."""

import json

import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp.batch import Batch
from cortexwarp.errors import SceneError

STEPS = 6


def scene(subdivisions=1, *, model=None, solver=None, **mesh):
    phantom = {"subdivisions": subdivisions, **mesh}
    return cw.Scene(mesh={"phantom": phantom}, model=model or {}, solver={"steps_per_frame": STEPS, **(solver or {})})


# Worlds that differ in mesh (size, shape, seed), in which terms they run and in dt and gamma.
MIXED = [
    scene(1, seed=1, model={"growth_rate": 0.02}),
    scene(2, seed=2, model={"growth_rate": 0.0, "damping": 0.0, "elastic_relaxation_time": float("inf")}, solver={"dt": 0.03}),
    scene(1, shape="ellipsoid", model={"bending_stiffness": 0.0, "density": 2.0, "growth_rate": 0.01}, solver={"gamma": 0.6}),
]


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def test_world_in_batch_matches_it_alone(device):
    batch = Batch(MIXED, device=device)
    alone = [cw.Simulation(s, device=device) for s in MIXED]
    assert batch.solver.terms.mixed != 0  # the worlds differ on terms: the run-time switches are exercised
    for calls in ((STEPS, True), (1, False), (STEPS + 1, True)):  # a whole frame (the graph), then plain launches
        batch.step(calls[0], check=calls[1])
        for sim in alone:
            sim.step(*calls[:1], check=calls[1])
        for w, sim in enumerate(alone):
            assert same_bits(batch.positions(w), sim.positions()), w
            assert same_bits(batch.velocities(w), sim.velocities()), w
            assert batch.world_measures(w) == sim.measures(), w
    assert batch.status() == ["running"] * 3
    assert batch.step_counts == [2 * STEPS + 2] * 3
    assert batch.time(1) == alone[1].time


def test_concatenated_topology_is_the_topology_of_the_disjoint_union():
    """The batch's topology, offset world by world, is what the topology builder makes of all
    the worlds' triangles as one mesh (same edges, flaps and incidence lists, in the same order)."""
    from cortexwarp.model import _concatenate_topologies
    from cortexwarp.topology import build_topology

    meshes = [cw.make_phantom(subdivisions=s, seed=s) for s in (1, 2, 0)]
    starts = np.cumsum([0] + [m.num_vertices for m in meshes])
    union = build_topology(np.concatenate([m.faces + s for m, s in zip(meshes, starts)]), int(starts[-1]))
    joined = _concatenate_topologies([m.topology for m in meshes])
    for name in ("faces", "edges", "edge_triangles", "flaps", "vertex_edge_start", "vertex_edges", "vertex_flap_start",
                 "vertex_flaps", "vertex_triangle_start", "vertex_triangles", "boundary_vertex"):
        assert np.array_equal(getattr(joined, name), getattr(union, name)), name


def test_layout_is_prefix_sums_of_world_sizes(device):
    batch = Batch(MIXED[:2], device=device)
    sizes = [len(m.vertices) for m in batch.meshes]
    assert list(batch.world_start) == [0, sizes[0], sizes[0] + sizes[1]]
    world = batch.model.worlds.vertex_world.numpy()
    assert np.array_equal(world, np.repeat([0, 1], sizes))
    # Every edge of the concatenated model joins two vertices of one world.
    edges = batch.model.topology.edges
    assert np.array_equal(world[edges[:, 0]], world[edges[:, 1]])


UNSTABLE = {"model": {"elastic_stiffness": 2000.0}, "solver": {"dt": 3.0}}


@pytest.mark.parametrize("check, solver", [("displacement", {}), ("energy", {"max_step_displacement": 1000.0})])
def test_failing_world_stops_alone(device, check, solver):
    bad = scene(1, seed=3, model=UNSTABLE["model"], solver={**UNSTABLE["solver"], **solver})
    scenes = [MIXED[0], bad]
    batch = Batch(scenes, device=device)
    good, failing = cw.Simulation(scenes[0], device=device), cw.Simulation(bad, device=device)
    with pytest.raises(cw.NumericalError) as raised:
        for _ in range(3):
            failing.step(STEPS, check=True)
    for _ in range(3):
        batch.step(STEPS)
        good.step(STEPS, check=True)
    assert raised.value.check == check
    assert batch.status()[0] == "running"
    assert batch.status()[1] == f"failed: {raised.value}"
    assert batch.error(1).step == raised.value.step and batch.error(1).check == check
    assert batch.step_counts == [3 * STEPS, failing.step_count]
    assert same_bits(batch.positions(1), failing.positions())  # left at its last good state, as alone
    assert same_bits(batch.positions(0), good.positions())
    stopped = batch.positions(1)
    batch.step(STEPS)  # a stopped world stays as it is; the others go on
    good.step(STEPS, check=True)
    assert same_bits(batch.positions(1), stopped) and batch.step_counts[1] == failing.step_count
    assert same_bits(batch.positions(0), good.positions())


def test_batch_of_scenes_that_must_share_keys_is_an_input_error():
    with pytest.raises(SceneError) as raised:
        Batch([scene(1), scene(1, solver={"steps_per_frame": STEPS + 1})], device="cpu")
    assert "solver.steps_per_frame" in str(raised.value)
    with pytest.raises(SceneError) as raised:
        Batch([scene(1), scene(1, solver={"integrator": "newmark-implicit"})], device="cpu")
    assert "solver.integrator" in str(raised.value)


def test_batch_refuses_what_it_does_not_step_yet():
    contact = cw.Scene(mesh={"phantom": {"subdivisions": 1}}, self_intersection={"thickness": 0.2})
    with pytest.raises(SceneError) as raised:
        Batch([contact], device="cpu")
    assert "self_intersection.thickness" in str(raised.value)


def fast_growth(mesh) -> dict:
    """Growth 100 times the paper's toward 10 times the mean triangle area: the surface meets its skull."""
    p = mesh.vertices[mesh.faces]
    mean_area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).mean()
    return {"growth_rate": 0.2, "carrying_capacity": 10.0 * mean_area}


@pytest.mark.parametrize("integrator", ["newmark-explicit", "newmark-implicit"])
def test_worlds_with_their_own_skulls_match_them_alone(device, tmp_path, integrator):
    """An ellipsoid skull with an inner ellipsoid, a voxel mask and no skull, on different meshes
    and terms: the batch compiles the sources of all, each world applies its own (the explicit
    step in its vertex kernel, the implicit one in its finish)."""
    a, b, c = (cw.make_phantom(subdivisions=s, seed=s) for s in (1, 2, 1))
    centre, reach = b.vertices.mean(axis=0), np.abs(b.vertices - b.vertices.mean(axis=0)).max(axis=0)
    shape = np.ceil(2.4 * reach).astype(int) + 4
    affine = np.eye(4)
    affine[:3, 3] = centre - (shape - 1) / 2.0
    index = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    np.savez(tmp_path / "mask.npz", mask=np.sum(((index + affine[:3, 3] - centre) / (1.1 * reach)) ** 2, axis=-1) > 1.0, affine=affine)
    ca, ra = a.vertices.mean(axis=0), np.abs(a.vertices - a.vertices.mean(axis=0)).max(axis=0)
    ellipsoids = {
        "ellipsoid": {"center": list(ca), "radii": list(1.05 * ra)},
        "inner_ellipsoid": {"center": list(ca), "radii": list(0.2 * ra)},
        "fit": "shrink",
        "margin": 0.2,
    }
    # The implicit worlds take larger steps to the same model time, where the surfaces meet their skulls.
    frames, solver = (20, {"steps_per_frame": 20}) if integrator == "newmark-explicit" else (5, {"steps_per_frame": 8, "dt": 0.5})
    solver["integrator"] = integrator
    scenes = [
        cw.Scene(mesh=a, model=fast_growth(a), skull=ellipsoids, solver=solver),
        cw.Scene(mesh=b, model={**fast_growth(b), "bending_relaxation_time": float("inf")}, skull={"mask": str(tmp_path / "mask.npz"), "fit": "shrink"}, solver=solver),
        cw.Scene(mesh=c, model=fast_growth(c), solver=solver),
    ]
    batch = Batch(scenes, device=device)
    alone = [cw.Simulation(s, device=device) for s in scenes]
    assert batch.fit_factors[0] == alone[0].fit_factor is not None
    constrained = [0, 0]
    for _ in range(frames):
        batch.step(solver["steps_per_frame"])
        for sim in alone:
            sim.step(solver["steps_per_frame"], check=True)
        for w, sim in enumerate(alone):
            assert same_bits(batch.positions(w), sim.positions()), w
            assert same_bits(batch.velocities(w), sim.velocities()), w
            assert batch.world_measures(w) == sim.measures(), w
        for w in range(2):
            constrained[w] = max(constrained[w], batch.world_measures(w)["constrained_vertices"])
    assert min(constrained) > 0  # both skulls acted
    assert "constrained_vertices" not in batch.world_measures(2)


def test_worlds_with_and_without_self_intersection_match_them_alone(device):
    """Two pairs of spheres growing into each other (different meshes, clearances and pass
    budgets), a phantom with a skull and the rule, and a phantom without it: each world's
    corrections, measures and frames are those of its scene alone."""
    from test_self_intersection import two_spheres

    fine, coarse = two_spheres(gap=0.3, subdivisions=2), two_spheres(gap=0.25, subdivisions=1)
    a, b = cw.make_phantom(subdivisions=1, seed=1), cw.make_phantom(subdivisions=1, seed=3)
    ca, ra = a.vertices.mean(axis=0), np.abs(a.vertices - a.vertices.mean(axis=0)).max(axis=0)
    skull = {"ellipsoid": {"center": list(ca), "radii": list(1.02 * ra)}, "fit": "shrink"}
    solver = {"steps_per_frame": 10}
    scenes = [
        cw.Scene(mesh=fine, model=fast_growth(fine), self_intersection={}, solver=solver),
        cw.Scene(mesh=b, model=fast_growth(b), solver=solver),
        cw.Scene(mesh=coarse, model=fast_growth(coarse), self_intersection={"max_passes": 2}, solver=solver),
        cw.Scene(mesh=a, model=fast_growth(a), skull=skull, self_intersection={}, solver=solver),
    ]
    batch = Batch(scenes, device=device)
    alone = [cw.Simulation(s, device=device) for s in scenes]
    rules = batch.constraints.self_intersection.rules
    assert rules[0].clearance == alone[0].constraints.self_intersection.clearance != rules[2].clearance
    seen = assert_worlds_match(batch, alone, [(10, True)] * 6)
    passes = [sum(frame[w].get("correction_passes", 0) for frame in seen) for w in range(len(scenes))]
    assert passes[0] > 0 and passes[2] > 0  # both pairs of spheres met: the rules had work to do
    assert "self_intersections" not in batch.world_measures(1)


def test_implicit_worlds_with_and_without_self_intersection_match_them_alone(device):
    """Implicit worlds: spheres with the rule, a phantom without, and a phantom with a skull (the
    step's last kernel applies it) and the rule after it."""
    from test_self_intersection import two_spheres

    spheres, phantom = two_spheres(gap=0.3, subdivisions=1), cw.make_phantom(subdivisions=1, seed=2)
    a = cw.make_phantom(subdivisions=1, seed=1)
    ca, ra = a.vertices.mean(axis=0), np.abs(a.vertices - a.vertices.mean(axis=0)).max(axis=0)
    skull = {"ellipsoid": {"center": list(ca), "radii": list(1.02 * ra)}, "fit": "shrink"}
    solver = {"steps_per_frame": 10, "integrator": "newmark-implicit"}
    scenes = [
        cw.Scene(mesh=spheres, model=fast_growth(spheres), self_intersection={}, solver=solver),
        cw.Scene(mesh=phantom, model=fast_growth(phantom), solver=solver),
        cw.Scene(mesh=a, model=fast_growth(a), skull=skull, self_intersection={}, solver={**solver, "dt": 0.5}),
    ]
    batch = Batch(scenes, device=device)
    alone = [cw.Simulation(s, device=device) for s in scenes]
    seen = assert_worlds_match(batch, alone, [(10, True)] * 5)
    assert sum(frame[0]["correction_passes"] for frame in seen) > 0
    assert max(frame[2]["constrained_vertices"] for frame in seen) > 0  # the skull acted


def test_a_batch_never_lists_a_pair_of_triangles_of_different_worlds(device):
    # Two worlds of the same spheres lie on top of each other in device coordinates (each about
    # its own centroid): a pair search over the batch's triangles would pair each triangle with
    # its copy. Every pair listed, mapped to the batch's triangles, has both in one world.
    from test_self_intersection import two_spheres

    spheres = two_spheres(gap=0.3, subdivisions=1)
    scenes = [
        cw.Scene(mesh=spheres, model=fast_growth(spheres), self_intersection={}, solver={"steps_per_frame": 10}),
        cw.Scene(mesh={"phantom": {"subdivisions": 1}}, solver={"steps_per_frame": 10}),
        cw.Scene(mesh=spheres, model=fast_growth(spheres), self_intersection={}, solver={"steps_per_frame": 10}),
    ]
    batch = Batch(scenes, device=device)
    origins = [batch.model.worlds.models[w].origin for w in range(3)]
    assert np.allclose(batch.positions(0) - origins[0], batch.positions(2) - origins[2])
    start = batch.model.worlds.triangle_start
    rules = batch.constraints.self_intersection
    assert rules.rules[1] is None
    listed = []
    for _ in range(5):
        batch.step(10)
        pairs = rules.correction.listed_pairs()  # the batch's one list, in the batch's triangles
        world = np.searchsorted(start, pairs, side="right") - 1
        assert np.array_equal(world[:, 0], world[:, 1])
        listed.append(np.bincount(world[:, 0], minlength=3))
    assert all(n[0] > 0 and n[1] == 0 and n[2] > 0 for n in listed)


def grown(subdivisions, seed, **model) -> tuple:
    """A phantom and its fast growth (:func:`fast_growth`), with ``model`` on top."""
    mesh = cw.make_phantom(subdivisions=subdivisions, seed=seed)
    return mesh, {**fast_growth(mesh), **model}


def implicit(mesh, model, **solver):
    return cw.Scene(mesh=mesh, model=model, solver={"integrator": "newmark-implicit", "steps_per_frame": STEPS, **solver})


def assert_worlds_match(batch, alone, calls):
    """Step the batch and each scene alone by ``calls`` ((n, check) pairs); after each, every world
    has the positions, velocities, measures (solver statistics and dt included) and status of its
    scene alone (a world that fails alone fails in the batch with the same message). Returns
    the batch's measures after each call."""
    errors, seen = [None] * len(alone), []
    for n, check in calls:
        batch.step(n, check=check)
        for w, sim in enumerate(alone):
            if errors[w] is None:
                try:
                    sim.step(n, check=check)
                except cw.NumericalError as e:
                    errors[w] = e
        for w, sim in enumerate(alone):
            assert same_bits(batch.positions(w), sim.positions()), w
            assert same_bits(batch.velocities(w), sim.velocities()), w
            assert batch.world_measures(w) == sim.measures(), w
            assert batch.status()[w] == ("running" if errors[w] is None else f"failed: {errors[w]}"), w
        seen.append(batch.measures())
    assert batch.step_counts == [sim.step_count for sim in alone]
    return seen


def test_implicit_worlds_iterate_to_their_own_tolerance(device):
    """Implicit worlds that differ in mesh, terms and every Newton and CG setting: each takes the
    Newton and CG iterations of its scene alone (one more Newton iteration than another), and
    frames bit for bit its own."""
    a, b = grown(1, 1), grown(2, 2, damping=0.0, elastic_relaxation_time=float("inf"))
    ellipsoid = cw.make_phantom(subdivisions=1, shape="ellipsoid")
    scenes = [
        implicit(*a, dt=2.0, newton_tolerance=1e-6),
        implicit(*b, dt=0.5, cg_tolerance=1e-2, newton_max_iterations=8),
        implicit(ellipsoid, {"bending_stiffness": 0.0, "density": 2.0, "growth_rate": 0.0}, beta=0.3, gamma=0.6),
    ]
    batch = Batch(scenes, device=device)
    alone = [cw.Simulation(s, device=device) for s in scenes]
    assert batch.solver.terms.mixed != 0
    seen = assert_worlds_match(batch, alone, ((STEPS, True), (1, False), (STEPS + 1, True)))
    assert batch.status() == ["running"] * 3
    newton = [m["newton_iterations"] for m in seen[0]]
    cg = [m["cg_iterations"] for m in seen[0]]
    assert max(newton) > min(newton) >= 1 and len(set(cg)) > 1, (newton, cg)


@pytest.mark.parametrize("integrator", ["newmark-explicit", "newmark-implicit"])
def test_adaptive_worlds_sub_step_alone(device, integrator):
    """With solver.adaptive, a world whose check fails (explicit: a stiff world at too large a dt)
    or whose Newton solve stops above its tolerance (implicit: one iteration allowed) redoes its
    steps as sub-steps, as it does alone, while a world that passes keeps its dt."""
    mesh, model = grown(1, 3)
    settings = {"integrator": integrator, "steps_per_frame": STEPS, "adaptive": True}
    if integrator == "newmark-explicit":
        needs = {"model": {"elastic_stiffness": 2000.0, "growth_rate": 0.02}, "solver": {**settings, "dt": 1.0}}
    else:
        needs = {"model": model, "solver": {**settings, "dt": 2.0, "newton_tolerance": 1e-6, "newton_max_iterations": 1}}
    other, other_model = grown(2, 4)
    scenes = [
        cw.Scene(mesh=mesh, **needs),
        cw.Scene(mesh=other, model=other_model, solver={**settings, "dt": 0.5}),
        cw.Scene(mesh=other, model=other_model, solver={**settings, "adaptive": False}),
    ]
    batch = Batch(scenes, device=device)
    alone = [cw.Simulation(s, device=device) for s in scenes]
    seen = assert_worlds_match(batch, alone, ((STEPS, True), (STEPS, True), (1, False), (STEPS, True)))
    assert batch.status()[1:] == ["running"] * 2
    dts = [[m.get("dt") for m in frame] for frame in seen]
    assert all(frame[0] < scenes[0].solver.dt for frame in dts)  # the first world sub-steps
    assert all(frame[1] == 0.5 and frame[2] is None for frame in dts)  # the others keep their dt


def test_batch_command_writes_each_scene_s_run_folder(tmp_path, device):
    """Each world's folder holds the frames and measures the scene's own run writes; a world that
    fails stops alone with exit status 3 and keeps its frames."""
    import h5py

    from cortexwarp.cli import main

    def text(mesh, model="", dt=0.05):
        return f"[mesh.phantom]\n{mesh}\n[model]\n{model}\n[solver]\nframes = 3\nsteps_per_frame = {STEPS}\ndt = {dt}\n[output]\nformats = []\n"

    files = {
        "small": text("subdivisions = 1\nseed = 4"),
        "grown": text("subdivisions = 2", "growth_rate = 0.05"),
        "unstable": text("subdivisions = 1", "elastic_stiffness = 2000.0", dt=3.0),
    }
    paths = []
    for name, text in files.items():
        paths.append(tmp_path / f"{name}.toml")
        paths[-1].write_text(text)
    assert main(["batch", *map(str, paths), "--out", str(tmp_path / "batch"), "--device", device, "-q"]) == 3
    for path in paths:
        alone = tmp_path / "alone" / path.stem
        code = main([str(path), "--out", str(alone), "--device", device, "-q"])
        assert code == (3 if path.stem == "unstable" else 0)
        together = tmp_path / "batch" / path.stem
        with h5py.File(alone / "frames.h5") as a, h5py.File(together / "frames.h5") as b:
            assert same_bits(a["frames/positions"][()], b["frames/positions"][()]), path.stem
            assert same_bits(a["frames/step"][()], b["frames/step"][()])
        assert (alone / "measures.csv").read_text() == (together / "measures.csv").read_text()
        status_alone = json.loads((alone / "run.json").read_text())["status"]
        status_batch = json.loads((together / "run.json").read_text())["status"]
        assert status_batch == status_alone.replace(str(alone), str(together))
        assert (alone / "measures.png").is_file() and (together / "measures.png").is_file()  # drawn by the command


def test_run_batch_with_hulls_on_many_threads_writes_what_it_writes_with_one(tmp_path, device, monkeypatch):
    """Slow hulls on three threads (the many worlds of a GPU batch): the same files as with one
    thread, and, as cw.run, data only (no measures.png: the command draws it)."""
    import h5py

    from cortexwarp import runner
    from cortexwarp.batch_command import run_batch
    from test_run_folder import _slow_hulls

    scenes = [
        cw.Scene(mesh={"phantom": {"subdivisions": 1, "seed": seed}}, solver={"frames": 4, "steps_per_frame": STEPS},
                 output={"formats": []})
        for seed in (1, 2, 3)
    ]
    monkeypatch.setattr(runner, "hull_threads", lambda: 1)
    run_batch(scenes, folders=[tmp_path / "one" / str(k) for k in range(3)], device=device)
    _slow_hulls(monkeypatch, threads=3, seconds=0.03)
    assert run_batch(scenes, folders=[tmp_path / "three" / str(k) for k in range(3)], device=device) == ["completed"] * 3
    for k in range(3):
        one, three = tmp_path / "one" / str(k), tmp_path / "three" / str(k)
        with h5py.File(one / "frames.h5") as a, h5py.File(three / "frames.h5") as b:
            assert same_bits(a["frames/positions"][()], b["frames/positions"][()])
        assert (one / "measures.csv").read_text() == (three / "measures.csv").read_text()
        assert not (three / "measures.png").exists()


def test_worlds_pressed_into_contact_keep_their_own_lists_and_passes(device):
    """Two ellipsoid phantoms grown fast into their skulls (outer and inner ellipsoid) and into
    themselves, at different dt, one with a larger clearance and a pass budget of two, beside an
    unconstrained world. The batch corrects them in one list and one loop, yet each rebuilds its
    list, tests, corrects and falls back at its own steps, as it does alone (the two differ), and
    its frames are its own bit for bit."""
    a, b = (cw.make_phantom(subdivisions=3, seed=s, shape="ellipsoid") for s in (1, 2))
    free = cw.make_phantom(subdivisions=2, seed=3)

    def skull(mesh):
        centre, reach = mesh.vertices.mean(axis=0), np.abs(mesh.vertices - mesh.vertices.mean(axis=0)).max(axis=0)
        return {"ellipsoid": {"center": list(centre), "radii": list(1.12 * reach)},
                "inner_ellipsoid": {"center": list(centre), "radii": list(0.35 * reach)}}

    edges = b.topology.edges
    wide = 0.02 * float(np.linalg.norm(b.vertices[edges[:, 0]] - b.vertices[edges[:, 1]], axis=1).mean())
    solver = {"steps_per_frame": 10}
    scenes = [
        cw.Scene(mesh=a, model=fast_growth(a), skull=skull(a), self_intersection={}, solver={**solver, "dt": 1.0}),
        cw.Scene(mesh=free, model=fast_growth(free), solver={**solver, "dt": 1.0}),
        cw.Scene(mesh=b, model=fast_growth(b), skull=skull(b), self_intersection={"clearance": wide, "max_passes": 2},
                 solver={**solver, "dt": 0.8}),
    ]
    batch = Batch(scenes, device=device)
    alone = [cw.Simulation(s, device=device) for s in scenes]
    seen = assert_worlds_match(batch, alone, [(10, True)] * 10)
    together = batch.constraints.self_intersection.correction
    stats = {}
    for w in (0, 2):
        own = alone[w].constraints.self_intersection.correction
        for name in ("builds", "tests", "fallbacks", "pair_total", "delta", "overflow"):
            assert same_bits(getattr(together, name).numpy()[w : w + 1], getattr(own, name).numpy()), (w, name)
        stats[w] = (int(own.builds.numpy()[0]), [frame[w]["correction_passes"] for frame in seen])
    assert stats[0][0] != stats[2][0] and stats[0][1] != stats[2][1]  # their own rebuild timing and passes
    assert min(sum(stats[w][1]) for w in (0, 2)) > 0  # both in contact with themselves
    assert int(together.fallbacks.numpy()[2]) > 0 == int(together.fallbacks.numpy()[0])  # its own budget ran out
    assert int(together.builds.numpy()[1]) == 0 and "correction_passes" not in seen[-1][1]
