"""Measures against analytic surfaces (sphere, torus), Gauss-Bonnet, convergence, covariance and the float64 reference."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import cortexwarp as cw
import reference as ref

R_TORUS, r_TORUS = 3.0, 1.0


def _vertex_areas(x, faces):
    return ref.vertex_areas(ref.triangle_areas(x, faces), faces, len(x))


def _jittered_torus(seed=0, jitter=0.05):
    """The (u, v) torus with each vertex moved along the tube's normal by up to ``jitter`` r."""
    x, faces, u, v = ref.torus(R_TORUS, r_TORUS, 48, 16)
    normal = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
    rng = np.random.default_rng(seed)
    return x + jitter * r_TORUS * rng.uniform(-1.0, 1.0, size=(len(x), 1)) * normal, faces


def _torus_errors(n, device):
    x, faces, _, v = ref.torus(R_TORUS, r_TORUS, 3 * n, n)
    got = cw.measures(x, faces, device=device, per_vertex=True)
    K, H = ref.torus_curvatures(R_TORUS, r_TORUS, v)
    return np.max(np.abs(got["gaussian_curvature"] - K)), np.max(np.abs(got["mean_curvature"] - H))


def test_measure_names_and_types(device):
    assert tuple(cw.MEASURE_NAMES) == ref.MEASURE_NAMES
    x, faces = ref.icosphere(2, 10.0)
    summary = cw.measures(x, faces, device=device)
    assert set(summary) == set(ref.MEASURE_NAMES)
    assert all(isinstance(summary[name], float) for name in ref.MEASURE_NAMES)
    full = cw.measures(x, faces, device=device, per_vertex=True)
    for name in ("gaussian_curvature", "mean_curvature"):
        assert full[name].shape == (len(x),) and full[name].dtype == np.float32


def test_sphere(device):
    R = 10.0
    x, faces = ref.icosphere(3, R)
    got = cw.measures(x, faces, device=device, per_vertex=True)
    assert got["area"] == pytest.approx(4.0 * np.pi * R**2, rel=1e-2)
    assert got["mean_abs_gaussian_curvature"] == pytest.approx(1.0 / R**2, rel=1e-2)
    assert got["mean_abs_mean_curvature"] == pytest.approx(1.0 / R, rel=1e-3)
    assert got["gyrification_index"] == pytest.approx(1.0, abs=1e-5)
    K, H = got["gaussian_curvature"], got["mean_curvature"]
    # Pointwise the angle deficit is only consistent on regular patches: most vertices
    # are within 1 %, the twelve valence-5 vertices and their neighbours within 20 %.
    assert np.all(np.isfinite(K)) and np.all(np.isfinite(H))
    assert np.quantile(np.abs(K * R**2 - 1.0), 0.9) < 1e-2
    assert np.quantile(np.abs(H * R - 1.0), 0.9) < 1e-2
    assert np.max(np.abs(K * R**2 - 1.0)) < 0.2
    assert np.max(np.abs(H * R - 1.0)) < 0.2


@pytest.mark.parametrize("surface, chi", [("sphere", 2), ("torus", 0)])
def test_gauss_bonnet(device, surface, chi):
    if surface == "sphere":
        x, faces = ref.jittered_sphere(2, 10.0, 0.08, seed=4)
    else:
        x, faces = _jittered_torus(seed=4)
    got = cw.measures(x, faces, device=device, per_vertex=True)
    total = float(np.sum(got["gaussian_curvature"].astype(np.float64) * _vertex_areas(x, faces)))
    # Exact on any closed mesh: sum of deficits = 2 pi V - pi T = 2 pi chi; float32 rounding
    # only, allowed two units in the last place of 2 pi per vertex.
    ulp = float(np.spacing(np.float32(2.0 * np.pi)))
    assert abs(total - 2.0 * np.pi * chi) <= 2.0 * ulp * len(x)
    # Not trivially: the curvature varies over the mesh.
    assert np.ptp(got["gaussian_curvature"]) > 0.5 * got["mean_abs_gaussian_curvature"]


