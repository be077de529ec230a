"""Self-intersection ([self_intersection]): no two triangles that share no vertex intersect after
any step, checked on every frame by the independent float64 checker of tests/constraint_checks.py."""

import csv

import numpy as np
import pytest
import trimesh
import warp as wp

import cortexwarp as cw
from cortexwarp.constraints import IntersectionCorrection
from cortexwarp.kernels import collision as C
from constraint_checks import intersecting_pairs
from constraint_checks import triangle_pair_intersects as cc_intersects
from test_constraint_checks import A, DISJOINT, INTERSECTING, _variants

SPEED = 2.0  # mm / time, each part toward the other


def two_spheres(gap: float = 0.6, radius: float = 5.0, subdivisions: int = 2) -> cw.TriangleMesh:
    """Two icospheres side by side along x, ``gap`` apart, as one mesh of two components."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    shift = radius + gap / 2
    vertices = np.vstack([s.vertices - [shift, 0, 0], s.vertices + [shift, 0, 0]])
    faces = np.vstack([s.faces, s.faces + len(s.vertices)])
    return cw.TriangleMesh(vertices, faces, name="two-spheres")


def peanut(subdivisions: int = 3) -> cw.TriangleMesh:
    """One closed surface with two lobes joined by a narrow waist at x = 0 (a connected mesh)."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    x, y, z = s.vertices.T
    waist = 1.0 - 0.75 * np.exp(-((x / 0.35) ** 2))
    vertices = np.stack([6.0 * x, 4.0 * y * waist, 4.0 * z * waist], axis=1)
    return cw.TriangleMesh(vertices, s.faces, name="peanut")


def approach(sim: cw.Simulation) -> None:
    """Drive the parts x < 0 and x > 0 toward each other at SPEED."""
    x = sim.mesh.vertices
    velocity = np.zeros_like(x)
    velocity[:, 0] = np.where(x[:, 0] < 0.0, SPEED, -SPEED)
    sim.device_state.v.assign(velocity.astype(np.float32))


def simulate(mesh, device, *, frames=6, steps=20, section=None, solver=None, model=None, start=approach):
    """Run and return (sim, per-frame list of float64-checked intersecting pairs, per-frame measures)."""
    scene = cw.Scene(
        mesh=mesh,
        model={"growth_rate": 0.0, **(model or {})},
        solver={"steps_per_frame": steps, **(solver or {})},
        self_intersection=section,
    )
    sim = cw.Simulation(scene, device=device)
    start(sim)
    pairs, measures = [], []
    for _ in range(frames):
        sim.step(steps)  # unchecked: the kick would trip the energy check, which is not under test
        pairs.append(intersecting_pairs(sim.positions(), sim.faces))
        measures.append(sim.measures())
    return sim, pairs, measures


def step_until(sim: cw.Simulation, done, *, limit: int = 200):
    """Step ``sim`` one solver step at a time (its state updated in place) until ``done()`` holds
    after a step; return that step's (state_in, state_out)."""
    for _ in range(limit):
        state_in = sim.device_state
        state_out = state_in.clone()
        sim.constraints.reset()
        sim.solver.step(state_in, state_out, sim.dt)
        if done():
            return state_in, state_out
        state_in.assign(state_out)
    raise AssertionError(f"the condition did not hold within {limit} steps")


def assert_never_intersects(pairs, measures):
    assert all(len(p) == 0 for p in pairs), [len(p) for p in pairs]
    assert all(m["self_intersections"] == 0 for m in measures)
    assert max(m["constrained_vertices"] for m in measures) > 0  # the rule had work to do


@pytest.mark.parametrize("make", [two_spheres, peanut], ids=["two-spheres", "peanut-lobes"])
def test_parts_driven_into_each_other_never_intersect(device, make):
    # Without the constraint the same run does intersect: the scene is a real test of the rule.
    _, free_pairs, _ = simulate(make(), device, section=None)
    assert max(len(p) for p in free_pairs) > 0
    sim, pairs, measures = simulate(make(), device, section={})
    assert_never_intersects(pairs, measures)
    assert "self_intersection" in sim.terms
    # Each step runs one test and one more per correction pass: the frames' passes add up to the rest.
    si = sim.constraints.self_intersection.correction
    steps = sim.step_count
    assert sum(m["correction_passes"] for m in measures) == int(si.tests.numpy()[0]) - steps > 0
    assert all(m["fallback_steps"] == 0 for m in measures) and int(si.fallbacks.numpy()[0]) == 0


