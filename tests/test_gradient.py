"""Gradients of a run (cw.grad): the differentiable forward is the production run, and the
adjoint matches finite differences, term by term, with and without skull contact.

Tolerances: without constraints the finite differences run on the float64 reference
(tests/reference.py) with a relative step of 1e-4, so their own error is about 1e-8; the Warp
adjoint runs in float32 through 30 steps, whose rounding gives relative errors of about 1e-5;
we allow 1e-3. With a skull there is no float64 forward: central differences of the float32 run
with a relative step of 1e-2 are good to about 2e-3 (rounding of the loss over 2h, and the h^2
term); out of contact we allow 1e-2. In contact the adjoint is the projection onto the wall's
tangent plane and leaves out the wall's curvature, whose effect is of the order of the
penetration depth over the radius; the measured errors are 0.3 % (growth rate) and 1.5 %
(initial positions) with every vertex on the wall, and we allow 2 % and 5 %. In self-contact the
adjoint is exact for the run with the rule's corrections held fixed (central differences of that
run agree to 0.5 %; we allow 1e-2); against the run itself it is approximate, with errors
measured on four targets of at most 8 % (growth rate), 8.5 % (carrying capacity) and 4 % (initial
positions) along its own gradient on the contact patch and 3.4 %, 3.6 % and 0.2 % over the whole
surface; we allow 12 %, 12 %, 6 % and 5 %, 5 %, 1 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import cortexwarp as cw
import reference as ref
from cortexwarp.errors import CortexwarpError
from cortexwarp.gradient import WRT, RunGradient, SurfaceDistance, VertexDistance, gradient_memory

DT = 0.05
STEPS = 30

# Each term on its own (growth always on: the gradients with respect to m and k go through it).
OFF = dict(elastic_stiffness=0.0, bending_stiffness=0.0, elastic_relaxation_time=math.inf,
           bending_relaxation_time=math.inf, damping=0.0)
TERMS = {
    "elastic": dict(OFF, elastic_stiffness=1.0),
    "bending": dict(OFF, bending_stiffness=5.0),
    "elastic_plasticity": dict(OFF, elastic_stiffness=1.0, elastic_relaxation_time=2.0),
    "bending_plasticity": dict(OFF, bending_stiffness=5.0, bending_relaxation_time=3.0),
    "damping": dict(OFF, elastic_stiffness=1.0, damping=0.5),
    "all": dict(elastic_stiffness=1.0, bending_stiffness=5.0, elastic_relaxation_time=2.0,
                bending_relaxation_time=3.0, damping=0.5),
}
GROWTH = dict(growth_rate=0.5, carrying_capacity=40.0)


def _sphere():
    return ref.jittered_sphere(1, 10.0, 0.05, seed=3)


def _target(x, seed=0):
    return 1.1 * x + np.random.default_rng(seed).normal(0.0, 0.1, x.shape)


def _scene(x, faces, model, **sections):
    return cw.Scene(mesh=cw.TriangleMesh(x, faces), model=model, solver={"dt": DT, "frames": 3, "steps_per_frame": 10}, **sections)


@pytest.mark.parametrize("term", list(TERMS))
def test_gradient_matches_float64_finite_differences(device, term):
    x, faces = _sphere()
    model = dict(TERMS[term], **GROWTH)
    target = _target(x)
    loss = VertexDistance(target)
    # Two loss times: a loss of several frames.
    g = cw.grad(_scene(x, faces, model), {17 * DT: loss, STEPS * DT: loss},
                wrt=("growth_rate", "carrying_capacity", "initial_positions"), device=device, checkpoint_every=7)

    def reference_loss(x0=x, m=0.5, k=40.0):
        sim = ref.ReferenceSimulation(x0, faces, **dict(TERMS[term], growth_rate=m, carrying_capacity=k), dt=DT)
        sim.step(17)
        total = np.mean(np.sum((sim.x - target) ** 2, axis=1))
        sim.step(STEPS - 17)
        return total + np.mean(np.sum((sim.x - target) ** 2, axis=1))

    assert g.loss == pytest.approx(reference_loss(), rel=1e-5)
    rng = np.random.default_rng(1)
    for name, base, key in (("growth_rate", 0.5, "m"), ("carrying_capacity", 40.0, "k")):
        d = rng.uniform(-1.0, 1.0, len(faces))
        h = 1e-4 * base
        fd = (reference_loss(**{key: base + h * d}) - reference_loss(**{key: base - h * d})) / (2 * h)
        assert abs(fd) > 1e-9
        assert float(g[name] @ d) == pytest.approx(fd, rel=1e-3), name
    d = rng.normal(0.0, 1.0, x.shape)
    h = 1e-5
    fd = (reference_loss(x0=x + h * d) - reference_loss(x0=x - h * d)) / (2 * h)
    assert float(np.sum(g["initial_positions"] * d)) == pytest.approx(fd, rel=1e-3)


def _phantom_scene(**sections):
    mesh = cw.make_phantom(subdivisions=1, shape="ellipsoid")
    mesh = cw.TriangleMesh(0.3 * mesh.vertices, mesh.faces)
    model = dict(growth_rate=0.6, carrying_capacity=60.0, elastic_relaxation_time=5.0, bending_relaxation_time=8.0)
    return mesh, cw.Scene(mesh=mesh, model=model, solver={"frames": 4, "steps_per_frame": 10}, **sections)


@pytest.mark.parametrize("constraints", ["none", "skull and self-intersection in contact"])
def test_forward_is_the_production_run(device, constraints):
    x, faces = ref.icosphere(1, 10.0)
    sections = {}
    if constraints != "none":
        sections = {"skull": {"ellipsoid": {"center": [0.0, 0.0, 0.0], "radii": [10.2] * 3}}, "self_intersection": {}}
    scene = _scene(x, faces, dict(TERMS["all"], **GROWTH), **sections)
    steps = 80
    sim = cw.Simulation(scene, device=device)
    sim.step(steps)
    if constraints != "none":
        assert sim.measures()["constrained_vertices"] == len(x)
    g = cw.grad(scene, VertexDistance(x), time=steps * DT, device=device, checkpoint_every=7)
    fitted = g.positions[steps * DT]
    if device == "cpu":
        np.testing.assert_array_equal(fitted, sim.positions())
    else:  # the GPU compiler may fuse multiply-adds differently in the two kernels
        np.testing.assert_allclose(fitted, sim.positions(), rtol=0, atol=1e-4 * np.abs(sim.positions()).max())


def test_checkpointing_changes_neither_loss_nor_gradient_and_bounds_memory(device):
    mesh, scene = _phantom_scene()
    loss = VertexDistance(1.05 * mesh.vertices)
    results = {}
    for every in (1, 6, 40):
        engine = RunGradient(scene, steps=40, device=device, checkpoint_every=every)
        results[every] = engine({40: loss})
        m = engine.model
        assert engine.memory == gradient_memory(m.num_vertices, m.num_edges, m.num_triangles, 40, checkpoint_every=every)
    # Plain launches instead of captured graphs: the same numbers.
    results["plain"] = RunGradient(scene, steps=40, device=device, checkpoint_every=6, graph=False)({40: loss})
    for every in (1, 40, "plain"):
        # The loss sums over vertices with atomic adds, whose order a GPU does not fix.
        assert results[every].loss == pytest.approx(results[6].loss, rel=0 if device == "cpu" else 1e-6)
        np.testing.assert_allclose(results[every]["growth_rate"], results[6]["growth_rate"], rtol=1e-5, atol=1e-12)
    # sqrt(N) checkpoints: memory grows as sqrt(N), and the phantom's 20,000-step gradient fits 2 GB.
    small, large = (gradient_memory(10242, 30720, 20480, n, constrained=True) for n in (200, 20000))
    assert 8 < large / small < 12
    assert large < 2 * 2**30


@pytest.mark.parametrize("radius", [30.0, 10.2], ids=["out of contact", "in contact"])
def test_gradient_with_a_skull_against_finite_differences(device, radius):
    x, faces = ref.icosphere(1, 10.0)
    scene = _scene(x, faces, GROWTH, skull={"ellipsoid": {"center": [0.0, 0.0, 0.0], "radii": [radius] * 3}})
    steps = 80
    rng = np.random.default_rng(1)
    target = 1.2 * x + rng.normal(0.0, 0.3, x.shape)
    losses = {steps: VertexDistance(target), steps // 2: VertexDistance(target)}
    engine = RunGradient(scene, steps=steps, wrt=("growth_rate", "initial_positions"), device=device)
    g = engine(losses)
    on_wall = int(engine.sim.constraints.constrained.numpy().sum())
    assert on_wall == (0 if radius > 20 else len(x))
    tolerance = {"growth_rate": 1e-2, "initial_positions": 1e-2} if radius > 20 else {"growth_rate": 2e-2, "initial_positions": 5e-2}
    d = rng.uniform(0.5, 1.5, len(faces))
    h = 1e-2
    fd = (engine.value(losses, growth_rate=0.5 * (1 + h * d)) - engine.value(losses, growth_rate=0.5 * (1 - h * d))) / (2 * h * 0.5)
    assert float(g["growth_rate"] @ d) == pytest.approx(fd, rel=tolerance["growth_rate"])
    dx = rng.normal(0.0, 1.0, x.shape)
    fd = (engine.value(losses, initial_positions=x + h * dx) - engine.value(losses, initial_positions=x - h * dx)) / (2 * h)
    assert float(np.sum(g["initial_positions"] * dx)) == pytest.approx(fd, rel=tolerance["initial_positions"])


def test_surface_distance_is_symmetric_point_to_surface_and_its_gradient_matches(device):
    import warp as wp

    x, faces = _sphere()
    tx, tfaces = ref.icosphere(2, 11.0)  # another connectivity
    # In general position (no closest point equidistant from two faces, where the distance has a kink).
    q, _ = np.linalg.qr(np.random.default_rng(4).normal(size=(3, 3)))
    tx = tx @ q.T
    loss = SurfaceDistance(tx, tfaces, faces)
    xs = wp.array(x.astype(np.float32), dtype=wp.vec3, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        value = loss(xs)
    tape.backward(loss=value)
    # Every vertex of either sphere lies 0.4 to 1.6 mm from the other surface.
    assert 0.4**2 < float(value.numpy()[0]) < 1.6**2
    d = np.random.default_rng(2).normal(0.0, 1.0, x.shape)
    h = 1e-3

    def at(p):
        return float(loss(wp.array(p.astype(np.float32), dtype=wp.vec3, device=device)).numpy()[0])

    fd = (at(x + h * d) - at(x - h * d)) / (2 * h)
    assert float(np.sum(xs.grad.numpy() * d)) == pytest.approx(fd, rel=1e-2)


def test_bad_requests_are_errors(device):
    x, faces = _sphere()
    scene = _scene(x, faces, GROWTH)
    with pytest.raises(CortexwarpError, match="wrt"):
        cw.grad(scene, VertexDistance(x), wrt=("density",), device=device)
    with pytest.raises(CortexwarpError, match="whole number of steps"):
        cw.grad(scene, VertexDistance(x), time=0.123, device=device)
    implicit = cw.Scene(mesh=cw.TriangleMesh(x, faces), solver={"integrator": "newmark-implicit"})
    with pytest.raises(CortexwarpError, match="newmark-explicit"):
        cw.grad(implicit, VertexDistance(x), device=device)


def test_self_intersection_without_contact_leaves_the_gradient_as_it_is(device):
    # The rule puts nothing back here, and its correction counts as fixed: the same gradient.
    x, faces = _sphere()
    model = dict(TERMS["all"], **GROWTH)
    loss = VertexDistance(_target(x))
    wrt = ("growth_rate", "initial_positions")
    free = cw.grad(_scene(x, faces, model), loss, wrt=wrt, device=device)
    ruled = cw.grad(_scene(x, faces, model, self_intersection={}), loss, wrt=wrt, device=device)
    assert ruled.loss == pytest.approx(free.loss, rel=0 if device == "cpu" else 1e-6)
    for name in wrt:
        np.testing.assert_allclose(ruled[name], free[name], rtol=1e-6, atol=1e-12)


class _Corrections:
    """Stands in for a RunGradient's self-intersection rule: records what the rule does to x and v
    in each step of a run of ``steps`` steps (in one segment, so its calls go step by step in
    order in every pass), or, once ``frozen``, adds those recorded displacements instead."""

    def __init__(self, rule, steps: int):
        self.rule, self.steps, self.calls, self.frozen = rule, steps, 0, False
        self.recorded: list[tuple[np.ndarray, np.ndarray]] = []

    def apply(self, x_prev, x, v, constrained, moved, *, fused):
        step = self.calls % self.steps
        self.calls += 1
        if self.frozen:
            dx, dv = self.recorded[step]
            x.assign(x.numpy() + dx)
            v.assign(v.numpy() + dv)
            return
        before_x, before_v = x.numpy().copy(), v.numpy().copy()
        self.rule.apply(x_prev, x, v, constrained, moved, fused=fused)
        self.recorded.append((x.numpy() - before_x, v.numpy() - before_v))

    def moved(self) -> np.ndarray:
        """(steps, V) bool: the vertices the rule moved in each step of the first pass."""
        return np.array([np.any(dx != 0.0, axis=1) for dx, _ in self.recorded[: self.steps]])


def test_gradient_in_self_contact(device):
    """Two spheres 0.3 mm apart grow into each other: from step 57 on the rule puts the vertices of
    the crossing triangles back (14 of 84). The adjoint is that of the corrected run with each
    step's correction held as a fixed displacement (central differences of exactly that run agree
    to their own error); against the run itself, where the rule holds those vertices, it is a good
    approximation only: the measured errors (docs/inverse.md) are asserted as bounds."""
    x1, f1 = ref.icosphere(1, 10.0)
    shift = np.array([10.15, 0.0, 0.0])
    x, faces = np.vstack([x1 - shift, x1 + shift]), np.vstack([f1, f1 + len(x1)])
    steps = 80
    scene = _scene(x, faces, dict(TERMS["all"], **GROWTH), self_intersection={})
    rng = np.random.default_rng(1)
    target = 1.2 * x + rng.normal(0.0, 0.3, x.shape)
    losses = {steps: VertexDistance(target), steps - 10: VertexDistance(target)}
    engine = RunGradient(scene, steps=steps, wrt=WRT, device=device, checkpoint_every=steps, graph=False)
    rule = engine.self_intersection
    corrections = engine.self_intersection = _Corrections(rule, steps)
    g = engine(losses)
    moved = corrections.moved()
    contact = moved.any(axis=0)  # the vertices put back in some step
    assert moved.any(axis=1).sum() >= 10 and contact.sum() >= 10  # the rule at work in the loss's window
    assert not moved[:40].any()
    # The recomputation in the backward pass puts back the same vertices by the same amounts.
    assert corrections.calls == 2 * steps
    for (dx, dv), (dx2, dv2) in zip(corrections.recorded[:steps], corrections.recorded[steps:]):
        np.testing.assert_array_equal(dx2, dx)
        np.testing.assert_array_equal(dv2, dv)
    # The forward is the production run, put-backs and all.
    sim = cw.Simulation(scene, device=device)
    sim.step(steps)
    if device == "cpu":
        np.testing.assert_array_equal(g.positions[steps * DT], sim.positions())
    else:
        np.testing.assert_allclose(g.positions[steps * DT], sim.positions(), rtol=0, atol=1e-4 * np.abs(x).max())

    h = 1e-2
    on_patch = contact[faces].any(axis=1)  # the triangles of the put-back vertices

    def errors(triangles, vertices):
        """{name: relative error} of the adjoint's derivative along its own gradient restricted to
        ``triangles`` (m, k) or ``vertices`` (x0), against central differences."""
        out = {}
        for name, where in (("growth_rate", triangles), ("carrying_capacity", triangles), ("initial_positions", vertices)):
            gradient = g[name]
            d = gradient * (where if gradient.ndim == 1 else where[:, None])
            d = d / np.abs(d).max()
            if name == "initial_positions":
                plus, minus, scale = {name: x + h * d}, {name: x - h * d}, h
            else:
                plus, minus, scale = {name: GROWTH[name] * (1 + h * d)}, {name: GROWTH[name] * (1 - h * d)}, h * GROWTH[name]
            fd = (engine.value(losses, **plus) - engine.value(losses, **minus)) / (2 * scale)
            adjoint = float(np.sum(gradient * d))
            out[name] = abs(adjoint - fd) / abs(adjoint)
        return out

    # With the corrections held fixed the adjoint is exact (to float32 differences, as out of contact).
    corrections.frozen = True
    assert engine.value(losses) == pytest.approx(g.loss, rel=1e-6)
    assert max(errors(on_patch, contact).values()) < 1e-2
    # Against the run itself: the adjoint lets a put-back vertex follow its prediction, which the rule
    # holds at its start; the error is largest on the contact patch (docs/inverse.md has the measures).
    engine.self_intersection = rule
    patch = errors(on_patch, contact)
    assert patch["growth_rate"] < 0.12 and patch["carrying_capacity"] < 0.12 and patch["initial_positions"] < 0.06
    whole = errors(np.ones(len(faces), bool), np.ones(len(x), bool))
    assert whole["growth_rate"] < 0.05 and whole["carrying_capacity"] < 0.05 and whole["initial_positions"] < 0.01
