"""TriangleMesh: validation, repairs and reading every supported file format."""

from __future__ import annotations

import logging
import subprocess
import sys

import meshio
import numpy as np
import pytest
import trimesh

from cortexwarp.errors import MeshError
from cortexwarp.mesh import TriangleMesh

# A tetrahedron with outward (counter-clockwise seen from outside) faces,
# bounding box 2 x 3 x 6 (diagonal 7) and volume 6.
TETRA_V = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 6.0]])
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def sphere(subdivisions: int = 1) -> tuple[np.ndarray, np.ndarray]:
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.array(s.vertices, dtype=np.float64), np.array(s.faces, dtype=np.int64)


def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Sum of the signed tetrahedron volumes (origin, a, b, c), by determinants."""
    return float(sum(np.linalg.det(v[face]) for face in f) / 6.0)


def error_of(vertices, faces, name: str = "brain.ply") -> str:
    with pytest.raises(MeshError) as info:
        TriangleMesh(vertices, faces, name=name)
    message = str(info.value)
    assert message.startswith(f"{name}: ")
    assert "\n" not in message
    return message


def file_error_of(path, **kwargs) -> str:
    with pytest.raises(MeshError) as info:
        TriangleMesh.from_file(path, **kwargs)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    assert "\n" not in message
    return message


def rotate_to_min(faces: np.ndarray) -> np.ndarray:
    """Each face cyclically rotated to start at its smallest vertex (same winding)."""
    k = np.argmin(faces, axis=1)
    idx = (k[:, None] + np.arange(3)) % 3
    return np.take_along_axis(faces, idx, axis=1)


# --- valid meshes from arrays ---


def test_arrays_are_stored_as_contiguous_float64_and_int32():
    m = TriangleMesh(TETRA_V.astype(np.float32).tolist(), TETRA_F.astype(np.uint16))
    assert m.name == "<arrays>"
    assert m.vertices.dtype == np.float64 and m.vertices.flags.c_contiguous
    assert m.faces.dtype == np.int32 and m.faces.flags.c_contiguous
    np.testing.assert_array_equal(m.vertices, TETRA_V)
    np.testing.assert_array_equal(m.faces, TETRA_F)
    assert m.notes == []
    assert (m.num_vertices, m.num_triangles) == (4, 4)
    assert m.is_closed
    assert m.bounding_box_diagonal == pytest.approx(7.0, rel=1e-15)


def test_topology_matches_faces():
    v, f = sphere(2)
    m = TriangleMesh(v, f)
    np.testing.assert_array_equal(m.topology.faces, f)
    assert m.topology.num_edges == 3 * len(f) // 2
    assert m.topology.euler_characteristic == 2
    assert not m.topology.boundary_vertex.any()


def test_mesh_is_immutable_and_inputs_are_untouched():
    v, f = TETRA_V.copy(), TETRA_F[:, ::-1].copy()  # inward: gets flipped
    m = TriangleMesh(v, f)
    with pytest.raises(ValueError):
        m.vertices[0, 0] = 1.0
    with pytest.raises(ValueError):
        m.faces[0, 0] = 1
    np.testing.assert_array_equal(f, TETRA_F[:, ::-1])
    assert v.flags.writeable and f.flags.writeable


# --- validation errors, each naming the mesh, what is wrong, where and what is valid ---


def test_vertices_with_wrong_shape():
    message = error_of(np.zeros((4, 2)), TETRA_F)
    assert "vertices" in message and "(V, 3)" in message and "(4, 2)" in message


def test_faces_with_wrong_shape_or_polygons():
    message = error_of(TETRA_V, np.array([[0, 1, 2, 3]]))
    assert "faces" in message and "(T, 3)" in message and "(1, 4)" in message
    assert "only triangle meshes" in message
    message = error_of(TETRA_V, [[0, 1, 2], [0, 1]])  # ragged
    assert "faces" in message and "(T, 3)" in message


def test_wrong_dtypes():
    message = error_of(TETRA_V.astype(str), TETRA_F)
    assert "vertices must be real numbers" in message
    message = error_of(TETRA_V, TETRA_F.astype(np.float64))
    assert "faces must be integer" in message and "float64" in message


def test_empty_and_vertex_only_meshes():
    message = error_of(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    assert "no vertices" in message and "at least one triangle" in message
    message = error_of(TETRA_V, np.zeros((0, 3), dtype=int))
    assert "4 vertices but no triangles" in message


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates(value):
    v, f = sphere(1)
    v[7, 1] = value
    v[9, 0] = value
    message = error_of(v, f)
    assert "NaN or infinite" in message and "first vertex 7" in message
    assert "2 vertices have NaN or infinite coordinates" in message and "must be finite" in message


@pytest.mark.parametrize("bad_index", [42, 100, -1])
def test_face_index_out_of_range(bad_index):
    v, f = sphere(1)  # 42 vertices
    f[3, 1] = bad_index
    f[10, 2] = bad_index
    message = error_of(v, f)
    assert "2 face(s)" in message and "out of range" in message
    assert f"first face 3 = [{f[3, 0]}, {bad_index}, {f[3, 2]}]" in message
    assert "valid indices are 0..41" in message


def test_face_repeating_a_vertex():
    v, f = sphere(1)
    f[5] = [4, 9, 4]
    message = error_of(v, f)
    assert "1 face(s) repeat a vertex" in message and "first face 5 = [4, 9, 4]" in message
    assert "three distinct vertices" in message


def test_degenerate_triangle():
    # Face 1 has three collinear vertices.
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]])
    message = error_of(v, [[0, 1, 2], [1, 0, 3]])
    assert "1 degenerate (zero-area) triangle(s)" in message and "first face 1 = [1, 0, 3]" in message
    assert "areas must exceed" in message


def test_degenerate_tolerance_is_relative_to_mesh_size():
    def pair(eps: float, size: float):
        v = size * np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, -eps, 0]])
        return v, [[0, 1, 2], [1, 0, 3]]

    # Triangle 1 has area eps / 2 relative to a squared diagonal of about 2.
    for size in (1e-6, 1.0, 1e6):
        TriangleMesh(*pair(1e-9, size))
        assert "first face 1 " in error_of(*pair(1e-13, size))
    tiny = TriangleMesh(sphere(3)[0] * 1e-5, sphere(3)[1])
    assert tiny.bounding_box_diagonal == pytest.approx(2e-5 * np.sqrt(3), rel=1e-12)


def test_duplicate_triangles():
    v, f = sphere(1)
    f = np.vstack([f, f[[5]][:, [1, 2, 0]], f[[9]]])  # same triangles, same winding
    message = error_of(v, f)
    assert "duplicate triangles" in message
    assert f"faces 5 = {f[5].tolist()} and 80 = {f[80].tolist()}" in message
    assert "2 triangle(s) repeat" in message and "must appear once" in message


def test_flap_with_p_equal_q():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    message = error_of(v, [[0, 1, 2], [1, 0, 2]])
    assert "flap with p == q" in message and "folded onto each other" in message
    assert "faces 0 = [0, 1, 2] and 1 = [1, 0, 2]" in message


def test_non_manifold_edge():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]])
    message = error_of(v, [[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    assert "non-manifold edge (0, 1)" in message and "3 triangles" in message
    # Vertex numbers in topology errors refer to the vertices that remain.
    v2 = np.vstack([[9.0, 9, 9], v])
    message = error_of(v2, [[1, 2, 3], [2, 1, 4], [1, 2, 5]])
    assert "non-manifold edge (0, 1)" in message and "after dropping 1 unreferenced vertices" in message


def test_inconsistent_orientation():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0]])
    message = error_of(v, [[0, 1, 2], [0, 1, 3]])
    assert "inconsistent orientation" in message and "triangles 0 and 1" in message


# --- repairs ---


def test_unreferenced_vertices_are_dropped_and_faces_remapped(caplog):
    v, f = sphere(1)
    junk = np.array([[1e3, 0, 0], [np.nan, 0, 0], [0, -1e3, 5]])  # never referenced, even NaN is fine
    positions = [0, 18, 44]  # where the junk lands in the padded array
    keep = np.setdiff1d(np.arange(len(v) + 3), positions)
    padded = np.empty((len(v) + 3, 3))
    padded[positions] = junk
    padded[keep] = v
    with caplog.at_level(logging.INFO, logger="cortexwarp"):
        m = TriangleMesh(padded, keep[f], name="padded.obj")
    np.testing.assert_array_equal(m.vertices, v)
    np.testing.assert_array_equal(m.faces, f)
    assert m.bounding_box_diagonal == pytest.approx(np.linalg.norm(v.max(0) - v.min(0)), rel=1e-15)
    assert m.notes == ["dropped 3 unreferenced vertices (first: 0, 18, 44); faces renumbered"]
    assert any("padded.obj: dropped 3 unreferenced" in r.getMessage() for r in caplog.records)


def test_inward_closed_surface_is_flipped(caplog):
    v, f = sphere(2)
    outward = signed_volume(v, f)
    assert outward > 4.0
    with caplog.at_level(logging.WARNING, logger="cortexwarp"):
        m = TriangleMesh(v, f[:, ::-1], name="inside-out.ply")
    assert signed_volume(m.vertices, m.faces) == pytest.approx(outward, rel=1e-12)
    # Every face is its original triangle with the original winding.
    np.testing.assert_array_equal(rotate_to_min(m.faces), rotate_to_min(f))
    assert len(m.notes) == 1 and m.notes[0].startswith("flipped inward-facing normals")
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert any("inside-out.ply: flipped inward-facing normals" in r.getMessage() for r in warnings)
    np.testing.assert_array_equal(m.topology.faces, m.faces)

    tetra = TriangleMesh(TETRA_V, TETRA_F[:, [0, 2, 1]])
    assert signed_volume(tetra.vertices, tetra.faces) == pytest.approx(6.0, rel=1e-14)


def test_outward_closed_surface_is_kept():
    v, f = sphere(2)
    m = TriangleMesh(v, f)
    np.testing.assert_array_equal(m.faces, f)
    assert m.notes == []


@pytest.mark.parametrize("inward", [False, True])
def test_open_hemisphere_is_accepted_without_flipping(inward):
    v, f = sphere(2)
    f = f[v[f].mean(axis=1)[:, 2] > 1e-9]
    if inward:
        f = f[:, ::-1]
    m = TriangleMesh(v, f)
    assert not m.is_closed
    assert m.topology.boundary_vertex.any()
    assert not any("flipped" in note for note in m.notes)
    # Faces are the given ones (renumbered over the kept vertices).
    np.testing.assert_array_equal(m.vertices[m.faces], v[f])


# --- files ---


def write_trimesh(path, v, f, **kwargs):
    trimesh.Trimesh(vertices=v, faces=f, process=False).export(path, **kwargs)


@pytest.mark.parametrize(
    "filename, kwargs",
    [
        ("s.ply", {}),
        ("s_ascii.ply", {"encoding": "ascii"}),
        ("s.obj", {}),
        ("s.off", {}),
    ],
)
def test_trimesh_formats_round_trip(tmp_path, filename, kwargs):
    v, f = sphere(2)
    path = tmp_path / filename
    write_trimesh(path, v, f, **kwargs)
    m = TriangleMesh.from_file(path)
    assert m.name == str(path)
    np.testing.assert_allclose(m.vertices, v, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(m.faces, f)
    assert m.notes == []


@pytest.mark.parametrize("file_type", ["stl", "stl_ascii"])
def test_stl_round_trip_merges_vertices(tmp_path, file_type):
    v, f = sphere(2)
    path = tmp_path / "s.stl"
    write_trimesh(path, v, f, file_type=file_type)
    m = TriangleMesh.from_file(path)
    assert m.num_vertices == len(v)
    assert m.num_triangles == len(f)
    assert m.is_closed
    np.testing.assert_allclose(m.vertices[m.faces], v[f], rtol=0, atol=1e-6)


@pytest.mark.parametrize("offset, expected_vertices", [(0.0, 4), (1e-6, 6)])
def test_stl_merges_only_identical_vertices(tmp_path, offset, expected_vertices):
    # Two triangles sharing edge (1, 0, 0)-(0, 1, 0), stored as separate copies;
    # the copies of the second triangle are -0.0 (identical) or moved by offset.
    v = np.array(
        [
            [0.0, 0, 0], [1, 0, 0], [0, 1, 0],
            [1, -0.0, offset], [1, 1, 0], [-0.0, 1, offset],
        ]
    )
    path = tmp_path / "pair.stl"
    write_trimesh(path, v, [[0, 1, 2], [3, 4, 5]])
    m = TriangleMesh.from_file(path)
    assert m.num_vertices == expected_vertices
    np.testing.assert_allclose(m.vertices[m.faces], v[[[0, 1, 2], [3, 4, 5]]], atol=1e-7)
    assert m.topology.num_edges == (5 if expected_vertices == 4 else 6)


@pytest.mark.parametrize("filename, options", [("s.vtu", {}), ("s.vtk", {}), ("s42.vtk", {"fmt_version": "4.2"})])
def test_meshio_formats_round_trip(tmp_path, filename, options):
    v, f = sphere(2)
    path = tmp_path / filename
    mesh = meshio.Mesh(v, [("triangle", f[:100]), ("triangle", f[100:])])
    if options:
        meshio.vtk.write(path, mesh, binary=False, **options)
    else:
        meshio.write(path, mesh)
    m = TriangleMesh.from_file(path)
    np.testing.assert_array_equal(m.vertices, v)
    np.testing.assert_array_equal(m.faces, f)


def legacy_polydata(v, f, *, version: str, binary: bool, cells: bytes | None = None) -> bytes:
    """A legacy VTK POLYDATA file written per the VTK file-format specification."""

    def block(values, dtype: str) -> bytes:
        values = np.asarray(values).reshape(-1)
        if binary:
            return values.astype(np.dtype(dtype).newbyteorder(">")).tobytes() + b"\n"
        return (" ".join(format(x, ".17g") for x in values.tolist()) + "\n").encode()

    parts = [f"# vtk DataFile Version {version}\n\n".encode(), b"BINARY\n" if binary else b"ASCII\n"]
    parts += [b"DATASET POLYDATA\n", f"POINTS {len(v)} double\n".encode(), block(v, "f8")]
    parts.append(b"METADATA\nINFORMATION 0\n\n")
    if cells is not None:
        parts.append(cells)
    elif version == "5.1":
        parts += [f"POLYGONS {len(f) + 1} {3 * len(f)}\nOFFSETS vtktypeint64\n".encode()]
        parts += [block(np.arange(0, 3 * len(f) + 1, 3), "i8"), b"CONNECTIVITY vtktypeint64\n", block(f, "i8")]
    else:
        parts += [f"POLYGONS {len(f)} {4 * len(f)}\n".encode(), block(np.hstack([np.full((len(f), 1), 3), f]), "i4")]
    parts += [f"POINT_DATA {len(v)}\nSCALARS k float 1\nLOOKUP_TABLE default\n".encode(), block(v[:, 0], "f4")]
    return b"".join(parts)


@pytest.mark.parametrize("version", ["3.0", "4.2", "5.1"])
@pytest.mark.parametrize("binary", [False, True])
def test_legacy_vtk_polydata(tmp_path, version, binary):
    v, f = sphere(2)
    path = tmp_path / "surface.vtk"
    path.write_bytes(legacy_polydata(v, f, version=version, binary=binary))
    m = TriangleMesh.from_file(path)
    np.testing.assert_array_equal(m.vertices, v)
    np.testing.assert_array_equal(m.faces, f)


@pytest.mark.parametrize(
    "cells, expected",
    [
        (b"POLYGONS 2 9\n3 0 1 2\n4 0 1 2 3\n", "polygons with other than 3 vertices"),
        (b"LINES 1 3\n2 0 1\n", "has line cells"),
        (b"", "4 vertices but no triangles"),
    ],
)
def test_legacy_vtk_polydata_without_triangles(tmp_path, cells, expected):
    v = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    path = tmp_path / "cells.vtk"
    path.write_bytes(legacy_polydata(v, None, version="4.2", binary=False, cells=cells))
    assert expected in file_error_of(path)


def test_gifti_round_trip(tmp_path):
    nibabel = pytest.importorskip("nibabel")
    from nibabel.gifti import GiftiDataArray, GiftiImage

    v, f = sphere(2)
    image = GiftiImage(
        darrays=[
            GiftiDataArray(v.astype(np.float32), intent="NIFTI_INTENT_POINTSET", datatype="NIFTI_TYPE_FLOAT32"),
            GiftiDataArray(f.astype(np.int32), intent="NIFTI_INTENT_TRIANGLE", datatype="NIFTI_TYPE_INT32"),
        ]
    )
    path = tmp_path / "lh.pial.surf.gii"
    nibabel.save(image, path)
    m = TriangleMesh.from_file(path)
    np.testing.assert_array_equal(m.vertices, v.astype(np.float32))
    np.testing.assert_array_equal(m.faces, f)

    only_points = GiftiImage(darrays=[image.darrays[0]])
    nibabel.save(only_points, tmp_path / "points.gii")
    message = file_error_of(tmp_path / "points.gii")
    assert "exactly one NIFTI_INTENT_TRIANGLE data array, found 0" in message


@pytest.mark.parametrize("filename", ["lh.pial", "rh.white", "lh.sphere.reg", "subject.smoothwm", "x.inflated"])
def test_freesurfer_round_trip(tmp_path, filename):
    nibabel = pytest.importorskip("nibabel")
    v, f = sphere(2)
    path = tmp_path / filename
    nibabel.freesurfer.write_geometry(str(path), v, f)
    m = TriangleMesh.from_file(path)
    np.testing.assert_array_equal(m.vertices, v.astype(np.float32))
    np.testing.assert_array_equal(m.faces, f)


def test_nibabel_missing(tmp_path, monkeypatch):
    path = tmp_path / "lh.white"
    path.write_bytes(b"\xff\xff\xfe")
    monkeypatch.setitem(sys.modules, "nibabel", None)
    message = file_error_of(path)
    assert message == (
        f"{path}: reading GIfTI/FreeSurfer surfaces needs nibabel: pip install 'cortexwarp[nifti]'"
    )


def test_nibabel_is_imported_only_when_needed():
    code = "import sys, cortexwarp.mesh; assert 'nibabel' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_hand_written_obj(tmp_path):
    # 1-based, negative (relative) indices, v/vt/vn forms, comments, groups, materials.
    text = """# a comment