def test_implicit_integrator_keeps_the_rule(device):
    _, pairs, measures = simulate(two_spheres(), device, section={}, solver={"integrator": "newmark-implicit"})
    assert_never_intersects(pairs, measures)


def test_one_pass_then_the_fallback_still_keeps_the_rule(device):
    # With a single search per step, any pair found is resolved by the fallback (every moved
    # vertex back to its previous position), which is valid by construction.
    sim, pairs, measures = simulate(two_spheres(), device, section={"max_passes": 1})
    assert_never_intersects(pairs, measures)
    fallbacks = int(sim.constraints.self_intersection.correction.fallbacks.numpy()[0])
    assert fallbacks > 0 and sum(m["fallback_steps"] for m in measures) == fallbacks  # counted, frame by frame
    assert all(m["correction_passes"] == 0 for m in measures)  # one test a step: no pass


def test_thickness_keeps_facing_parts_apart(device):
    thickness = 0.4

    def gap(sim):
        x = sim.positions()
        left = x[: len(x) // 2, 0].max()
        right = x[len(x) // 2:, 0].min()
        return right - left

    plain, _, _ = simulate(two_spheres(gap=1.0), device, section={})
    padded, pairs, measures = simulate(two_spheres(gap=1.0), device, section={"thickness": thickness})
    assert_never_intersects(pairs, measures)
    # Closest approach of the two spheres' poles: in contact without, held near the thickness with.
    assert gap(plain) < 0.25 * thickness
    assert gap(padded) > 0.5 * thickness
    # The flattened faces held apart are nearly coplanar neighbours: none may be taken for an
    # intersection (a false positive there is found again at the start-of-step positions, and
    # every later step falls back: the surface freezes).
    assert int(padded.constraints.self_intersection.correction.fallbacks.numpy()[0]) == 0


def test_graph_replay_matches_plain_launches_bit_for_bit(device):
    runs = []
    for graph in (True, False):
        scene = cw.Scene(mesh=two_spheres(), model={"growth_rate": 0.0}, solver={"steps_per_frame": 10}, self_intersection={})
        sim = cw.Simulation(scene, device=device, graph=graph)
        approach(sim)
        sim.step(40)
        runs.append(sim.positions())
    assert np.array_equal(runs[0], runs[1])


def test_initial_self_intersection_is_an_input_error(device):
    s = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    vertices = s.vertices.copy()
    vertices[0] = -1.2 * vertices[0]  # pushed through the far side
    mesh = cw.TriangleMesh(vertices, s.faces, name="dented.ply")
    expected = intersecting_pairs(vertices, s.faces)
    assert len(expected) > 0
    with pytest.raises(cw.MeshError) as caught:
        cw.Simulation(cw.Scene(mesh=mesh, self_intersection={}), device=device)
    text = str(caught.value)
    assert "dented.ply" in text and "intersects itself" in text and "\n" not in text
    assert f"{len(expected)} pairs" in text
    t, u = expected[0]
    assert f"({t}, {u})" in text


def test_disabled_or_absent_builds_nothing(device):
    for section in (None, {"enabled": False}):
        sim = cw.Simulation(cw.Scene(mesh=two_spheres(), self_intersection=section), device=device)
        assert sim.constraints is None
        assert "self_intersection" not in sim.terms
        assert "self_intersections" not in sim.measures()


def test_the_pair_list_holds_every_near_pair(device):
    # Brute force in float64: every pair of triangles sharing no vertex with two vertices closer than
    # the list distance must be listed (a necessary condition of being within it), and every listed
    # pair must have bounding boxes within that distance.
    scene = cw.Scene(mesh=two_spheres(gap=0.3), model={"growth_rate": 0.0}, self_intersection={})
    sim = cw.Simulation(scene, device=device)
    sim.step(1)
    si = sim.constraints.self_intersection.correction
    x, faces = sim.positions() - sim.model.origin, sim.faces
    delta = float(si.delta.numpy()[0])
    total = int(si.pair_total.numpy()[0])
    listed = listed_pairs(si)
    assert 0 < total <= len(si.near_pairs) and len(listed) == total
    close = np.argwhere(np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2) < delta)
    triangles_of = [[] for _ in range(len(x))]
    for t, f in enumerate(faces):
        for i in f:
            triangles_of[i].append(t)
    expected = set()
    for i, j in close:
        for t in triangles_of[i]:
            for u in triangles_of[j]:
                if t != u and not set(faces[t]) & set(faces[u]):
                    expected.add((min(t, u), max(t, u)))
    assert expected and expected <= listed
    lo, hi = x[faces].min(axis=1), x[faces].max(axis=1)
    for t, u in listed:
        assert np.all(lo[t] - hi[u] <= delta * (1 + 1e-5)) and np.all(lo[u] - hi[t] <= delta * (1 + 1e-5))


def test_the_list_is_rebuilt_only_after_a_vertex_moved_far(device):
    # Approaching at a steady speed, a list lasts several steps;
    # asked to rebuild every step, it does. The rule holds either way.
    for every_step in (False, True):
        scene = cw.Scene(mesh=two_spheres(gap=3.0), model={"growth_rate": 0.0}, self_intersection={})
        sim = cw.Simulation(scene, device=device)
        approach(sim)
        si = sim.constraints.self_intersection.correction
        si.rebuild_every_step = every_step
        builds = []
        for _ in range(8):
            before = int(si.builds.numpy()[0])
            sim.step(20)
            builds.append(int(si.builds.numpy()[0]) - before)
            assert len(intersecting_pairs(sim.positions(), sim.faces)) == 0
        if every_step:
            assert builds == [20] * 8
        else:
            assert builds[0] >= 1 and all(b < 10 for b in builds), builds  # the first step builds
        assert sim.measures()["constrained_vertices"] > 0


def test_an_overflowing_list_falls_back_to_the_direct_search(device, monkeypatch):
    # With room for one pair and one candidate, a build in contact overflows: its steps search the BVH directly,
    # which finds the same pairs, so the run is the same bit for bit and keeps the rule.
    reference, _, _ = simulate(two_spheres(), device, section={}, frames=4)
    monkeypatch.setattr(IntersectionCorrection, "PAIRS_PER_TRIANGLE", 0)
    monkeypatch.setattr(IntersectionCorrection, "CANDIDATES_PER_TRIANGLE", 0)
    sim, pairs, measures = simulate(two_spheres(), device, section={}, frames=4)
    assert_never_intersects(pairs, measures)
    si = sim.constraints.self_intersection.correction
    assert len(si.near_pairs) == len(si.candidates) == 1 and int(si.overflow.numpy()[0]) == 1
    assert np.array_equal(sim.positions(), reference.positions())


def listed_pairs(si) -> set:
    return {tuple(int(i) for i in p) for p in si.listed_pairs()}


def test_a_build_lists_the_same_pairs_whatever_its_rows_hold(device, monkeypatch):
    # A build's thread appends the partners that fit its row with one reservation and the rest
    # one at a time: rows of two (most triangles in contact have more partners, some fewer) must
    # give the same candidates and the same list as rows that hold them all, and the same run.
    def build(row):
        monkeypatch.setattr(IntersectionCorrection, "CANDIDATE_ROW", row)
        sim, pairs, measures = simulate(two_spheres(), device, section={}, frames=4)
        si = sim.constraints.self_intersection.correction
        x = sim.device_state.x
        si.invalidate()
        si._build_list(x, x)
        candidates = {tuple(int(i) for i in p) for p in si.candidates.numpy()[: int(si.pair_list.candidate_total.numpy()[0])]}
        return sim, si, candidates, pairs, measures

    reference, full, full_candidates, _, _ = build(32)
    sim, narrow, candidates, pairs, measures = build(2)
    assert_never_intersects(pairs, measures)
    partners = np.bincount([t for t, _ in full_candidates])
    assert np.any(partners > 2) and np.any((partners > 0) & (partners <= 2))  # both ways of appending
    assert int(full.overflow.numpy()[0]) == int(narrow.overflow.numpy()[0]) == 0
    assert candidates == full_candidates and len(candidates) == int(narrow.pair_list.candidate_total.numpy()[0])
    assert listed_pairs(narrow) == listed_pairs(full) and len(listed_pairs(full)) > 0
    assert np.array_equal(sim.positions(), reference.positions())


def test_a_build_far_over_capacity_stops_counting(device):
    # A list distance as large as the mesh makes every pair a candidate (about 200,000 here, ten
    # times the room): the build must flag the overflow and stop each thread at its first pair
    # that does not fit, so that the count stays under capacity + (row + 1) per triangle (a count
    # of every pair could pass the int32 range on a large mesh and wrap to a negative slot).
    scene = cw.Scene(mesh=two_spheres(), model={"growth_rate": 0.0}, self_intersection={})
    sim = cw.Simulation(scene, device=device)
    si = sim.constraints.self_intersection.correction
    x = sim.device_state.x
    si.pair_list.motion.fill_(1.0e3)  # as if the step had moved a vertex 1 m: delta = 4 m
    si._build_list(x, x)
    T, capacity = len(sim.faces), len(si.candidates)
    every_pair = T * (T - 1) // 2
    assert float(si.delta.numpy()[0]) == 4.0e3 and int(si.overflow.numpy()[0]) == 1
    total = int(si.candidate_count.numpy()[0])
    assert capacity <= total <= capacity + (si.CANDIDATE_ROW + 1) * T < every_pair // 5
    faces = sim.faces
    for t, u in si.candidates.numpy():
        assert 0 <= t < u < T and not set(faces[t]) & set(faces[u])


def test_the_rest_state_follows_the_vertices_put_back(device):
    # After a step whose rule put vertices back, the rest lengths must be those the separate
    # rest-state update computes at the final positions (relaxation made fast, so that they show
    # which lengths they relaxed to).
    fast = {"growth_rate": 0.0, "elastic_relaxation_time": 0.2, "bending_relaxation_time": 0.2}
    scene = cw.Scene(mesh=two_spheres(), model=fast, self_intersection={})
    sim = cw.Simulation(scene, device=device, graph=False)
    approach(sim)
    si = sim.constraints.self_intersection.correction
    state_in, state_out = step_until(sim, lambda: int(si.passes.numpy()[0]) > 1)  # a step that put vertices back
    expected = state_out.clone()
    sim.solver._update_rest_state(state_in, expected, sim.dt)
    for field in ("rest_length", "bending_rest_length"):
        np.testing.assert_allclose(getattr(state_out, field).numpy(), getattr(expected, field).numpy(), rtol=1e-6, err_msg=field)
    put_back = sim.constraints.moved.numpy().astype(bool)  # marked: the vertices the rule put back, at x_n
    assert put_back.any()
    np.testing.assert_array_equal(state_out.x.numpy()[put_back], state_in.x.numpy()[put_back])


def test_the_step_marks_exactly_the_vertices_its_constraints_moved(device):
    # The constraint stage's marks (constraints.moved) of a step with put-backs: every vertex
    # left unmarked is where the integrator put it (the same step without constraints, bit for
    # bit), every marked one back at its start; the rest-state refresh relies on it.
    fast = {"growth_rate": 0.0, "elastic_relaxation_time": 0.2, "bending_relaxation_time": 0.2}
    sim = cw.Simulation(cw.Scene(mesh=two_spheres(), model=fast, self_intersection={}), device=device, graph=False)
    free = cw.Simulation(cw.Scene(mesh=two_spheres(), model=fast), device=device, graph=False)
    approach(sim)
    si = sim.constraints.self_intersection.correction
    state_in, state_out = step_until(sim, lambda: int(si.passes.numpy()[0]) > 1)
    free_out = state_in.clone()
    free.solver.step(state_in, free_out, sim.dt)
    moved = sim.constraints.moved.numpy().astype(bool)
    x, x_free, x_start = state_out.x.numpy(), free_out.x.numpy(), state_in.x.numpy()
    assert moved.any() and not moved.all()
    np.testing.assert_array_equal(x[~moved], x_free[~moved])
    np.testing.assert_array_equal(x[moved], x_start[moved])
    assert np.any(x_free[moved] != x_start[moved], axis=1).all()  # each marked vertex had moved


def test_overflowing_hits_put_every_moved_vertex_back(device, monkeypatch):
    # With room for one hit, the first step in contact that finds two or more intersecting pairs
    # must end where it started (every moved vertex back, at rest): the valid state. With room
    # for the hits, the same step keeps the vertices that are not part of a pair where they moved.
    room = IntersectionCorrection.HITS_PER_TRIANGLE

    def first_step_with_hits(capacity_per_triangle):
        monkeypatch.setattr(IntersectionCorrection, "HITS_PER_TRIANGLE", capacity_per_triangle)
        scene = cw.Scene(mesh=two_spheres(), model={"growth_rate": 0.0}, self_intersection={})
        sim = cw.Simulation(scene, device=device, graph=False)
        approach(sim)
        si = sim.constraints.self_intersection.correction
        si.count_work()
        hits = [0]

        def first_test_found_two():  # the step's first test found two pairs or more
            found = si.work_counts()["hits_by_pass"][0]
            step_hits, hits[0] = found - hits[0], found
            return step_hits > 1

        return (si, *step_until(sim, first_test_found_two))

    si, state_in, state_out = first_step_with_hits(0)
    assert len(si.hits) == 1
    # counted as the fallback, not as a correction pass: one test, and the step ended with nothing left to test
    counts = si.work_counts()
    assert int(si.passes.numpy()[0]) == 1 and int(si.fallbacks.numpy()[0]) == 1 and int(si.again.numpy()[0]) == 0
    assert counts["fallback_passes"] == 1 and counts["tested_by_pass"][1] == 0
    np.testing.assert_array_equal(state_out.x.numpy(), state_in.x.numpy())
    assert not state_out.v.numpy().any()  # every vertex moved in the step, so every one is at rest
    si, state_in, state_out = first_step_with_hits(room)
    assert (state_out.x.numpy() != state_in.x.numpy()).any(axis=1).sum() > 0
    assert len(intersecting_pairs(state_out.x.numpy(), si.worlds.faces.numpy())) == 0


@pytest.mark.parametrize("overflow", [False, True], ids=["listed", "overflowed"])
def test_a_saved_list_is_the_same_whatever_order_its_pairs_were_found_in(device, overflow, monkeypatch):
    # On a GPU the build's threads reserve their slots in any order, and where a build overflows,
    # which pairs found room is a race: a saved state keeps the pairs sorted, and none of an
    # overflowed list (its next step builds again). Put back in reverse order, the state steps to
    # the same bits as the run that never stopped.
    if overflow:
        monkeypatch.setattr(IntersectionCorrection, "PAIRS_PER_TRIANGLE", 0)
        monkeypatch.setattr(IntersectionCorrection, "CANDIDATES_PER_TRIANGLE", 0)
    sim, _, _ = simulate(two_spheres(), device, section={}, frames=2)
    state = sim.state()
    pairs = state.pair_list["near_pairs"]
    si = sim.constraints.self_intersection.correction
    if overflow:
        assert int(si.overflow.numpy()[0]) == 1 and len(pairs) == 0 and state.pair_list["pair_total"][0] == 0
    else:
        assert len(pairs) > 1 and np.array_equal(pairs, pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))])
        assert {tuple(p) for p in pairs} == listed_pairs(si)
        state.pair_list["near_pairs"] = pairs[::-1].copy()
    other = cw.Simulation(sim.scene, device=device)
    other.set_state(state)
    sim.step(20)
    other.step(20)
    np.testing.assert_array_equal(other.device_state.x.numpy(), sim.device_state.x.numpy())
    np.testing.assert_array_equal(other.device_state.rest_length.numpy(), sim.device_state.rest_length.numpy())


