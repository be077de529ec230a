"""Parameter fields: every source read back on a mesh, their validation, and regional growth against the reference."""

from __future__ import annotations

import gzip
import math

import h5py
import nibabel as nib
import numpy as np
import pytest

import cortexwarp as cw
import reference as ref
from cortexwarp.cli import main
from cortexwarp.fields import triangle_labels, vertex_to_triangle

# The phantom at subdivision 1: 42 vertices, 80 triangles.
V, T = 42, 80
PHANTOM = {"phantom": {"subdivisions": 1}}


def _mesh():
    return cw.Scene(mesh=PHANTOM).build_mesh()


def _scene(path, model_lines: str, extra: str = "") -> None:
    path.write_text(f"[mesh.phantom]\nsubdivisions = 1\n\n[model]\n{model_lines}\n\n[solver]\nframes = 1\nsteps_per_frame = 2\n{extra}")


def _growth(tmp_path, model_lines: str) -> np.ndarray:
    path = tmp_path / "s.toml"
    _scene(path, model_lines)
    scene = cw.load_scene(path)
    return scene.model_fields(scene.build_mesh())["growth_rate"]


def _gifti_overlay(path, values, intent="NIFTI_INTENT_SHAPE"):
    image = nib.GiftiImage(darrays=[nib.gifti.GiftiDataArray(np.asarray(values, dtype=np.float32), intent=intent)])
    data = image.to_bytes()
    path.write_bytes(gzip.compress(data) if path.name.endswith(".gz") else data)


def test_overlays_per_vertex_and_per_triangle_from_every_format(tmp_path):
    mesh = _mesh()
    rng = np.random.default_rng(0)
    per_vertex = rng.uniform(0.001, 0.003, V)
    expected = per_vertex[mesh.faces].mean(axis=1)
    np.save(tmp_path / "v.npy", per_vertex)
    _gifti_overlay(tmp_path / "v.shape.gii", per_vertex)
    _gifti_overlay(tmp_path / "v.func.gii.gz", per_vertex)
    nib.freesurfer.write_morph_data(tmp_path / "lh.thickness", per_vertex.astype(np.float32))
    nib.save(nib.MGHImage(per_vertex.astype(np.float32).reshape(V, 1, 1), np.eye(4)), tmp_path / "v.mgz")
    for name in ("v.npy", "v.shape.gii", "v.func.gii.gz", "lh.thickness", "v.mgz"):
        got = _growth(tmp_path, f'growth_rate = {{ file = "{name}" }}')
        assert got.shape == (T,)
        assert np.allclose(got, expected, rtol=1e-6), name
    per_triangle = rng.uniform(0.001, 0.003, T)
    np.save(tmp_path / "t.npy", per_triangle)
    assert np.array_equal(_growth(tmp_path, 'growth_rate = { file = "t.npy" }'), per_triangle)
    # scale multiplies a file's values (thickness in mm to a rate, say)
    assert np.allclose(_growth(tmp_path, 'growth_rate = { file = "t.npy", scale = 2.0 }'), 2 * per_triangle)


def _two_regions(mesh):
    """(V,) label 1 above z = 0, 0 below."""
    return (mesh.vertices[:, 2] > 0).astype(np.int32)


def _majority(labels, faces):
    """Each triangle's region by brute force: the label two or three of its vertices share, else its first vertex's."""
    out = []
    for tri in faces:
        found = [int(labels[i]) for i in tri]
        shared = [v for v in found if found.count(v) >= 2]
        out.append(shared[0] if shared else found[0])
    return np.array(out)


