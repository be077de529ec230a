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
(initial positions) with every vertex on the wall, and we allow 2 % and 5 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import cortexwarp as cw
import reference as ref
from cortexwarp.errors import CortexwarpError
from cortexwarp.gradient import RunGradient, SurfaceDistance, VertexDistance, gradient_memory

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