def test_an_initial_mesh_names_its_first_pairs_in_order_however_many(device):
    # More pairs than the search records: the message names the lexicographically first ones, as
    # on every run and device, not the first a GPU's threads happened to find.
    s = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    vertices = s.vertices.copy()
    cap = vertices[:, 2] > 4.9
    vertices[cap, 2] *= -1.2  # a cap of 7 vertices pushed through the far side
    expected = intersecting_pairs(vertices, s.faces)
    expected = expected[np.lexsort((expected[:, 1], expected[:, 0]))]
    assert len(expected) > cw.constraints.SelfIntersection.REPORTED_PAIRS
    with pytest.raises(cw.MeshError) as caught:
        cw.Simulation(cw.Scene(mesh=cw.TriangleMesh(vertices, s.faces, name="capped.ply"), self_intersection={}), device=device)
    listed = ", ".join(f"({t}, {u})" for t, u in expected[:5])
    assert f"{len(expected)} pairs" in str(caught.value) and f"(first: {listed})" in str(caught.value)


def test_a_state_that_already_intersects_is_held_and_its_step_ends(device):
    # A state set by the caller may break the rule before a step (the initial check sees only the
    # scene's mesh). No correction mends it: the first step must use its passes, fall back to
    # where it started, and end (the test after the fallback has nothing to test).
    passes = 3
    scene = cw.Scene(mesh=two_spheres(), model={"growth_rate": 0.0}, self_intersection={"max_passes": passes})
    sim = cw.Simulation(scene, device=device)
    x = sim.device_state.x.numpy()
    x[x[:, 0] > 0.0, 0] -= 1.0  # the right sphere 0.4 mm into the left one
    sim.device_state.x.assign(x)
    assert len(intersecting_pairs(x, sim.faces)) > 0
    approach(sim)
    sim.step(1)
    si = sim.constraints.self_intersection.correction
    np.testing.assert_array_equal(sim.device_state.x.numpy(), x)
    assert int(si.fallbacks.numpy()[0]) == 1 and int(si.tests.numpy()[0]) == passes
    measures = sim.measures()
    assert measures["fallback_steps"] == 1 and measures["correction_passes"] == passes - 1