def test_torus_per_vertex_curvatures(device):
    x, faces, _, v = ref.torus(R_TORUS, r_TORUS, 96, 32)
    got = cw.measures(x, faces, device=device, per_vertex=True)
    K, H = ref.torus_curvatures(R_TORUS, r_TORUS, v)
    assert np.max(np.abs(got["gaussian_curvature"] - K)) < 2.5e-3
    assert np.max(np.abs(got["mean_curvature"] - H)) < 2.5e-3
    # Negative Gaussian curvature on the inner half, positive on the outer half.
    assert np.all(np.sign(got["gaussian_curvature"][np.cos(v) < -0.1]) < 0)
    assert np.all(np.sign(got["gaussian_curvature"][np.cos(v) > 0.1]) > 0)
    # Gauss-Bonnet for chi = 0 and the area 4 pi^2 R r.
    assert got["area"] == pytest.approx(4.0 * np.pi**2 * R_TORUS * r_TORUS, rel=5e-3)


def test_torus_second_order_convergence(device):
    errors = [_torus_errors(n, device) for n in (8, 16, 32)]
    for coarse, fine in zip(errors, errors[1:]):
        for name, e_coarse, e_fine in zip(("K", "H"), coarse, fine):
            order = np.log2(e_coarse / e_fine)
            assert 1.7 <= order <= 2.3, f"{name}: observed order {order:.2f} (errors {e_coarse:.3e} -> {e_fine:.3e})"


def test_reference_torus_second_order_convergence():
    previous = None
    for n in (8, 16, 32):
        x, faces, _, v = ref.torus(R_TORUS, r_TORUS, 3 * n, n)
        got = ref.measures(x, faces, per_vertex=True)
        K, H = ref.torus_curvatures(R_TORUS, r_TORUS, v)
        errors = np.array([np.max(np.abs(got["gaussian_curvature"] - K)), np.max(np.abs(got["mean_curvature"] - H))])
        if previous is not None:
            assert np.all((np.log2(previous / errors) >= 1.7) & (np.log2(previous / errors) <= 2.3))
        previous = errors


@pytest.mark.parametrize("s", [0.25, 3.7])
def test_scale_covariance(device, s):
    x, faces = ref.jittered_sphere(2, 10.0, 0.08, seed=9)
    base = cw.measures(x, faces, device=device, per_vertex=True)
    scaled = cw.measures(s * x, faces, device=device, per_vertex=True)
    assert scaled["area"] == pytest.approx(s**2 * base["area"], rel=1e-5)
    assert scaled["mean_abs_gaussian_curvature"] == pytest.approx(base["mean_abs_gaussian_curvature"] / s**2, rel=1e-4)
    assert scaled["mean_abs_mean_curvature"] == pytest.approx(base["mean_abs_mean_curvature"] / s, rel=1e-5)
    assert scaled["gyrification_index"] == pytest.approx(base["gyrification_index"], rel=1e-5)
    K, H = base["gaussian_curvature"], base["mean_curvature"]
    assert np.max(np.abs(scaled["gaussian_curvature"] * s**2 - K)) <= 1e-4 * np.max(np.abs(K))
    assert np.max(np.abs(scaled["mean_curvature"] * s - H)) <= 1e-4 * np.max(np.abs(H))


def _pumpkin(R=10.0, lobes=10, depth=0.2):
    """A sphere with ``lobes`` deep meridional grooves: r = R (1 + depth cos(lobes phi) sin^2 theta)."""
    x, faces = ref.icosphere(3, R)
    phi = np.arctan2(x[:, 1], x[:, 0])
    sin2 = 1.0 - (x[:, 2] / R) ** 2
    return x * (1.0 + depth * np.cos(lobes * phi) * sin2)[:, None], faces, phi


def test_gyrification_index(device):
    x, faces = ref.icosphere(2, 10.0)
    assert cw.measures(x, faces, device=device)["gyrification_index"] == pytest.approx(1.0, abs=1e-5)
    x, faces, _ = _pumpkin()
    gi = cw.measures(x, faces, device=device)["gyrification_index"]
    expected = ref.triangle_areas(x, faces).sum() / ref.convex_hull_area(x)
    assert gi > 1.1
    assert gi == pytest.approx(expected, rel=1e-5)
    x, faces, _, _ = ref.torus(R_TORUS, r_TORUS, 48, 16)
    expected = ref.triangle_areas(x, faces).sum() / ref.convex_hull_area(x)
    assert cw.measures(x, faces, device=device)["gyrification_index"] == pytest.approx(expected, rel=1e-5)