def test_regions_from_every_label_format(tmp_path):
    mesh = _mesh()
    labels = _two_regions(mesh)
    expected = np.where(_majority(labels, mesh.faces) == 1, 0.004, 0.002)
    # FreeSurfer .annot: region 0 "ventral", 1 "dorsal"
    ctab = np.array([[25, 5, 25, 0, 0], [220, 20, 10, 0, 0]], dtype=np.int32)
    nib.freesurfer.write_annot(tmp_path / "lh.test.annot", labels, ctab, [b"ventral", b"dorsal"], fill_ctab=True)
    # GIfTI label file with its label table
    table = nib.gifti.GiftiLabelTable()
    for key, name in ((0, "ventral"), (1, "dorsal")):
        label = nib.gifti.GiftiLabel(key)
        label.label = name
        table.labels.append(label)
    image = nib.GiftiImage(labeltable=table, darrays=[nib.gifti.GiftiDataArray(labels, intent="NIFTI_INTENT_LABEL", datatype="NIFTI_TYPE_INT32")])
    nib.save(image, tmp_path / "lh.test.label.gii")
    # FreeSurfer .label: the one region "dorsal"
    dorsal = np.flatnonzero(labels == 1)
    rows = "".join(f"{i} {x:.3f} {y:.3f} {z:.3f} 0.0\n" for i, (x, y, z) in zip(dorsal, mesh.vertices[dorsal]))
    (tmp_path / "lh.dorsal.label").write_text(f"#!ascii label, from subject test\n{len(dorsal)}\n{rows}")
    np.save(tmp_path / "labels.npy", labels)
    cases = {
        "lh.test.annot": "dorsal = 0.004",
        "lh.test.label.gii": "dorsal = 0.004",
        "lh.dorsal.label": "dorsal = 0.004",
        "labels.npy": "1 = 0.004",
    }
    for name, values in cases.items():
        got = _growth(tmp_path, f'growth_rate = {{ labels = "{name}", values = {{ {values} }}, default = 0.002 }}')
        assert np.array_equal(got, expected), name
    # Per-triangle integer labels are used as they are.
    np.save(tmp_path / "tri.npy", np.arange(T) % 2)
    got = _growth(tmp_path, 'growth_rate = { labels = "tri.npy", values = { 1 = 0.004 }, default = 0.002 }')
    assert np.array_equal(got, np.where(np.arange(T) % 2 == 1, 0.004, 0.002))
    regions, names = triangle_labels(tmp_path / "lh.test.annot", mesh.vertices, mesh.faces)
    assert names == ("ventral", "dorsal") and np.array_equal(regions, _majority(labels, mesh.faces))


def test_bumps_add_the_perturb_window_at_triangle_centroids(tmp_path):
    mesh = _mesh()
    centroids = mesh.vertices[mesh.faces].mean(axis=1)
    center = mesh.vertices[0]
    radius = 25.0
    got = _growth(
        tmp_path,
        f"growth_rate = {{ value = 0.002, bumps = [{{ center = {center.tolist()}, radius = {radius}, amplitude = 0.003 }}] }}",
    )
    d = np.linalg.norm(centroids - center, axis=1)
    window = np.array([(1 + math.cos(math.pi * r / radius)) / 2 if r < radius else 0.0 for r in d])
    assert np.allclose(got, 0.002 + 0.003 * window, rtol=1e-12)
    assert (window > 0.3).any() and (window == 0).any()  # a real bump: peaked near the centre, zero far away


def _errors(tmp_path, capsys, model_lines, name="bad.toml"):
    path = tmp_path / name
    _scene(path, model_lines)
    code = main([str(path), "--out", str(tmp_path / "run"), "-q"])
    err = [line for line in capsys.readouterr().err.splitlines() if not line.startswith("Warp CUDA")]
    return code, err


@pytest.mark.parametrize(
    "model_lines, expected",
    [
        ('growth_rate = { labels = "labels.npy", values = { 1 = 0.004, 7 = 0.1, frontal = 0.1 }, default = 0.002 }',
         "unknown regions 7, frontal in values; labels.npy has: 0, 1"),
        ('growth_rate = { file = "short.npy" }', "short.npy has 5 values, but the mesh has 42 vertices and 80 triangles"),
        ('growth_rate = { file = "nan.npy" }', "1 values are NaN or infinite, the first at index 3"),
        ('growth_rate = { file = "negative.npy" }', "must be a number >= 0 on every triangle; 80 of 80 triangles are not"),
        ('growth_rate = { labels = "labels.npy", values = { 1 = -0.004 }, default = 0.002 }', "values.1 must be a number >= 0"),
        ('growth_rate = { labels = "labels.npy", values = { 1 = 0.004 } }', "default is required with labels"),
        ('growth_rate = { file = "missing.npy" }', "file: file not found:"),
        ('growth_rate = { file = "short.npy", default = 1 }', "default goes with labels only"),
        ('growth_rate = { fil = "short.npy" }', "unknown key 'fil' in the field"),
        ('growth_rate = { labels = "corrupt.annot", values = { a = 0.1 }, default = 0.002 }', "corrupt.annot: not a valid label file"),
        ('growth_rate = { file = "corrupt.shape.gii" }', "corrupt.shape.gii: not a valid overlay file"),
        ('growth_rate = { labels = "lh.x.label" , default = 0.002, values = { x = 0.1 } }', "the label names vertex 99, but the mesh has 42 vertices"),
        ('carrying_capacity = { value = 3.0, bumps = [{ center = [0, 0, 0], radius = 100, amplitude = -5 }] }',
         "model.carrying_capacity: must be a number > 0 on every triangle"),
    ],
)  # fmt: skip
def test_bad_fields_exit_2_with_one_line(tmp_path, capsys, model_lines, expected):
    np.save(tmp_path / "labels.npy", np.arange(V) % 2)
    np.save(tmp_path / "short.npy", np.ones(5))
    np.save(tmp_path / "nan.npy", np.where(np.arange(V) == 3, np.nan, 0.002))
    np.save(tmp_path / "negative.npy", -np.ones(V))
    (tmp_path / "corrupt.annot").write_bytes(b"not an annotation")
    (tmp_path / "corrupt.shape.gii").write_text("<GIFTI><broken")
    (tmp_path / "lh.x.label").write_text("#!ascii label\n2\n1 0 0 0 0\n99 0 0 0 0\n")
    code, err = _errors(tmp_path, capsys, model_lines)
    assert code == 2
    assert len(err) == 1 and err[0].startswith("cortexwarp: error: ") and "bad.toml: model." in err[0], err
    assert expected in err[0]
    assert not (tmp_path / "run").exists()