def test_a_test_after_a_correction_finds_every_intersecting_pair(device):
    # A test after a correction pass looks only at the listed pairs with a triangle that the pass
    # moved; it must still find every pair that intersects then, as the float64 checker sees it.
    # The lobes are driven together with random velocities, so that corrections cascade (a pass
    # puts back vertices whose other triangles then meet others). No clearance: the hits are then
    # exactly the intersecting pairs.
    mesh = peanut(subdivisions=4)
    scene = cw.Scene(mesh=mesh, model={"growth_rate": 0.0}, self_intersection={"clearance": 0})
    sim = cw.Simulation(scene, device=device, graph=False)
    approach(sim)
    noise = np.random.default_rng(0).standard_normal((mesh.num_vertices, 3))
    sim.device_state.v.assign(sim.device_state.v.numpy() + (1.5 * SPEED * noise).astype(np.float32))
    si = sim.constraints.self_intersection.correction
    full_pass, found_pairs = si._pass, []

    def checked_pass(x_prev, x, v, constrained, moved, ring):
        tests = int(si.tests.numpy()[0])
        full_pass(x_prev, x, v, constrained, moved, ring)
        if int(si.tests.numpy()[0]) == tests + 1:  # a test after a correction (not the first, idle or the fallback)
            # it tested the positions it leaves in x: the last test's hits are back, its own are not yet
            slot = ring[2]
            start = int(si.ring["pass_first"].numpy()[slot])
            found = sorted(map(tuple, si.hits.numpy()[start : start + int(si.ring["pass_stored"].numpy()[slot])].tolist()))
            expected = sorted(map(tuple, intersecting_pairs(x.numpy(), sim.faces).tolist()))
            assert found == expected, (found, expected)
            found_pairs.append(len(found))

    si._pass = checked_pass  # the step's passes call it through the instance
    step_until(sim, lambda: sum(n > 0 for n in found_pairs) >= 10)  # ten later tests that found pairs


