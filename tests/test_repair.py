"""Untangling initial self-intersections (checked by the float64 test), ``[self_intersection] initial``,
``cortexwarp check`` and meshes of several components."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

import cortexwarp as cw
import reference as ref
from constraint_checks import intersecting_pairs as exact_pairs
from cortexwarp.check import inspect_mesh
from cortexwarp.check import main as check
from cortexwarp.repair import RepairError, intersecting_pairs, repair_self_intersections
from cortexwarp.surfaces import write_surface


def _sphere(subdivisions=3):
    return ref.icosphere(subdivisions, 10.0)


def crossing():
    """A vertex pushed through the far side of the sphere: its fan crosses the triangles there."""
    x, f = _sphere()
    x = x.copy()
    x[0] = -1.3 * x[0]
    return x, f


def pinched():
    """A waist pinched through the axis: the ring of vertices at the equator moved past each other."""
    x, f = _sphere(4)
    x = x.copy()
    band = np.abs(x[:, 2]) < 0.5
    x[band, :2] *= -0.2
    return x, f


def fold_over():
    """A flap folded over: one vertex moved across its neighbours onto the surface 3.5 edges away."""
    x, f = _sphere()
    x = x.copy()
    edge = np.linalg.norm(x[f[0, 0]] - x[f[0, 1]])
    centroids = x[f].mean(axis=1)
    t = np.argmin(np.abs(np.linalg.norm(centroids - x[5], axis=1) - 3.5 * edge))
    x[5] = centroids[t] / np.linalg.norm(centroids[t]) * 10.05
    return x, f


@pytest.mark.parametrize("make", [crossing, pinched, fold_over])
def test_repair_untangles_within_the_reported_displacement(make, device):
    x, f = make()
    before = exact_pairs(x, f)
    assert len(before) > 0
    mesh = cw.TriangleMesh(x, f)
    # The device test finds what the float64 test finds (up to float32 rounding at touching pairs).
    assert abs(len(intersecting_pairs(x, f, device=device)) - len(before)) <= 1e-3 * len(before) + 1
    result = repair_self_intersections(mesh, device=device)
    y = result.mesh.vertices
    assert len(exact_pairs(y, f)) == 0
    shift = np.linalg.norm(y - x, axis=1)
    assert shift.max() <= result.max_displacement * (1 + 1e-12)
    assert result.max_displacement == pytest.approx(shift.max(), rel=1e-12)
    assert result.vertices_moved == np.count_nonzero(shift > 0)
    assert result.pairs_before > 0 and result.rounds >= 1
    # Local: most of the surface stays exactly where it was.
    assert result.vertices_moved < 0.3 * len(x)
    assert np.array_equal(result.mesh.faces, mesh.faces)


def test_repair_of_a_clean_mesh_moves_nothing():
    x, f = _sphere(2)
    mesh = cw.TriangleMesh(x, f)
    result = repair_self_intersections(mesh)
    assert result.mesh is mesh and result.vertices_moved == 0 and result.max_displacement == 0.0


def test_a_large_crossing_is_refused_clearly():
    x, f = _sphere(3)
    x = x.copy()
    band = np.abs(x[:, 2]) < 1.2  # a wide waist pinched through the axis: a third of the surface involved
    x[band, :2] *= -0.3
    with pytest.raises(RepairError, match="local smoothing could not untangle it.*mris_remove_intersection.*cortexwarp check"):
        repair_self_intersections(cw.TriangleMesh(x, f))


def _scene(tmp_path, mesh_path, initial=None):
    line = f'initial = "{initial}"\n' if initial else ""
    path = tmp_path / "s.toml"
    path.write_text(
        f'[mesh]\nsource = "{mesh_path}"\n\n[self_intersection]\n{line}\n[solver]\nframes = 1\nsteps_per_frame = 2\n\n[output]\nformats = []\n'
    )
    return path


def test_initial_error_names_the_option_and_repair_reports_in_run_json(tmp_path, capsys):
    x, f = crossing()
    write_surface(tmp_path / "spike.ply", x, f)
    from cortexwarp.cli import main

    assert main([str(_scene(tmp_path, "spike.ply")), "--out", str(tmp_path / "a"), "-q"]) == 2
    err = [l for l in capsys.readouterr().err.splitlines() if not l.startswith("Warp CUDA")]
    assert len(err) == 1 and '[self_intersection] initial = "repair"' in err[0] and "10 pairs" in err[0]
    assert not (tmp_path / "a").exists()

    assert main([str(_scene(tmp_path, "spike.ply", "repair")), "--out", str(tmp_path / "b")]) == 0
    err = capsys.readouterr().err
    assert "repaired 10 self-intersecting pairs of triangles: moved" in err
    info = json.loads((tmp_path / "b" / "run.json").read_text())
    report = info["initial_repair"]
    assert report["pairs_before"] == 10 and report["vertices_moved"] > 0
    with h5py.File(tmp_path / "b" / "frames.h5", "r") as h5:
        first = h5["frames/positions"][0].astype(np.float64)
        last = h5["frames/positions"][-1].astype(np.float64)
    assert len(exact_pairs(first, f)) == 0 and len(exact_pairs(last, f)) == 0
    assert np.linalg.norm(first - x, axis=1).max() <= report["max_displacement"] + 1e-4


def test_check_reports_what_brute_force_finds(tmp_path, capsys):
    x, f = crossing()
    write_surface(tmp_path / "spike.ply", x, f)
    assert check([str(tmp_path / "spike.ply")]) == 1
    out = capsys.readouterr().out
    edges = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    lengths = np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1)
    for line in (
        f"vertices            {len(x)}",
        f"triangles           {len(f)}",
        "closed              yes",
        "components          1",
        "0: 1280 triangles, genus 0, closed",
        f"self-intersecting   {len(exact_pairs(x, f))} pairs",
        f"shortest edge       {lengths.min():.4g}",
        f"longest edge        {lengths.max():.4g}",
        f"area                {ref.triangle_areas(x, f).sum():.6g}",
        'set [self_intersection] initial = "repair"',
    ):
        assert line in out, line
    assert check([str(tmp_path / "spike.ply"), "--repair", str(tmp_path / "fixed.gii.gz")]) == 0
    assert "written to" in capsys.readouterr().out
    fixed = cw.TriangleMesh.from_file(tmp_path / "fixed.gii.gz")
    assert len(exact_pairs(fixed.vertices, fixed.faces)) == 0
    assert check([str(tmp_path / "fixed.gii.gz")]) == 0
    assert "no problems" in capsys.readouterr().out


def test_check_of_an_unreadable_mesh_is_one_line(tmp_path, capsys):
    (tmp_path / "bad.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n")
    assert check([str(tmp_path / "bad.off")]) == 2
    err = [l for l in capsys.readouterr().err.splitlines() if not l.startswith("Warp CUDA")]
    assert len(err) == 1 and "bad.off" in err[0]


def test_components_genus_and_their_own_orientation():
    xs, fs = _sphere(2)
    xt, ft, _, _ = ref.torus(20.0, 5.0, 24, 12)
    inside_out = fs[:, [0, 2, 1]]  # the sphere inward, the torus outward
    mesh = cw.TriangleMesh(np.vstack([xs, xt + [60.0, 0, 0]]), np.vstack([inside_out, ft + len(xs)]))
    # Each closed component is oriented outward on its own.
    assert np.array_equal(mesh.faces[: len(fs)], fs) and np.array_equal(mesh.faces[len(fs) :], ft + len(xs))
    assert "1 closed components had negative signed volume" in mesh.notes[0]
    report = inspect_mesh(mesh)
    assert sorted((c["triangles"], c["genus"]) for c in report.components) == [(len(fs), 0), (len(ft), 1)]
    assert any("2 components" in r for r in report.remarks())


def test_two_components_grow_apart_without_touching(device, tmp_path):
    """Two spheres in one mesh, side by side: each grows at its own rate (regions from labels) and the
    self-intersection rule holds between them."""
    xs, fs = _sphere(1)
    x = np.vstack([xs, xs + [20.5, 0, 0]])
    f = np.vstack([fs, fs + len(xs)])
    np.save(tmp_path / "which.npy", np.repeat([0, 1], len(xs)))
    area = ref.triangle_areas(xs, fs).mean()
    scene = cw.Scene(
        mesh=cw.TriangleMesh(x, f),
        model={"growth_rate": {"labels": tmp_path / "which.npy", "values": {"1": 0.2}, "default": 0.0}, "carrying_capacity": 4 * area},
        self_intersection={},
        solver={"dt": 0.05},
    )
    sim = cw.Simulation(scene, device=device)
    sim.step(200, check=True)
    rest = sim.rest_areas()
    assert np.allclose(rest[: len(fs)], ref.triangle_areas(sim.mesh.vertices, f)[: len(fs)], rtol=1e-5)
    assert rest[len(fs) :].sum() > 1.5 * rest[: len(fs)].sum()
    measures = sim.measures()
    assert measures["self_intersections"] == 0
    assert len(exact_pairs(sim.positions(), f)) == 0
    # Each component's measures are those of that component alone.
    x_now = sim.positions()
    for c, (vertices, faces) in enumerate(((x_now[: len(xs)], fs), (x_now[len(xs) :], fs))):
        alone = ref.measures(vertices, faces)
        for name in ("area", "mean_abs_mean_curvature", "mean_abs_gaussian_curvature", "gyrification_index"):
            assert measures[f"component{c}_{name}"] == pytest.approx(alone[name], rel=1e-4), (c, name)
    assert measures["area"] == pytest.approx(measures["component0_area"] + measures["component1_area"], rel=1e-9)