mtllib missing.mtl
o thing
v 0 0 0
v 1 0 0 # trailing comment
v 0 1 0 0.5 0.5 0.5
vt 0 0
vn 0 0 1
g first
usemtl a
f 1/1/1 2/1/1 3/1/1
v 1 1 0
usemtl b
s off
f -3//1 -1//1 -2//1
l 1 2
"""
    path = tmp_path / "pair.obj"
    path.write_text(text)
    m = TriangleMesh.from_file(path)
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [1, 3, 2]])


def test_hand_written_off(tmp_path):
    text = """# header comment
COFF 4 2 0
0 0 0 255 0 0 255
1 0 0 255 0 0 255  # trailing comment
0 1 0 255 0 0 255

1 1 0 255 0 0 255
3 0 1 2 255 255 255
3 1 3 2
"""
    path = tmp_path / "pair.off"
    path.write_text(text)
    m = TriangleMesh.from_file(path)
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [1, 3, 2]])


QUAD_PLY = """ply
format ascii 1.0
element vertex 5
property float x
property float y
property float z
element face 2
property list uchar int vertex_indices
end_header
0 0 0
1 0 0
1 1 0
0 1 0
2 0 0
3 1 4 2
4 0 1 2 3
"""


@pytest.mark.parametrize(
    "filename, text, where",
    [
        ("q.ply", QUAD_PLY, "quads or polygons among its 2 faces"),
        ("q.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\n\nf 1 2 3 4\n", "line 7: face has 4 vertices"),
        ("q.off", "OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n5 0 1 2 3 0\n", "line 8: face has 5 vertices"),
    ],
)
def test_polygon_faces_are_rejected(tmp_path, filename, text, where):
    path = tmp_path / filename
    path.write_text(text)
    message = file_error_of(path)
    assert where in message and "only triangle meshes are supported" in message


def test_meshio_cells_other_than_triangles(tmp_path):
    v = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    path = tmp_path / "quads.vtu"
    meshio.write(path, meshio.Mesh(v, [("triangle", [[0, 1, 2]]), ("quad", [[0, 1, 2, 3]])]))
    message = file_error_of(path)
    assert "quad cells" in message and "only triangle meshes" in message


def test_missing_file_and_directory(tmp_path):
    assert "no such file" in file_error_of(tmp_path / "nope.ply")
    folder = tmp_path / "folder.ply"
    folder.mkdir()
    assert "not a file" in file_error_of(folder)


def test_unknown_format(tmp_path):
    path = tmp_path / "brain.xyz"
    path.write_text("0 0 0\n")
    message = file_error_of(path)
    assert "unknown surface format '.xyz'" in message
    for suffix in (".ply", ".obj", ".off", ".stl", ".vtk", ".vtu", ".gii", "lh.pial"):
        assert suffix in message


@pytest.mark.parametrize(
    "filename, content, expected",
    [
        ("bad.ply", b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\nzz\n", "not a valid PLY file"),
        ("bad.vtu", b"<VTKFile broken", "not a valid VTU file"),
        ("bad.vtk", b"not a vtk file at all\n", "not a valid VTK file"),
        ("cut.vtk", b"# vtk DataFile Version 4.2\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n0 0 0 1\n", "ends after 4"),
        ("bad.gii", b"<not gifti>", "not a valid GIfTI file"),
        ("lh.thickness", b"\x00\x01\x02", "not a valid FreeSurfer surface file"),
        ("bad.obj", b"v 0 0 zero\n", "not a valid OBJ file (line 1"),
        ("bad.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n", "it ends early"),
        ("bad2.off", b"PLY\n", "the first line must start with OFF"),
        ("empty.stl", b"", "not a valid STL file"),
    ],
)
def test_unreadable_files(tmp_path, filename, content, expected):
    if filename.endswith((".gii", ".thickness")):
        pytest.importorskip("nibabel")
    path = tmp_path / filename
    path.write_bytes(content)
    assert expected in file_error_of(path)


def test_validation_errors_name_the_file(tmp_path):
    v, f = sphere(1)
    f[2] = [0, 1, 99]
    path = tmp_path / "broken.vtu"
    meshio.write(path, meshio.Mesh(v, [("triangle", f)]))
    message = file_error_of(path)
    assert "first face 2 = [0, 1, 99]" in message


def test_scale_multiplies_coordinates(tmp_path):
    v, f = sphere(2)
    path = tmp_path / "s.vtu"
    meshio.write(path, meshio.Mesh(v, [("triangle", f)]))
    m = TriangleMesh.from_file(path, scale=2.5)
    np.testing.assert_array_equal(m.vertices, 2.5 * v)
    assert m.bounding_box_diagonal == pytest.approx(2.5 * TriangleMesh(v, f).bounding_box_diagonal, rel=1e-15)


@pytest.mark.parametrize("scale", [0, -1.0, np.nan, np.inf, "2", True])
def test_invalid_scale(tmp_path, scale):
    path = tmp_path / "s.off"
    write_trimesh(path, *sphere(1))
    message = file_error_of(path, scale=scale)
    assert "scale must be a positive finite number" in message