@wp.kernel
def _narrow_phase(
    x: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.vec3i), ours: int, out: wp.array(dtype=wp.int32)
):
    """out[k]: whether triangles 2k and 2k + 1 intersect, by the step's predicate (ours = 1) or by
    wp.intersect_tri_tri (Moller's test, with its absolute tolerance) on the coordinates (ours = 0)."""
    k = wp.tid()
    f = faces[2 * k]
    g = faces[2 * k + 1]
    if ours == 1:
        out[k] = wp.where(C.triangles_intersect(x, f, g), 1, 0)
    else:
        o = wp.vec3(0.0)
        out[k] = wp.intersect_tri_tri(
            C.relative_double(x[f[0]], o), C.relative_double(x[f[1]], o), C.relative_double(x[f[2]], o),
            C.relative_double(x[g[0]], o), C.relative_double(x[g[1]], o), C.relative_double(x[g[2]], o),
        )


def _predicate(pairs: np.ndarray, device: str, *, ours: bool = True) -> np.ndarray:
    """(N,) bool: the kernel's verdict on (N, 2, 3, 3) triangle pairs (rounded to float32)."""
    x = wp.array(pairs.reshape(-1, 3).astype(np.float32), dtype=wp.vec3, device=device)
    faces = wp.array(np.arange(6 * len(pairs), dtype=np.int32).reshape(-1, 3), dtype=wp.vec3i, device=device)
    out = wp.zeros(len(pairs), dtype=wp.int32, device=device)
    wp.launch(_narrow_phase, dim=len(pairs), inputs=[x, faces, int(ours)], outputs=[out], device=device)
    return out.numpy().astype(bool)


