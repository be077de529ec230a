"""Surface and mask formats of the field: gzipped GIfTI, MEDIT .mesh, FreeSurfer surfaces, .mgz masks; round trips."""

from __future__ import annotations

import gzip

import nibabel as nib
import numpy as np
import pytest
from scipy.spatial import Delaunay

import cortexwarp as cw
import reference as ref
from cortexwarp.masks import load_mask
from cortexwarp.surfaces import tetrahedra_boundary, write_surface


def _sphere():
    return ref.jittered_sphere(2, 10.0, 0.04, seed=3)


@pytest.mark.parametrize("name", ["s.gii", "s.gii.gz", "s.mesh", "lh.test", "s.pial", "s.ply", "s.vtk"])
def test_surfaces_round_trip(tmp_path, name):
    x, faces = _sphere()
    path = write_surface(tmp_path / name, x, faces)
    mesh = cw.TriangleMesh.from_file(path)
    assert np.array_equal(mesh.faces, faces)
    assert np.allclose(mesh.vertices, x, atol=1e-5 * 10.0)
    assert mesh.notes == []


def test_gzipped_gifti_is_what_nibabel_reads(tmp_path):
    x, faces = _sphere()
    path = write_surface(tmp_path / "lh.pial.gii.gz", x, faces)
    image = nib.GiftiImage.from_bytes(gzip.decompress(path.read_bytes()))
    points = image.get_arrays_from_intent("NIFTI_INTENT_POINTSET")[0].data
    triangles = image.get_arrays_from_intent("NIFTI_INTENT_TRIANGLE")[0].data
    assert np.allclose(points, x, atol=1e-5) and np.array_equal(triangles, faces)
    # A gzipped file nibabel wrote is read too.
    plain = tmp_path / "plain.gii"
    nib.save(image, plain)
    (tmp_path / "other.gii.gz").write_bytes(gzip.compress(plain.read_bytes()))
    assert np.array_equal(cw.TriangleMesh.from_file(tmp_path / "other.gii.gz").faces, faces)


def _cube_tetrahedra(n=4, side=2.0):
    g = np.linspace(0.0, side, n)
    points = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
    points = points + np.random.default_rng(0).uniform(-1e-3, 1e-3, points.shape) * (points % side != 0)
    return points, Delaunay(points).simplices


def test_medit_volume_mesh_loads_as_its_outward_boundary(tmp_path):
    import meshio
    from meshio import medit

    points, tets = _cube_tetrahedra()
    medit.write(tmp_path / "brain.mesh", meshio.Mesh(points, [("tetra", tets)]))
    mesh = cw.TriangleMesh.from_file(tmp_path / "brain.mesh")
    assert mesh.is_closed and mesh.topology.euler_characteristic == 2
    # Outward as read: no flip was needed, and the enclosed volume is the cube's.
    assert not any("flipped" in note for note in mesh.notes)
    p = mesh.vertices[mesh.faces]
    volume = np.einsum("ij,ij->", p[:, 0], np.cross(p[:, 1], p[:, 2])) / 6.0
    assert volume == pytest.approx(8.0, rel=1e-3)
    assert ref.triangle_areas(mesh.vertices, mesh.faces).sum() == pytest.approx(24.0, rel=1e-3)
    # Every boundary face is a face of exactly one tetrahedron (brute force).
    count = {}
    for tet in tets:
        for k in range(4):
            key = tuple(sorted(np.delete(tet, k)))
            count[key] = count.get(key, 0) + 1
    assert sorted(tuple(sorted(f)) for f in tetrahedra_boundary(points, tets)) == sorted(k for k, c in count.items() if c == 1)


def test_medit_quads_are_refused(tmp_path):
    (tmp_path / "q.mesh").write_text(
        "MeshVersionFormatted 1\nDimension 3\nVertices\n4\n0 0 0 0\n1 0 0 0\n1 1 0 0\n0 1 0 0\nQuadrilaterals\n1\n1 2 3 4 0\nEnd\n"
    )
    with pytest.raises(cw.MeshError, match=r"q\.mesh: has quad cells; only triangle meshes"):
        cw.TriangleMesh.from_file(tmp_path / "q.mesh")


def test_mgz_mask_with_labels(tmp_path):
    image = np.zeros((6, 7, 8), dtype=np.int32)
    image[1:3, 2:4, 3:5] = 4
    image[4, 5, 6] = 17
    affine = np.array([[2.0, 0, 0, -5.0], [0, 2.0, 0, -6.0], [0, 0, 2.0, -7.0], [0, 0, 0, 1]])
    nib.save(nib.MGHImage(image, affine), tmp_path / "aseg.mgz")
    mask = load_mask(tmp_path / "aseg.mgz", labels=[4])
    assert np.array_equal(mask.forbidden, image == 4)
    assert np.allclose(mask.affine, affine)
    assert np.array_equal(load_mask(tmp_path / "aseg.mgz").forbidden, image != 0)
    scene = cw.Scene(skull={"mask": tmp_path / "aseg.mgz", "labels": [4, 17]})
    assert scene.skull.mask.name == "aseg.mgz"