def test_mean_curvature_sign_gyri_positive_sulci_negative(device):
    x, faces, phi = _pumpkin()
    H = cw.measures(x, faces, device=device, per_vertex=True)["mean_curvature"]
    equator = np.abs(x[:, 2]) < 2.0
    crest = equator & (np.cos(10 * phi) > 0.9)
    fundus = equator & (np.cos(10 * phi) < -0.9)
    assert crest.sum() >= 10 and fundus.sum() >= 10
    assert np.all(H[crest] > 0.0)
    assert np.all(H[fundus] < 0.0)


def test_mean_curvature_positive_on_sphere_given_inward(device):
    R = 10.0
    x, faces = ref.icosphere(2, R)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mesh = cw.TriangleMesh(x, faces[:, ::-1].copy())
    v = mesh.vertices
    f = mesh.faces
    volume = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0
    assert volume > 0.0, "a closed surface given with inward normals is not turned outward"
    got = cw.measures(v, f, device=device, per_vertex=True)
    assert np.all(got["mean_curvature"] > 0.0)
    assert got["mean_abs_mean_curvature"] == pytest.approx(1.0 / R, rel=1e-2)
    sim = cw.Simulation(cw.Scene(mesh=mesh, model={}, solver={}), device=device)
    assert np.all(sim.measures(per_vertex=True)["mean_curvature"] > 0.0)


def test_matches_reference_on_jittered_mesh(device):
    x, faces = ref.jittered_sphere(2, 10.0, 0.1, seed=13)
    got = cw.measures(x, faces, device=device, per_vertex=True)
    expected = ref.measures(x, faces, per_vertex=True)
    for name in ref.MEASURE_NAMES:
        assert got[name] == pytest.approx(expected[name], rel=2e-5), name
    for name in ("gaussian_curvature", "mean_curvature"):
        scale = np.max(np.abs(expected[name]))
        err = np.max(np.abs(got[name] - expected[name]))
        assert err <= 1e-4 * scale, f"{name}: {err:.3e} = {err / scale:.3e} of the largest"
    # The jitter makes the curvature vary widely (both signs for H), so the comparison has teeth.
    assert np.min(expected["mean_curvature"]) < 0.0 < np.max(expected["mean_curvature"])


def test_open_surface_boundary_vertices_excluded(device):
    R = 10.0
    x, faces = ref.icosphere(3, R)
    centroid_z = x[faces].mean(axis=1)[:, 2]
    x, faces = ref.compact(x, faces[centroid_z > 0.0])
    boundary = ref.reference_topology(faces, len(x)).boundary_vertex
    assert 0 < boundary.sum() < len(x) // 2
    got = cw.measures(x, faces, device=device, per_vertex=True)
    expected = ref.measures(x, faces, per_vertex=True)
    for name in ("gaussian_curvature", "mean_curvature"):
        assert np.all(np.isnan(got[name][boundary])), f"{name} not NaN on the boundary"
        assert np.all(np.isfinite(got[name][~boundary])), f"{name} not finite inside"
    for name in ref.MEASURE_NAMES:
        assert np.isfinite(got[name])
        assert got[name] == pytest.approx(expected[name], rel=2e-5), name
    # Inside, the open hemisphere still has the sphere's curvature.
    assert got["mean_abs_mean_curvature"] == pytest.approx(1.0 / R, rel=1e-2)
    assert got["mean_abs_gaussian_curvature"] == pytest.approx(1.0 / R**2, rel=2e-2)


def test_simulation_measures_match_function(device):
    x, faces = ref.jittered_sphere(2, 10.0, 0.05, seed=17)
    sim = cw.Simulation(
        cw.Scene(mesh=cw.TriangleMesh(x, faces), model={"growth_rate": 0.2, "carrying_capacity": 30.0}, solver={}),
        device=device,
    )
    sim.step(40)
    x_now = sim.positions()
    got = sim.measures(per_vertex=True)
    expected = ref.measures(x_now, sim.faces, per_vertex=True)
    for name in ref.MEASURE_NAMES:
        assert got[name] == pytest.approx(expected[name], rel=2e-5), name
    for name in ("gaussian_curvature", "mean_curvature"):
        scale = np.max(np.abs(expected[name]))
        assert np.max(np.abs(got[name] - expected[name])) <= 1e-4 * scale, name
    # The surface changed, so the simulation measured its current state.
    assert not np.allclose(x_now, x, rtol=0.0, atol=1e-3)