def _hovering_pair(height: float) -> np.ndarray:
    """Triangle A in a tilted plane, and B with one corner ``height`` above A's interior (below it
    if negative: B then pierces A) and the two others one unit above."""
    a = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 1.0], [0.0, 2.0, 1.0]])
    normal = np.array([-0.5, -0.5, 1.0]) / np.linalg.norm([-0.5, -0.5, 1.0])
    tip = np.array([0.6, 0.6, 0.6]) + height * normal
    b = np.array([tip, tip + normal + [0.5, -0.5, 0.0], tip + normal + [-0.5, 0.5, 0.0]])
    return np.stack([a, b])


@pytest.mark.parametrize("unit", [1.0e-3, 1.0e-2, 1.0, 1.0e3], ids=["um-scale", "cm-scale", "1", "km-scale"])
def test_the_narrow_phase_does_not_depend_on_the_length_unit(device, unit):
    # The same configurations in other units get the same verdicts, those of the float64 checker:
    # random pairs, and a corner hovering just above (or dipping just below) a face, by 2.5e-6 of
    # the pair's size, inside the float32 plane rejection's tolerance.
    rng = np.random.default_rng(12)
    pairs = np.concatenate([rng.random((400, 2, 3, 3)), [_hovering_pair(5.0e-6), _hovering_pair(-5.0e-6)]])
    pairs = (pairs * unit).astype(np.float32).astype(np.float64)
    expected = np.array([cc_intersects(a, b) for a, b in pairs])
    assert 50 < expected.sum() < 350 and not expected[-2] and expected[-1]
    np.testing.assert_array_equal(_predicate(pairs, device), expected)
    if unit <= 1.0e-2:  # Moller's absolute tolerance alone calls the hovering corner a contact
        assert _predicate(pairs[-2:-1], device, ours=False)[0]


