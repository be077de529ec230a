"""`cortexwarp fit`: recovering a known two-region growth field from the run it produced, with the
same and with another connectivity; resume; bad fit files."""

from __future__ import annotations

import csv
import json

import meshio
import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp.cli import main

TRUTH = (0.3, 0.6)
STEPS = 100


def _write_mesh(path, vertices, faces):
    meshio.write(path, meshio.Mesh(np.asarray(vertices, dtype=np.float64), [("triangle", np.asarray(faces, dtype=np.int32))]), binary=True)


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    """A small surface, two regions (above and below z = 0), and the surfaces the true field makes."""
    root = tmp_path_factory.mktemp("fit")
    mesh = cw.make_phantom(subdivisions=1, shape="ellipsoid")
    mesh = cw.TriangleMesh(0.3 * mesh.vertices, mesh.faces)
    _write_mesh(root / "start.ply", mesh.vertices, mesh.faces)
    labels = (mesh.vertices[mesh.faces].mean(axis=1)[:, 2] > 0).astype(np.int32)
    np.save(root / "regions.npy", labels)
    (root / "scene.toml").write_text(
        '[mesh]\nsource = "start.ply"\n[model]\ngrowth_rate = 0.4\ncarrying_capacity = 1000.0\n'
        "[solver]\nframes = 2\nsteps_per_frame = 50\n"
    )
    truth = np.where(labels == 1, TRUTH[1], TRUTH[0])
    sim = cw.Simulation(cw.load_scene(root / "scene.toml").with_overrides({"model.growth_rate": truth}), device="cpu")
    sim.step(STEPS // 2)
    _write_mesh(root / "target_mid.ply", sim.positions(), sim.faces)
    sim.step(STEPS - STEPS // 2)
    x, faces = sim.positions(), sim.faces
    _write_mesh(root / "target.ply", x, faces)
    # The same surface with every triangle split in four: another connectivity.
    edges = {}
    vertices = list(x)

    def middle(i, j):
        key = (min(i, j), max(i, j))
        if key not in edges:
            edges[key] = len(vertices)
            vertices.append(0.5 * (x[i] + x[j]))
        return edges[key]

    fine = []
    for a, b, c in faces:
        ab, bc, ca = middle(a, b), middle(b, c), middle(c, a)
        fine += [(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)]
    _write_mesh(root / "target_fine.ply", np.array(vertices), np.array(fine))
    return root, labels


def _fit_file(root, name, **keys):
    values = dict(scene="scene.toml", target="target.ply", time=STEPS * 0.05, parameter="growth_rate", field="regions",
                  labels="regions.npy", bounds=[0.0, 1.0], optimizer="lbfgs", max_iterations=20)
    values.update(keys)
    lines = ["[fit]"] + [f"{k} = {json.dumps(v)}" for k, v in values.items() if v is not None]
    path = root / name
    path.write_text("\n".join(lines) + "\n")
    return path


def _regions(out, labels):
    fitted = np.load(out / "fitted_growth_rate.npy")
    assert fitted.shape == labels.shape
    return [float(np.mean(fitted[labels == r])) for r in (0, 1)]


def test_fit_recovers_a_two_region_growth_field_and_resumes(device, problem, tmp_path):
    root, labels = problem
    out = tmp_path / "out"
    fit_file = _fit_file(root, "two.toml", max_iterations=2)
    assert main(["fit", str(fit_file), "--out", str(out), "--device", device, "-q"]) == 0
    with (out / "fit.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2]
    assert set(rows[0]) >= {"iteration", "loss", "gradient_norm"}
    # Resume from the last iterate, up to 20 iterations in all.
    fit_file = _fit_file(root, "two.toml", max_iterations=20)
    assert main(["fit", str(fit_file), "--out", str(out), "--device", device, "-q", "--resume"]) == 0
    with (out / "fit.csv").open() as f:
        rows = list(csv.DictReader(f))
    iterations = [int(r["iteration"]) for r in rows]
    assert iterations[:3] == [0, 1, 2] and iterations == sorted(iterations) and len(iterations) > 3
    losses = [float(r["loss"]) for r in rows]
    assert losses[-1] < 1e-4 * losses[0]
    for value, truth in zip(_regions(out, labels), TRUTH):
        assert value == pytest.approx(truth, rel=0.05)
    # The forward run with the fitted field is a normal run folder and ends on the target.
    target = meshio.read(root / "target.ply").points
    with cw.open_run(out / "run") as run:
        assert np.abs(run.positions[-1] - target).max() < 1e-2 * np.ptp(target)
    assert (out / "loss.png").stat().st_size > 0 and (out / "comparison.png").stat().st_size > 0


def test_fit_to_a_target_of_another_connectivity_converges(device, problem, tmp_path):
    root, labels = problem
    out = tmp_path / "out"
    fit_file = _fit_file(root, "fine.toml", target="target_fine.ply")
    assert main(["fit", str(fit_file), "--out", str(out), "--device", device, "-q"]) == 0
    assert json.loads((out / "fit.json").read_text())["distance"] == "surface"
    with (out / "fit.csv").open() as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    assert losses[-1] < 1e-2 * losses[0]
    for value, truth in zip(_regions(out, labels), TRUTH):
        assert value == pytest.approx(truth, rel=0.05)


def test_fit_to_targets_at_two_times(device, problem, tmp_path):
    root, labels = problem
    out = tmp_path / "out"
    fit_file = _fit_file(root, "times.toml", target=["target_mid.ply", "target.ply"], time=[STEPS * 0.025, STEPS * 0.05])
    assert main(["fit", str(fit_file), "--out", str(out), "--device", device, "-q"]) == 0
    assert json.loads((out / "fit.json").read_text())["time"] == [STEPS * 0.025, STEPS * 0.05]
    for value, truth in zip(_regions(out, labels), TRUTH):
        assert value == pytest.approx(truth, rel=0.05)


def test_adam_lowers_the_loss(problem, tmp_path):
    root, _ = problem
    out = tmp_path / "out"
    fit_file = _fit_file(root, "adam.toml", optimizer="adam", learning_rate=0.03, max_iterations=4)
    assert main(["fit", str(fit_file), "--out", str(out), "--device", "cpu", "-q"]) == 0
    with (out / "fit.csv").open() as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    assert len(losses) == 5 and losses[-1] < 0.2 * losses[0]


BAD = {
    "unknown key": ({"colour": "red"}, "fit.colour: unknown key"),
    "missing scene": ({"scene": None}, "fit.scene: required"),
    "no such target": ({"target": "nothere.ply"}, "fit.target: 'nothere.ply': no such file"),
    "bad parameter": ({"parameter": "density"}, 'fit.parameter: got \'density\'; valid: one of "growth_rate"'),
    "bad bounds": ({"bounds": [1.0, 0.0]}, "fit.bounds: got [1.0, 0.0]; valid: [low, high]"),
    "bad optimizer": ({"optimizer": "sgd"}, "fit.optimizer: got 'sgd'"),
    "bad iterations": ({"max_iterations": 0}, "fit.max_iterations: got 0"),
    "labels without regions": ({"field": "triangles"}, 'fit.labels: only valid with field = "regions"'),
    "wrong label count": ({"labels": "short.npy"}, "fit.labels"),
    "time off the steps": ({"time": 0.123}, "fit.time"),
    "a time per target": ({"target": ["target.ply", "target_mid.ply"], "time": 5.0}, "fit.time: 1 times for 2 targets"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_fit_files_exit_2_with_one_line(problem, tmp_path, capsys, case):
    root, _ = problem
    np.save(root / "short.npy", np.zeros(3, dtype=np.int32))
    keys, message = BAD[case]
    fit_file = _fit_file(root, f"bad_{case.replace(' ', '_')}.toml", **keys)
    out = tmp_path / "out"
    assert main(["fit", str(fit_file), "--out", str(out), "--device", "cpu", "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("cortexwarp: error: ") and message in err[0] and "Traceback" not in err[0]
    assert str(fit_file) in err[0] or case == "time off the steps"
    assert not out.exists() or not any(out.iterdir())


def test_a_fit_never_writes_into_a_folder_it_did_not_make(problem, tmp_path, capsys):
    root, _ = problem
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    assert main(["fit", str(_fit_file(root, "ok.toml")), "--out", str(out), "--device", "cpu", "-q"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt"]


@pytest.mark.parametrize("kind", ["regions", "triangles", "basis"])
def test_parametrisations_map_gradients_back_exactly(problem, kind):
    """The chain rule of each field (values, their pullback and the smoothness penalty) against finite differences."""
    from cortexwarp.fit import _make_field, load_fit

    root, _ = problem
    keys = {"field": kind, "smoothness": 0.5}
    if kind != "regions":
        keys["labels"] = None
    spec = load_fit(_fit_file(root, f"field_{kind}.toml", **keys))
    mesh = cw.load_scene(root / "scene.toml").build_mesh()
    field, z = _make_field(spec, mesh, 0.1, 0.9, 0.4)
    np.testing.assert_allclose(field.values(z), 0.4)
    rng = np.random.default_rng(0)
    z = z + rng.uniform(-0.05, 0.05, z.shape)
    weights = rng.normal(size=len(mesh.faces))

    def objective(z):
        penalty, _ = field.penalty(z)
        return float(weights @ field.values(z)) + penalty

    gradient = field.pullback(z, weights) + field.penalty(z)[1]
    d = rng.normal(size=z.shape)
    h = 1e-6
    assert float(gradient @ d) == pytest.approx((objective(z + h * d) - objective(z - h * d)) / (2 * h), rel=1e-6)
    if kind == "triangles":
        assert field.penalty(z)[0] > 0.0 and field.penalty(np.full_like(z, 0.3))[0] == 0.0


def test_a_gifti_mesh_gets_a_gifti_overlay_of_the_fitted_field(device, problem, tmp_path):
    import nibabel as nib

    root, labels = problem
    mesh = cw.TriangleMesh.from_file(root / "start.ply")
    image = nib.gifti.GiftiImage(darrays=[
        nib.gifti.GiftiDataArray(mesh.vertices.astype(np.float32), intent="NIFTI_INTENT_POINTSET", datatype="NIFTI_TYPE_FLOAT32"),
        nib.gifti.GiftiDataArray(mesh.faces.astype(np.int32), intent="NIFTI_INTENT_TRIANGLE", datatype="NIFTI_TYPE_INT32"),
    ])
    nib.save(image, str(tmp_path / "start.surf.gii"))
    scene = (root / "scene.toml").read_text().replace('source = "start.ply"', f'source = "{tmp_path / "start.surf.gii"}"')
    (tmp_path / "scene.toml").write_text(scene)
    fit_file = _fit_file(root, "gifti.toml", scene=str(tmp_path / "scene.toml"), max_iterations=1)
    out = tmp_path / "out"
    assert main(["fit", str(fit_file), "--out", str(out), "--device", device, "-q"]) == 0
    overlay = nib.load(str(out / "fitted_growth_rate.func.gii")).darrays[0].data
    fitted = np.load(out / "fitted_growth_rate.npy")
    assert overlay.shape == (mesh.num_vertices,)
    # Per vertex: the area-weighted mean of its triangles, so within their range.
    for i in range(mesh.num_vertices):
        around = fitted[np.any(mesh.faces == i, axis=1)]
        assert around.min() - 1e-6 <= overlay[i] <= around.max() + 1e-6
