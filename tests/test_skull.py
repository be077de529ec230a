"""The skull and tissue constraint ([skull]): after every step no vertex is in the forbidden region,
checked on every frame by the independent float64 checkers of tests/constraint_checks.py."""

from pathlib import Path

import numpy as np
import pytest
import trimesh

import cortexwarp as cw
from constraint_checks import ellipsoid_inside, ellipsoid_outside, mask_violations, outside_closed_surface

FRAMES, STEPS = 6, 100


def phantom(subdivisions: int = 2) -> cw.TriangleMesh:
    return cw.make_phantom(subdivisions=subdivisions, shape="ellipsoid")


def fast_growth(mesh: cw.TriangleMesh) -> dict:
    """Growth 100 times the paper's toward 10 times the mean triangle area: the surface expands fast."""
    p = mesh.vertices[mesh.faces]
    mean_area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).mean()
    return {"growth_rate": 0.2, "carrying_capacity": 10.0 * mean_area}


def extent(mesh: cw.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and the largest |offset| from it along each axis [mm]."""
    c = mesh.vertices.mean(axis=0)
    return c, np.abs(mesh.vertices - c).max(axis=0)


def run_frames(scene, device, check):
    """Step FRAMES frames; call ``check(positions, measures)`` on the initial state and after every frame."""
    sim = cw.Simulation(scene, device=device)
    check(sim.positions(), sim.measures())
    for _ in range(FRAMES):
        sim.step(STEPS, check=True)
        check(sim.positions(), sim.measures())
    return sim


def rotation(ax: float, az: float) -> np.ndarray:
    cx, sx, cz, sz = np.cos(ax), np.sin(ax), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ rx


def voxel_mask(center, half_widths, spacing, rotation_matrix, forbidden_at) -> tuple[np.ndarray, np.ndarray]:
    """(forbidden (I, J, K) bool, affine (4, 4)): a rotated grid of anisotropic voxels covering the box
    center +- half_widths (in the grid's own axes); ``forbidden_at(world points (N, 3)) -> (N,) bool``."""
    spacing = np.asarray(spacing, dtype=np.float64)
    shape = np.ceil(2.0 * np.asarray(half_widths) / spacing).astype(int) + 1
    linear = rotation_matrix @ np.diag(spacing)
    translation = np.asarray(center) - linear @ ((shape - 1) / 2.0)
    affine = np.eye(4)
    affine[:3, :3], affine[:3, 3] = linear, translation
    index = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    world = index @ linear.T + translation
    return forbidden_at(world).reshape(shape), affine


# --------------------------------------------------------------------------- analytic ellipsoids


def test_phantom_growing_fast_in_a_tight_ellipsoid_skull(device):
    mesh = phantom()
    c, r = extent(mesh)
    outer, inner = 1.04 * r, 0.3 * r
    skull = {"ellipsoid": {"center": list(c), "radii": list(outer)}, "inner_ellipsoid": {"center": list(c), "radii": list(inner)}}
    model = fast_growth(mesh)
    # Unconstrained, the same growth leaves the skull: the scene tests the rule.
    free = cw.Simulation(cw.Scene(mesh=mesh, model=model), device=device)
    free.step(FRAMES * STEPS)
    assert ellipsoid_outside(free.positions(), c, outer).sum() > 0.2 * mesh.num_vertices

    constrained = []

    def check(x, m):
        assert not ellipsoid_outside(x, c, outer).any()
        assert not ellipsoid_inside(x, c, inner).any()
        assert m["skull_violations"] == 0
        constrained.append(m["constrained_vertices"])

    sim = run_frames(cw.Scene(mesh=mesh, model=model, skull=skull), device, check)
    assert max(constrained) > 0.2 * mesh.num_vertices
    assert "skull" in sim.terms and "self_intersections" not in sim.measures()


def test_margin_keeps_vertices_off_the_wall(device):
    mesh = phantom()
    c, r = extent(mesh)
    margin = 1.0
    skull = {"ellipsoid": {"center": list(c), "radii": list(1.08 * r)}, "margin": margin}

    def check(x, m):
        # Inside the ellipsoid shrunk by the margin (radially, as the projection works), up to rounding.
        assert not ellipsoid_outside(x, c, 1.08 * r - margin + 1e-4).any()

    run_frames(cw.Scene(mesh=mesh, model=fast_growth(mesh), skull=skull), device, check)


def test_initial_mesh_outside_the_skull_is_an_input_error_or_is_shrunk(device):
    mesh = phantom()
    c, r = extent(mesh)
    skull = {"ellipsoid": {"center": list(c), "radii": list(0.9 * r)}}
    with pytest.raises(cw.CortexwarpError) as caught:
        cw.Simulation(cw.Scene(mesh=mesh, skull=skull), device=device)
    text = str(caught.value)
    count = int(ellipsoid_outside(mesh.vertices, c, 0.9 * r).sum())
    assert f"{count} of {mesh.num_vertices} vertices" in text and 'skull.fit = "shrink"' in text and "\n" not in text

    sim = cw.Simulation(cw.Scene(mesh=mesh, skull={**skull, "fit": "shrink"}), device=device)
    x = sim.positions()
    assert not ellipsoid_outside(x, c, 0.9 * r).any()
    factor = np.linalg.norm(x - c) / np.linalg.norm(mesh.vertices - c)
    assert 0.8 < factor < 0.9
    assert sim.fit_factor == pytest.approx(factor, rel=1e-6)
    assert any(f"scaled by {factor:.4g}" in note for note in sim.mesh.notes)


# --------------------------------------------------------------------------- voxel masks


def test_anisotropic_rotated_mask(device, tmp_path):
    mesh = phantom()
    c, r = extent(mesh)
    outer = 1.05 * r

    def forbidden_at(w):
        return ellipsoid_outside(w, c, outer) | ellipsoid_inside(w, c, 0.3 * r)

    forbidden, affine = voxel_mask(c, 1.25 * r.max() * np.ones(3), (0.7, 1.0, 1.3), rotation(0.35, 0.5), forbidden_at)
    path = tmp_path / "mask.npz"
    np.savez(path, mask=forbidden.astype(np.uint8), affine=affine)
    constrained = []

    def check(x, m):
        assert not mask_violations(x, forbidden, affine).any()
        assert m["skull_violations"] == 0
        constrained.append(m["constrained_vertices"])

    run_frames(cw.Scene(mesh=mesh, model=fast_growth(mesh), skull={"mask": str(path)}), device, check)
    assert max(constrained) > 0.1 * mesh.num_vertices


@pytest.mark.parametrize("voxels_per_step", [0.2, 1.6], ids=["slow", "faster-than-a-voxel"])
def test_a_slab_one_voxel_thick_is_never_crossed(device, tmp_path, voxels_per_step):
    # A sphere driven along +x into a forbidden slab one voxel thick; at 1.6 voxels per step its
    # vertices would land beyond the slab, in free voxels, without the path march.
    voxel = 0.5
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    mesh = cw.TriangleMesh(sphere.vertices, sphere.faces, name="sphere")
    slab_x = 4.0

    def forbidden_at(w):
        return np.abs(w[:, 0] - slab_x) < 0.5 * voxel

    forbidden, affine = voxel_mask((2.0, 0.0, 0.0), (8.0, 5.0, 5.0), (voxel,) * 3, np.eye(3), forbidden_at)
    assert forbidden.sum(axis=0).max() == 1  # exactly one voxel thick
    path = tmp_path / "slab.npz"
    np.savez(path, mask=forbidden, affine=affine)
    dt = 0.05
    speed = voxels_per_step * voxel / dt

    def start(sim):
        sim.device_state.v.assign(np.tile([speed, 0.0, 0.0], (mesh.num_vertices, 1)).astype(np.float32))

    for skull in (None, {"mask": str(path)}):
        scene = cw.Scene(mesh=mesh, model={"growth_rate": 0.0}, solver={"dt": dt, "steps_per_frame": 10}, skull=skull)
        sim = cw.Simulation(scene, device=device)
        start(sim)
        beyond = []
        for _ in range(8):
            sim.step(10)
            x = sim.positions()
            beyond.append(int((x[:, 0] > slab_x).sum()))
            if skull is not None:
                assert not mask_violations(x, forbidden, affine).any()
                assert beyond[-1] == 0
        if skull is None:
            assert max(beyond) > 0  # unconstrained, the sphere goes through


# --------------------------------------------------------------------------- closed surfaces


def test_closed_surface_skull(device, tmp_path):
    mesh = phantom()
    c, r = extent(mesh)
    skull = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    skull.vertices = skull.vertices * (1.04 * r) + c
    path = tmp_path / "skull.ply"
    skull.export(path)
    constrained = []

    def check(x, m):
        assert not outside_closed_surface(x, skull.vertices, skull.faces).any()
        assert m["skull_violations"] == 0
        constrained.append(m["constrained_vertices"])

    run_frames(cw.Scene(mesh=mesh, model=fast_growth(mesh), skull={"surface": str(path)}), device, check)
    assert max(constrained) > 0.1 * mesh.num_vertices


# --------------------------------------------------------------------------- only what the scene needs


@pytest.mark.parametrize("self_intersection", [None, {}], ids=["skull", "skull+self"])
@pytest.mark.parametrize("source", ["ellipsoid", "mask"])
def test_the_fused_step_relaxes_the_rest_state_to_the_constrained_lengths(device, tmp_path, source, self_intersection):
    # The explicit step applies the skull's rule in both of its kernels; the rest state it writes
    # must be the one the separate rest-state update computes at the final (constrained) positions.
    # With self-intersection the rule's refresh redoes the lengths around the vertices the skull
    # moved, instead of the vertex kernel.
    mesh = phantom(2)
    c, r = extent(mesh)
    if source == "ellipsoid":
        skull = {"ellipsoid": {"center": list(c), "radii": list(1.05 * r)}}
    else:
        shape = np.ceil(2.4 * r).astype(int) + 4
        affine = np.eye(4)
        affine[:3, 3] = c - (shape - 1) / 2.0
        index = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
        q = index + affine[:3, 3] - c
        np.savez(tmp_path / "mask.npz", mask=np.sum((q / (1.05 * r)) ** 2, axis=-1) > 1.0, affine=affine)
        skull = {"mask": str(tmp_path / "mask.npz")}
    scene = cw.Scene(mesh=mesh, model=fast_growth(mesh), skull=skull, self_intersection=self_intersection)
    sim = cw.Simulation(scene, device=device, graph=False)
    free = cw.Simulation(cw.Scene(mesh=mesh, model=fast_growth(mesh)), device=device, graph=False)
    assert sim.solver.terms.elastic_plasticity and sim.solver.terms.bending_plasticity
    assert sim.solver.fused == (("skull",) if self_intersection is None else ("skull", "self_intersection"))
    assert sim.solver.refreshes_rest_state == (self_intersection is not None)
    sim.step(800)
    # The checked step relaxes in a few steps' time, so the rest lengths show which lengths they relaxed to
    # (set behind the model's read-only guard: plain launches read the relaxation times at every step).
    for m in (sim.model, free.model):
        for name in ("elastic_relaxation_time", "bending_relaxation_time"):
            object.__setattr__(m, name, 0.2)
    state_in = sim.device_state
    state_out = state_in.clone()
    sim.constraints.reset()
    sim.solver.step(state_in, state_out, sim.dt)
    assert sim.constraints.constrained.numpy().sum() > 0  # the rule moved vertices in this step
    expected = state_out.clone()
    sim.solver._update_rest_state(state_in, expected, sim.dt)
    for field in ("rest_length", "bending_rest_length", "rest_area"):
        np.testing.assert_allclose(getattr(state_out, field).numpy(), getattr(expected, field).numpy(), rtol=1e-6, err_msg=field)
    # ... and it differs from relaxing to the unconstrained lengths, so the check has teeth.
    free_out = state_in.clone()
    free.solver.step(state_in, free_out, sim.dt)
    assert not np.allclose(free_out.rest_length.numpy(), state_out.rest_length.numpy(), rtol=1e-6)


def compiled_functions(kernels) -> set[str]:
    """Names of the Warp functions in the generated code of ``kernels`` (compile-time branches resolved)."""
    from warp._src.context import ModuleBuilder  # the builder Warp compiles a module with (warp-lang 1.19)

    names = set()
    for kernel in kernels:
        names |= {f.key for f in ModuleBuilder(kernel.module, kernel.module.options).functions}
    return names


def test_a_scene_runs_only_the_constraint_code_it_needs(device):
    mesh = phantom(1)
    c, r = extent(mesh)
    plain = cw.Simulation(cw.Scene(mesh=mesh), device=device)
    assert plain.constraints is None
    assert not any("skull" in k.key or "intersect" in k.key for k in plain.solver.kernels)
    assert not any("constrain" in f or "forbidden" in f for f in compiled_functions(plain.solver.kernels))
    skull = {"ellipsoid": {"center": list(c), "radii": list(1.2 * r)}}
    sim = cw.Simulation(cw.Scene(mesh=mesh, skull=skull), device=device)
    step = sim.solver._edge_kernel, sim.solver._vertex_kernel
    assert sim.solver.fused == ("skull",) and sim.solver.kernels[:2] == step
    functions = compiled_functions(step)
    assert "ellipsoids_constrain" in functions
    assert not functions & {"mask_constrain", "surface_constrain", "triangles_intersect"}
    assert "find_intersections" not in {k.key for k in sim.solver.kernels}
    assert sim.constraints.self_intersection is None


def test_a_run_records_the_constraint_measures_per_frame(device, tmp_path):
    import csv

    import h5py

    scene = cw.load_scene(
        Path(__file__).parent.parent / "scenes" / "phantom-skull.toml",
        overrides={"mesh.phantom.subdivisions": 2, "solver.frames": 2, "solver.steps_per_frame": 10},
    )
    result = cw.run(scene, out=tmp_path / "run", device=device)
    with h5py.File(result.out / "frames.h5", "r") as f:
        for name in ("skull_violations", "self_intersections", "constrained_vertices"):
            values = f[f"measures/{name}"][()]
            assert values.shape == (3,)
            if name != "constrained_vertices":
                assert not values.any()
    with open(result.out / "measures.csv", newline="") as f:
        header = next(csv.reader(f))
    assert {"skull_violations", "self_intersections", "constrained_vertices"} <= set(header)
    assert not (result.out / "measures.png").exists()  # a run writes data; the command draws the figure