def test_the_narrow_phase_agrees_with_the_checker_on_hard_pairs(device):
    # Configurations exact in float32 where every predicate is decided on a boundary: the
    # checker's hand-made touching, piercing and coplanar pairs, coplanar pairs in a tilted plane,
    # and random pairs with an edge lying in the other's plane, each in every corner order and
    # both triangle orders.
    rng = np.random.default_rng(13)
    cases = [(A, np.asarray(b, dtype=np.float64)) for b in [*INTERSECTING.values(), *DISJOINT.values()]]
    for _ in range(60):  # coplanar pairs with small integer coordinates in the plane z = x + 2 y
        uv = rng.integers(-3, 4, size=(2, 3, 2)).astype(np.float64)
        tri = np.concatenate([uv, (uv[..., :1] + 2.0 * uv[..., 1:])], axis=-1)
        if all(np.linalg.norm(np.cross(t[1] - t[0], t[2] - t[0])) > 0 for t in tri):
            cases.append((tri[0], tri[1]))
    for _ in range(60):  # an edge of B in A's plane z = 0, its third corner off it
        a = np.concatenate([rng.integers(-3, 4, size=(3, 2)), np.zeros((3, 1))], axis=1).astype(np.float64)
        b = np.concatenate([rng.integers(-3, 4, size=(3, 2)), [[0], [0], [rng.choice([-2, 2])]]], axis=1).astype(np.float64)
        if np.linalg.norm(np.cross(a[1] - a[0], a[2] - a[0])) > 0 and np.linalg.norm(np.cross(b[1] - b[0], b[2] - b[0])) > 0:
            cases.append((a, b))
    pairs = np.array([np.stack(v) for a, b in cases for v in _variants(a, b)]).astype(np.float32).astype(np.float64)
    expected = np.array([cc_intersects(a, b) for a, b in pairs])
    assert 0.2 < expected.mean() < 0.8
    got = _predicate(pairs, device)
    wrong = np.flatnonzero(got != expected)
    assert len(wrong) == 0, (len(wrong), pairs[wrong[:3]].tolist(), expected[wrong[:3]].tolist())