def test_two_region_growth_matches_the_float64_reference(device, tmp_path):
    """A sphere whose upper half grows six times faster: the Warp run against the reference given the same (T,) m."""
    x, faces = ref.jittered_sphere(2, 10.0, 0.04, seed=7)
    mesh = cw.TriangleMesh(x, faces)
    labels = (mesh.vertices[:, 2] > 0).astype(np.int64)
    np.save(tmp_path / "halves.npy", labels)
    model = {
        "elastic_relaxation_time": 5.0,
        "bending_relaxation_time": 5.0,
        "growth_rate": {"labels": tmp_path / "halves.npy", "values": {"1": 0.3}, "default": 0.05},
        "carrying_capacity": 4.0 * float(np.mean(ref.triangle_areas(x, faces))),
    }
    sim = cw.Simulation(cw.Scene(mesh=mesh, model=model, solver={"dt": 0.05}), device=device)
    m = np.where(_majority(labels, sim.faces) == 1, 0.3, 0.05)
    assert np.allclose(sim.model.growth_rate_host, m, rtol=1e-7)
    params = {k: v for k, v in model.items() if k != "growth_rate"}
    reference = ref.ReferenceSimulation(sim.positions(), sim.faces, dt=0.05, growth_rate=m, **params)
    for _ in range(4):
        sim.step(100)
        reference.step(100)
    diag = float(np.linalg.norm(reference.x.max(axis=0) - reference.x.min(axis=0)))
    assert np.max(np.linalg.norm(sim.positions() - reference.x, axis=1)) <= 1e-4 * diag
    assert np.max(np.abs(sim.rest_areas() - reference.rest_areas) / reference.rest_areas) <= 1e-4
    # The regions grew apart: the fast half's triangles gained more rest area than the slow half's.
    gain = reference.rest_areas / ref.triangle_areas(sim.mesh.vertices, sim.faces)
    assert gain[m == 0.3].mean() > 1.3 * gain[m == 0.05].mean()


def test_values_in_use_are_written_and_the_scene_round_trips(tmp_path):
    mesh = _mesh()
    np.save(tmp_path / "labels.npy", _two_regions(mesh))
    path = tmp_path / "s.toml"
    _scene(path, 'growth_rate = { labels = "labels.npy", values = { 1 = 0.004 }, default = 0.002, bumps = [{ center = [0, 0, 20], radius = 5, amplitude = 0.001 }] }', '\n[output]\nformats = []\n')
    scene = cw.load_scene(path)
    expected = scene.model_fields(scene.build_mesh())["growth_rate"]
    again = tmp_path / "again.toml"
    again.write_text(scene.to_toml())
    assert cw.load_scene(again) == scene
    result = cw.run(scene, out=tmp_path / "run", device="cpu")
    with h5py.File(result.out / "frames.h5", "r") as f:
        written = f["mesh/growth_rate"][()]
        capacity = f["mesh/carrying_capacity"][()]
        scene_text = f.attrs["scene"]
    assert written.dtype == np.float32 and np.allclose(written, expected, rtol=1e-6)
    assert np.all(capacity == np.float32(3.0)) and capacity.shape == (T,)
    assert "labels.npy" in scene_text
    with cw.open_run(result.out) as run:
        assert np.array_equal(run.triangle_fields["growth_rate"], written)
        assert run.scene == scene


def test_vertex_to_triangle_is_the_mean():
    faces = np.array([[0, 1, 2], [1, 2, 3]])
    assert np.allclose(vertex_to_triangle(np.array([0.0, 3.0, 6.0, 9.0]), faces), [3.0, 6.0])
