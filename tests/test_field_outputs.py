"""GIfTI and FreeSurfer results, and the extra point data of the .vtu snapshots, read back with nibabel and meshio."""

from __future__ import annotations

import h5py
import meshio
import nibabel as nib
import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp.surfaces import write_surface

SCALE = 10.0


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("field_outputs"))


def _run(tmp_path):
    """The phantom written in centimetres and read back with mesh.scale = 10, a two-region growth field,
    self-intersection on; 3 frames, a snapshot every 2."""
    mesh = cw.Scene(mesh={"phantom": {"subdivisions": 1}}).build_mesh()
    write_surface(tmp_path / "cortex.gii", mesh.vertices / SCALE, mesh.faces)
    np.save(tmp_path / "halves.npy", (mesh.vertices[:, 0] > 0).astype(np.int64))
    scene_path = tmp_path / "s.toml"
    scene_path.write_text(
        f"""
[mesh]
source = "cortex.gii"
scale = {SCALE}

[model]
growth_rate = {{ labels = "halves.npy", values = {{ 1 = 0.05 }}, default = 0.01 }}
elastic_relaxation_time = 5.0

[self_intersection]

[solver]
frames = 3
steps_per_frame = 20

[output]
mesh_every = 2
formats = ["vtu", "gifti", "freesurfer"]
"""
    )
    return cw.run(cw.load_scene(scene_path), out=tmp_path / "run", device="cpu"), mesh


def test_gifti_freesurfer_and_vtu_outputs_read_back(finished):
    result, mesh = finished
    out = result.out
    with h5py.File(out / "frames.h5", "r") as h5:
        positions = h5["frames/positions"][()].astype(np.float64)
        mean_curvature = h5["frames/mean_curvature"][()]
        constrained = h5["frames/constrained"][()]
        growth = h5["mesh/growth_rate"][()].astype(np.float64)
    faces = mesh.faces
    V = len(mesh.vertices)
    # Per-vertex growth: each vertex the mean of its triangles (brute force).
    per_vertex = np.array([growth[np.any(faces == i, axis=1)].mean() for i in range(V)])
    assert set(np.round(growth, 6)) == {0.01, 0.05}

    # The final surface in the input's coordinates (centimetres): the last frame divided by the scale.
    surface = nib.load(out / "final.surf.gii")
    points = surface.get_arrays_from_intent("NIFTI_INTENT_POINTSET")[0].data
    triangles = surface.get_arrays_from_intent("NIFTI_INTENT_TRIANGLE")[0].data
    assert np.array_equal(triangles, faces)
    assert np.allclose(points, positions[-1] / SCALE, atol=1e-6)
    assert np.allclose(cw.TriangleMesh.from_file(out / "final.surf.gii").vertices * SCALE, positions[-1], atol=1e-4)

    def overlay(name):
        image = nib.load(out / f"final.{name}.shape.gii")
        assert len(image.darrays) == 1 and image.darrays[0].intent == nib.nifti1.intent_codes["NIFTI_INTENT_SHAPE"]
        return image.darrays[0].data

    displacement = np.linalg.norm(positions[-1] - positions[0], axis=1) / SCALE
    assert np.allclose(overlay("displacement"), displacement, atol=1e-6)
    assert displacement.max() > 1e-3  # the surface moved
    assert np.allclose(overlay("mean_curvature"), mean_curvature[-1], equal_nan=True)
    assert np.allclose(overlay("growth_rate"), per_vertex, rtol=1e-6)
    assert np.array_equal(overlay("constrained"), constrained[-1])

    # Snapshots 0, 2, 3 as GIfTI surfaces; the time series has one data array per snapshot.
    snapshots = sorted(p.name for p in (out / "gifti").glob("frame_*.surf.gii"))
    assert snapshots == ["frame_00000.surf.gii", "frame_00002.surf.gii", "frame_00003.surf.gii"]
    frame2 = nib.load(out / "gifti/frame_00002.surf.gii").get_arrays_from_intent("NIFTI_INTENT_POINTSET")[0].data
    assert np.allclose(frame2, positions[2] / SCALE, atol=1e-6)
    series = nib.load(out / "gifti/series.mean_curvature.func.gii")
    assert len(series.darrays) == 3
    assert np.allclose(series.darrays[1].data, mean_curvature[2], equal_nan=True)

    # FreeSurfer surface and morph files.
    vertices, fs_faces = nib.freesurfer.read_geometry(out / "freesurfer/final")
    assert np.array_equal(fs_faces, faces) and np.allclose(vertices, positions[-1] / SCALE, atol=1e-6)
    assert np.allclose(nib.freesurfer.read_morph_data(out / "freesurfer/final.displacement"), displacement, atol=1e-6)
    assert np.allclose(nib.freesurfer.read_morph_data(out / "freesurfer/final.growth_rate"), per_vertex, rtol=1e-6)

    # The .vtu snapshots: displacement (vector, simulation units), growth and the constrained flag.
    vtu = meshio.read(out / "vtu/frame_00002.vtu")
    assert np.allclose(vtu.point_data["displacement"], positions[2] - positions[0], atol=1e-5)
    assert np.allclose(vtu.point_data["growth_rate"], per_vertex, rtol=1e-6)
    assert np.array_equal(vtu.point_data["constrained"], constrained[2].astype(vtu.point_data["constrained"].dtype))


def test_a_rerun_without_gifti_removes_the_earlier_files(finished, tmp_path):
    import shutil

    from cortexwarp.output import RunWriter

    folder = tmp_path / "again"
    shutil.copytree(finished[0].out, folder)
    assert (folder / "final.surf.gii").exists()
    faces = finished[1].faces
    writer = RunWriter(folder, faces=faces, scene_toml="", scene={}, frames=1, mesh_every=1, formats=["vtu"], device="cpu", device_name="cpu")
    writer.close("interrupted")
    assert not (folder / "final.surf.gii").exists() and not list(folder.glob("final.*.shape.gii"))
    assert not list((folder / "gifti").glob("*.gii")) and not list((folder / "freesurfer").glob("final*"))