# Two triangles of the 1.3M-triangle phantom (subdivisions 8) in its ellipsoid skull after 250
# steps at dt 0.005, as the step holds them (float32, mm, relative to the mesh centroid): nearly
# coplanar neighbours 0.1 mm apart, B's corners 1e-5 to 1.3e-4 mm off A's plane. Moller's test
# flagged them, and the whole surface froze from that step on.
FINE_PHANTOM_PAIR = np.array([
    [[-29.705705642700195, -4.7449164390563965, -9.060075759887695],
     [-29.6494140625, -4.85178804397583, -9.115443229675293],
     [-29.705646514892578, -4.851259708404541, -9.02535629272461]],
    [[-29.64949607849121, -4.639103889465332, -9.18496036529541],
     [-29.64952850341797, -4.745438575744629, -9.1502103805542],
     [-29.705615997314453, -4.638586044311523, -9.094775199890137]],
])


def test_nearly_coplanar_neighbours_of_a_fine_mesh_are_apart(device):
    pairs = np.array([np.stack(v) for v in _variants(*FINE_PHANTOM_PAIR)])
    assert not any(cc_intersects(a, b) for a, b in pairs)
    assert not _predicate(pairs, device).any()
    if device == "cpu":  # what the step used before (its verdict, not ours, on the CPU build of Warp)
        assert _predicate(FINE_PHANTOM_PAIR[None], device, ours=False)[0]


def test_a_run_records_and_warns_of_the_steps_that_fell_back(device, tmp_path, capsys):
    # Two spheres growing into each other with one test a step: every step that finds a pair falls
    # back. The run's measures.csv must count them per frame, and the run must say so once.
    scene = cw.Scene(
        mesh=two_spheres(gap=0.2),
        model={"growth_rate": 0.05, "carrying_capacity": 4.0},
        solver={"frames": 3, "steps_per_frame": 20},
        output={"formats": []},
        self_intersection={"max_passes": 1},
    )
    cw.run(scene, out=tmp_path / "run", device=device, quiet=False, progress=lambda p: None)
    with open(tmp_path / "run" / "measures.csv") as f:
        rows = list(csv.DictReader(f))
    fallbacks = [float(r["fallback_steps"]) for r in rows[1:]]
    assert sum(fallbacks) > 0 and all(float(r["correction_passes"]) == 0 for r in rows[1:])
    assert all(float(r["self_intersections"]) == 0 for r in rows)
    warnings = [line for line in capsys.readouterr().err.splitlines() if "fallback_steps" in line]
    first = next(frame for frame, n in enumerate(fallbacks, start=1) if n > 0)
    assert len(warnings) == 1 and f"frame {first}:" in warnings[0]


def test_later_passes_find_the_same_pairs_through_the_rows_as_through_the_whole_list(device):
    # A correction pass after the first reads only the rows of the triangles the last pass
    # stamped; with the rows marked unusable it reads the whole list instead. Both must test the
    # same pairs and find the same hits, pass by pass, so the two runs agree bit for bit. The
    # spheres stay within the rows' capacity, so the first run really reads rows in its passes.
    runs = []
    for whole_list in (False, True):
        scene = cw.Scene(mesh=two_spheres(subdivisions=3), model={"growth_rate": 0.0}, self_intersection={})
        sim = cw.Simulation(scene, device=device, graph=False)
        approach(sim)
        si = sim.constraints.self_intersection.correction
        si.count_work()
        read_rows = 0
        for _ in range(60):
            if whole_list:
                si.row_overflow.fill_(1)
                si.pair_list.row_overflowed.fill_(1)
            tests = int(si.tests.numpy()[0])
            sim.step(1)
            passes = int(si.tests.numpy()[0]) - tests - 1
            read_rows += passes > 0 and int(si.row_overflow.numpy()[0]) == 0 and int(si.overflow.numpy()[0]) == 0
        work = si.work_counts()
        runs.append((sim.positions(), work["tested_by_pass"], work["hits_by_pass"], read_rows))
    (rows_x, rows_tested, rows_hits, rows_read), (list_x, list_tested, list_hits, _) = runs
    assert rows_read >= 20  # steps with correction passes that read the rows
    assert sum(rows_tested[1:]) > 0 and sum(rows_hits[1:]) > 0  # later passes had pairs to test and hits
    assert rows_tested == list_tested and rows_hits == list_hits
    assert np.array_equal(rows_x, list_x)
