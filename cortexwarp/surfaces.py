"""Surface files in the field's formats, each reader beside its writer.

- GIfTI ``.gii`` and gzipped ``.gii.gz``: one ``NIFTI_INTENT_POINTSET`` and one
  ``NIFTI_INTENT_TRIANGLE`` data array (needs nibabel); per-vertex overlays as
  ``NIFTI_INTENT_SHAPE`` files (Freeview, Connectome Workbench).
- FreeSurfer surfaces (``lh.pial``, ``*.white``, ...) and morph data
  (``lh.curv``, ``lh.thickness``), both through nibabel.
- MEDIT ``.mesh`` (ASCII, as Tallinen-style codes write it), through meshio: a
  file with triangles is that surface; a tetrahedral volume mesh without
  triangles gives its boundary surface (the faces that belong to one
  tetrahedron only, oriented outward), so a brain volume mesh loads as its
  outer surface.

:func:`read_surface` reads every format :meth:`cortexwarp.TriangleMesh.from_file`
takes (these and PLY, OBJ, OFF, STL, VTK, VTU) as the file holds it, and
:func:`write_surface` writes each of them; both choose the format by the file name.
"""

from __future__ import annotations

import gzip
import os
from pathlib import Path

import numpy as np

from .errors import CortexwarpError, MeshError, not_valid, one_line

__all__ = [
    "FieldFiles",
    "anatomical_structure",
    "read_gifti_surface",
    "read_medit",
    "read_surface",
    "tetrahedra_boundary",
    "vertex_means",
    "write_gifti_overlay",
    "write_gifti_surface",
    "write_surface",
]

_POINTSET, _TRIANGLE = 1008, 1009  # NIFTI_INTENT_POINTSET, NIFTI_INTENT_TRIANGLE


def _nibabel(purpose: str):
    from .optional import require

    return require("nibabel", purpose)


def load_gifti(path: Path):
    """The GIfTI image in ``path``, gunzipped first for a ``.gz`` name."""
    nibabel = _nibabel("reading GIfTI files")
    if path.name.lower().endswith(".gz"):
        with gzip.open(path, "rb") as stream:
            return nibabel.GiftiImage.from_bytes(stream.read())
    image = nibabel.load(path)
    if not isinstance(image, nibabel.GiftiImage):
        raise ValueError("not a GIfTI image")
    return image


def _save_gifti(image, path: Path) -> None:
    data = image.to_bytes()
    path.write_bytes(gzip.compress(data, mtime=0) if path.name.lower().endswith(".gz") else data)


def read_gifti_surface(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (T, 3) faces of a GIfTI surface; ValueError naming the missing array."""
    image = load_gifti(path)
    arrays = {}
    for intent, label in ((_POINTSET, "NIFTI_INTENT_POINTSET"), (_TRIANGLE, "NIFTI_INTENT_TRIANGLE")):
        found = [d for d in image.darrays if d.intent == intent]
        if len(found) != 1:
            raise ValueError(f"a GIfTI surface needs exactly one {label} data array, found {len(found)}")
        arrays[intent] = found[0].data
    return arrays[_POINTSET], arrays[_TRIANGLE]


def anatomical_structure(source) -> str | None:
    """The Connectome Workbench structure of a surface file: a GIfTI's ``AnatomicalStructurePrimary``,
    else ``CortexLeft`` / ``CortexRight`` for a name that starts with ``lh.`` / ``rh.``; None when
    neither says (the phantom, a plain mesh)."""
    if not isinstance(source, (str, os.PathLike)):
        return None
    path = Path(source)
    if path.name.lower().endswith((".gii", ".gii.gz")):
        try:
            image = load_gifti(path)
            found = [d.meta.get("AnatomicalStructurePrimary") for d in image.darrays if d.intent == _POINTSET]
            found.append(image.meta.get("AnatomicalStructurePrimary"))
            structure = next((s for s in found if s), None)
            if structure:
                return structure
        except Exception:  # the run read this file already; a structure it lacks is no error
            pass
    hemisphere = path.name[:3].lower()
    return {"lh.": "CortexLeft", "rh.": "CortexRight"}.get(hemisphere)


def write_gifti_surface(path: Path, vertices: np.ndarray, faces: np.ndarray, *, structure: str | None = None) -> None:
    """A GIfTI surface (float32 coordinates, int32 faces); ``structure`` (e.g. ``"CortexLeft"``) as
    the ``AnatomicalStructurePrimary`` tag that Connectome Workbench reads."""
    nibabel = _nibabel("writing GIfTI files")
    meta = nibabel.gifti.GiftiMetaData({"AnatomicalStructurePrimary": structure}) if structure else None
    points = nibabel.gifti.GiftiDataArray(
        np.asarray(vertices, dtype=np.float32), intent="NIFTI_INTENT_POINTSET", datatype="NIFTI_TYPE_FLOAT32", meta=meta
    )
    triangles = nibabel.gifti.GiftiDataArray(
        np.asarray(faces, dtype=np.int32), intent="NIFTI_INTENT_TRIANGLE", datatype="NIFTI_TYPE_INT32"
    )
    _save_gifti(nibabel.GiftiImage(darrays=[points, triangles]), path)


def write_gifti_overlay(path: Path, values: np.ndarray, *, name: str) -> None:
    """A per-vertex (V,) or time series (F, V) overlay as a GIfTI shape file (one data array per frame)."""
    nibabel = _nibabel("writing GIfTI files")
    rows = np.atleast_2d(np.asarray(values, dtype=np.float32))
    darrays = [
        nibabel.gifti.GiftiDataArray(
            row, intent="NIFTI_INTENT_SHAPE", datatype="NIFTI_TYPE_FLOAT32", meta=nibabel.gifti.GiftiMetaData({"Name": name})
        )
        for row in rows
    ]
    _save_gifti(nibabel.GiftiImage(darrays=darrays), path)


def tetrahedra_boundary(points: np.ndarray, tetrahedra: np.ndarray) -> np.ndarray:
    """(T, 3) the faces of a tetrahedral mesh that belong to one tetrahedron only, oriented outward."""
    tets = np.asarray(tetrahedra, dtype=np.int64).copy()
    a, b, c, d = (points[tets[:, k]] for k in range(4))
    negative = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) < 0
    tets[negative] = tets[negative][:, [0, 1, 3, 2]]  # every tetrahedron positively oriented
    # The face opposite each corner, counter-clockwise seen from outside a positive tetrahedron.
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.reshape(-1)] == 1]


def read_medit(path: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (T, 3) faces of a MEDIT ``.mesh`` file (see the module docstring)."""
    from meshio import medit

    mesh = medit.read(path)
    kinds = {block.type for block in mesh.cells}
    triangles = [block.data for block in mesh.cells if block.type == "triangle"]
    polygons = sorted(kinds & {"quad", "polygon"})
    if polygons:
        raise MeshError(f"{name}: has {', '.join(polygons)} cells; only triangle meshes are supported (triangulate the surface first)")
    if triangles:
        return mesh.points, np.concatenate(triangles)
    tetrahedra = [block.data for block in mesh.cells if block.type == "tetra"]
    if tetrahedra:
        return mesh.points, tetrahedra_boundary(np.asarray(mesh.points, dtype=np.float64), np.concatenate(tetrahedra))
    raise MeshError(f"{name}: a MEDIT surface needs Triangles (or Tetrahedra, whose boundary is taken); found {', '.join(sorted(kinds)) or 'no cells'}")


_FREESURFER = (".pial", ".white", ".smoothwm", ".orig", ".sphere", ".inflated")


def write_surface(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a triangle surface in the format its name says: ``.gii``, ``.gii.gz``, ``.mesh``,
    a FreeSurfer surface (``lh.*``, ``rh.*``, ``*.pial``, ``*.white``, ...), or ``.ply``, ``.obj``,
    ``.off``, ``.stl``, ``.vtk``, ``.vtu``. ValueError for another name."""
    path = Path(path)
    lower = path.name.lower()
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int32)
    if lower.endswith((".gii", ".gii.gz")):
        write_gifti_surface(path, vertices, faces)
    elif lower.endswith(".mesh"):
        import meshio
        from meshio import medit

        medit.write(path, meshio.Mesh(vertices, [("triangle", faces)]))
    elif path.suffix.lower() in _FREESURFER or lower.startswith(("lh.", "rh.")):
        _nibabel("writing FreeSurfer surfaces").freesurfer.write_geometry(path, vertices, faces)
    elif path.suffix.lower() in (".ply", ".obj", ".off", ".stl"):
        import trimesh

        trimesh.Trimesh(vertices, faces, process=False).export(path)
    elif path.suffix.lower() in (".vtk", ".vtu"):
        import meshio

        meshio.write(path, meshio.Mesh(vertices, [("triangle", faces)]))
    else:
        raise ValueError(
            f"{path}: unknown surface format; valid: .gii, .gii.gz, .mesh, FreeSurfer (lh.*, *.pial, ...), .ply, .obj, .off, .stl, .vtk, .vtu"
        )
    return path


_SUPPORTED = (
    ".ply, .obj, .off, .stl, .vtk, .vtu, .gii and .gii.gz (GIfTI), .mesh (MEDIT) and FreeSurfer surfaces "
    "(lh.pial, rh.white, *.pial, *.white, *.smoothwm, *.orig, *.sphere, *.inflated)"
)
_ONLY_TRIANGLES = "only triangle meshes are supported (triangulate the surface first)"


def read_surface(path: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (T, 3) faces of the surface file ``path``, as found in it, in the format
    its name says (those of :meth:`cortexwarp.TriangleMesh.from_file`). Raises MeshError naming
    ``name`` for an unknown format or a file its reader fails on."""
    reader, label = _reader_for(path, name)
    try:
        return reader(path, name)
    except MeshError:
        raise
    except Exception as exc:  # any failure of a reader means the file is unreadable
        raise MeshError(not_valid(name, label, exc)) from exc


# --- readers: each returns (vertices (V, 3), faces (T, 3)) as found in the file ---


def _reader_for(path: Path, name: str):
    suffix = path.suffix.lower()
    readers = {
        ".ply": (_read_ply, "PLY"),
        ".obj": (_read_obj, "OBJ"),
        ".off": (_read_off, "OFF"),
        ".stl": (_read_stl, "STL"),
        ".vtk": (_read_vtk, "VTK"),
        ".vtu": (_read_vtk, "VTU"),
        ".gii": (_read_gifti, "GIfTI"),
        ".mesh": (read_medit, "MEDIT"),
    }
    if path.name.lower().endswith(".gii.gz"):
        return _read_gifti, "gzipped GIfTI"
    if suffix in readers:
        return readers[suffix]
    if suffix in _FREESURFER or path.name.startswith(("lh.", "rh.")):
        return _read_freesurfer, "FreeSurfer surface"
    found = path.suffix or "(no extension)"
    raise MeshError(f"{name}: unknown surface format {found!r}; supported: {_SUPPORTED}")


def _polygon_error(name: str, where: str, count: int) -> MeshError:
    return MeshError(f"{name}: {where} has {count} vertices; {_ONLY_TRIANGLES}")


def _read_ply(path: Path, name: str):
    from trimesh.exchange.ply import load_ply

    declared = 0
    with open(path, "rb") as stream:
        for raw in stream:
            words = raw.split()
            if words[:2] == [b"element", b"face"] and len(words) == 3:
                declared = int(words[2])
            if words[:1] == [b"end_header"]:
                break
        stream.seek(0)
        loaded = load_ply(stream, fix_texture=False, skip_materials=True)
    vertices = loaded.get("vertices")
    faces = loaded.get("faces")
    vertices = np.zeros((0, 3)) if vertices is None else vertices
    faces = np.zeros((0, 3), dtype=np.int64) if faces is None else np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) != declared:
        raise MeshError(f"{name}: quads or polygons among its {declared} faces; {_ONLY_TRIANGLES}")
    return vertices, faces


def _read_stl(path: Path, name: str):
    import trimesh

    data = path.read_bytes()
    if not data.lstrip()[:5].lower() == b"solid":  # binary: an 80-byte header, a count, 50 bytes a triangle
        declared = int.from_bytes(data[80:84], "little") if len(data) >= 84 else None
        if declared is None or len(data) != 84 + 50 * declared:
            what = f"{len(data)} bytes" if declared is None else f"{len(data)} bytes declaring {declared} triangles"
            raise MeshError(f"{name}: not a valid STL file (not ASCII STL, and as binary STL {what}: a binary STL "
                            "has 84 + 50 bytes per triangle)")
    loaded = trimesh.load_mesh(path, file_type="stl", process=False)
    corners = np.asarray(loaded.vertices, dtype=np.float64)[np.asarray(loaded.faces)].reshape(-1, 3)
    # STL stores every triangle with its own vertex copies: merge bit-identical
    # positions (+ 0.0 makes -0.0 and 0.0 one value), numbered by first appearance.
    corners = corners + 0.0
    order = np.lexsort((corners[:, 2], corners[:, 1], corners[:, 0]))
    sorted_corners = corners[order]
    starts = np.ones(len(corners), dtype=bool)
    starts[1:] = np.any(sorted_corners[1:] != sorted_corners[:-1], axis=1)
    group = np.empty(len(corners), dtype=np.int64)
    group[order] = np.cumsum(starts) - 1
    first = order[starts]  # the stable sort puts each group's first appearance first
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return corners[np.sort(first)], rank[group].reshape(-1, 3)


def _text_lines(path: Path):
    """Yield (line number, tokens) of the non-empty lines, '#' comments removed."""
    text = path.read_text(encoding="utf-8", errors="replace").replace("\\\n", " ")
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split("#", 1)[0].split()
        if tokens:
            yield number, tokens


def _read_obj(path: Path, name: str):
    vertices: list[tuple[float, float, float]] = []
    faces: list[list[int]] = []
    number = 0
    try:
        for number, tokens in _text_lines(path):
            key = tokens[0]
            if key == "v":
                vertices.append((float(tokens[1]), float(tokens[2]), float(tokens[3])))
            elif key == "f":
                if len(tokens) != 4:
                    raise _polygon_error(name, f"line {number}: face", len(tokens) - 1)
                face = []
                for token in tokens[1:]:
                    # "v", "v/vt", "v//vn" or "v/vt/vn"; 1-based, negative counts back from the last vertex
                    index = int(token.split("/", 1)[0])
                    if index == 0:
                        raise ValueError("vertex index 0 (OBJ indices start at 1)")
                    face.append(index - 1 if index > 0 else len(vertices) + index)
                faces.append(face)
    except (ValueError, IndexError) as exc:
        raise MeshError(f"{name}: not a valid OBJ file (line {number}: {exc})") from None
    return np.array(vertices, dtype=np.float64).reshape(-1, 3), np.array(faces, dtype=np.int64).reshape(-1, 3)


def _read_off(path: Path, name: str):
    lines = _text_lines(path)
    number = 0
    try:
        number, tokens = next(lines)
        header = tokens[0]
        if not header.endswith("OFF"):
            raise ValueError(f"the first line must start with OFF, found {header!r}")
        prefix = header[:-3]
        if "4" in prefix or "n" in prefix:
            raise ValueError(f"only 3-D OFF is supported, found {header!r}")
        counts = tokens[1:]
        if counts[:1] == ["BINARY"]:
            raise ValueError("binary OFF is not supported; save it as ASCII OFF")
        if not counts:
            number, counts = next(lines)
        num_vertices, num_faces = int(counts[0]), int(counts[1])
        vertices = np.empty((num_vertices, 3), dtype=np.float64)
        for i in range(num_vertices):
            number, tokens = next(lines)
            vertices[i] = (float(tokens[0]), float(tokens[1]), float(tokens[2]))
        faces = np.empty((num_faces, 3), dtype=np.int64)
        for t in range(num_faces):
            number, tokens = next(lines)
            if int(tokens[0]) != 3:
                raise _polygon_error(name, f"line {number}: face", int(tokens[0]))
            faces[t] = (int(tokens[1]), int(tokens[2]), int(tokens[3]))
    except StopIteration:
        raise MeshError(f"{name}: not a valid OFF file (it ends early, after line {number})") from None
    except (ValueError, IndexError) as exc:
        raise MeshError(f"{name}: not a valid OFF file (line {number}: {exc})") from None
    return vertices, faces


def _read_vtk(path: Path, name: str):
    if path.suffix.lower() == ".vtu":
        from meshio.vtu import read
    else:
        header = _LegacyVtk(path.read_bytes())
        if header.dataset == "POLYDATA":
            return header.polydata(name)
        from meshio.vtk import read
    # The format's own reader: meshio.read reports a failure by exiting the process.
    mesh = read(path)
    others = sorted({block.type for block in mesh.cells if block.type != "triangle"})
    if others:
        raise MeshError(f"{name}: has {', '.join(others)} cells; {_ONLY_TRIANGLES}")
    blocks = [block.data for block in mesh.cells]
    return mesh.points, np.concatenate(blocks) if blocks else np.zeros((0, 3), dtype=np.int64)


_VTK_TYPES = {
    "unsigned_char": "u1", "char": "i1", "unsigned_short": "u2", "short": "i2",
    "unsigned_int": "u4", "int": "i4", "unsigned_long": "u8", "long": "i8",
    "float": "f4", "double": "f8", "vtktypeint32": "i4", "vtktypeuint32": "u4",
    "vtktypeint64": "i8", "vtktypeuint64": "u8",
}  # fmt: skip
_VTK_CELL_KINDS = {
    "VERTICES": "vertex", "LINES": "line", "POLYGONS": "polygon", "TRIANGLE_STRIPS": "triangle strip",
}  # fmt: skip


class _LegacyVtk:
    """Sections of a legacy VTK file (ASCII or big-endian binary, versions up to 5.1), read in order.

    meshio reads every legacy dataset but POLYDATA, the usual one for surfaces;
    this reads that one.
    """

    def __init__(self, data: bytes):
        self.data, self.pos = data, 0
        version, _title, encoding = (self._raw_line() for _ in range(3))
        if not version.startswith("# vtk DataFile"):
            raise ValueError("the first line must be '# vtk DataFile Version ...'")
        self.binary = encoding.strip().upper() == "BINARY"
        words = self._line()
        self.dataset = words[1].upper() if words[:1] == ["DATASET"] and len(words) > 1 else ""

    def _raw_line(self) -> str:
        end = self.data.find(b"\n", self.pos)
        end = len(self.data) if end < 0 else end
        line = self.data[self.pos : end].decode("ascii", "replace")
        self.pos = end + 1
        return line

    def _line(self) -> list[str]:
        while self.pos < len(self.data):
            words = self._raw_line().split()
            if words:
                return words
        return []

    def _values(self, count: int, type_name: str) -> np.ndarray:
        dtype = np.dtype(_VTK_TYPES[type_name.lower()])
        if self.binary:
            values = np.frombuffer(self.data, dtype=dtype.newbyteorder(">"), count=count, offset=self.pos)
            self.pos += count * dtype.itemsize
            return values.astype(dtype)
        tokens = self.data[self.pos :].split(maxsplit=count)
        if len(tokens) < count:
            raise ValueError(f"expected {count} values, the file ends after {len(tokens)}")
        self.pos = len(self.data) - (len(tokens[count]) if len(tokens) > count else 0)
        return np.array(tokens[:count], dtype=dtype)

    def polydata(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        points = np.zeros((0, 3))
        faces = np.zeros((0, 3), dtype=np.int64)
        while words := self._line():
            key = words[0].upper()
            if key == "POINTS":
                count = int(words[1])
                points = self._values(3 * count, words[2]).reshape(count, 3)
            elif key in _VTK_CELL_KINDS:
                if key != "POLYGONS":
                    raise MeshError(f"{name}: has {_VTK_CELL_KINDS[key]} cells; {_ONLY_TRIANGLES}")
                faces = self._triangles(int(words[1]), int(words[2]), name)
            elif key == "METADATA":
                while self.pos < len(self.data) and self._raw_line().strip():
                    pass
            elif key in ("POINT_DATA", "CELL_DATA"):
                break
            else:
                raise ValueError(f"unsupported POLYDATA section {words[0]!r}")
        return points, faces

    def _triangles(self, count: int, size: int, name: str) -> np.ndarray:
        start = self.pos
        words = self._line()
        if words[:1] == ["OFFSETS"]:  # version 5.1: offsets then connectivity
            sizes = np.diff(self._values(count, words[1]))
            words = self._line()
            if words[:1] != ["CONNECTIVITY"]:
                raise ValueError("POLYGONS: OFFSETS must be followed by CONNECTIVITY")
            connectivity = self._values(size, words[1])
            triangles = bool(np.all(sizes == 3))
        else:  # up to 4.2: each cell as its vertex count then its vertices
            self.pos = start
            cells = self._values(size, "int")
            triangles = size == 4 * count and bool(np.all(cells[0::4] == 3))
            connectivity = cells.reshape(-1, 4)[:, 1:] if triangles else cells
        if not triangles:
            raise MeshError(f"{name}: polygons with other than 3 vertices; {_ONLY_TRIANGLES}")
        return connectivity.reshape(-1, 3).astype(np.int64)


def _nibabel_reading(name: str):
    """nibabel, or MeshError naming the surface file ``name`` and the ``pip install`` that adds it."""
    try:
        return _nibabel(f"{name}: reading GIfTI/FreeSurfer surfaces")
    except CortexwarpError as e:
        raise MeshError(str(e)) from None


def _read_gifti(path: Path, name: str):
    _nibabel_reading(name)
    try:
        return read_gifti_surface(path)
    except ValueError as exc:
        raise MeshError(f"{name}: {one_line(exc)}") from None


def _read_freesurfer(path: Path, name: str):
    nibabel = _nibabel_reading(name)
    vertices, faces = nibabel.freesurfer.read_geometry(path)
    return vertices, faces


def vertex_means(values: np.ndarray, faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(V,) float64: each vertex's mean of the per-triangle ``values`` (T,) of its triangles."""
    faces = np.asarray(faces).reshape(-1)
    total = np.bincount(faces, weights=np.repeat(np.asarray(values, dtype=np.float64), 3), minlength=num_vertices)
    return total / np.maximum(np.bincount(faces, minlength=num_vertices), 1)


class FieldFiles:
    """A run folder's files for the field's tools (Freeview, Connectome Workbench): ``output.formats``
    ``"gifti"`` and ``"freesurfer"`` (layout in ``docs/outputs.md``).

    Coordinates and displacements are in the input file's units (divided by ``coordinate_scale``,
    the scene's ``mesh.scale``), so the surfaces overlay the input; curvatures are in the
    simulation's units (1/mm, 1/mm²).

    Args:
        out: the run folder.
        faces: (T, 3) int32 triangles.
        formats: the run's formats; ``"gifti"`` and ``"freesurfer"`` are written here.
        coordinate_scale: the factor the input's coordinates were multiplied by.
        triangle_fields: per-triangle parameters in use (T,), written per vertex as overlays
            (each vertex the mean of its triangles).
        structure: the surfaces' ``AnatomicalStructurePrimary`` (:func:`anatomical_structure`), or None.
    """

    def __init__(
        self, out: Path, faces: np.ndarray, *, formats, coordinate_scale: float = 1.0, triangle_fields=None, structure=None
    ):
        self.out = Path(out)
        self.faces = np.asarray(faces, dtype=np.int32)
        self.gifti = "gifti" in formats
        self.freesurfer = "freesurfer" in formats
        self.scale = float(coordinate_scale)
        self.triangle_fields = dict(triangle_fields or {})
        self.structure = structure
        self.initial: np.ndarray | None = None
        self.series: dict[str, list[np.ndarray]] = {}

    def vertex_fields(self, positions: np.ndarray, fields) -> dict[str, np.ndarray]:
        """The per-vertex overlays of a frame: its measures, ``displacement`` (distance from frame 0,
        input units) and each triangle field averaged to the vertices."""
        if self.initial is None:
            self.initial = np.array(positions, dtype=np.float64)
        out = {name: np.asarray(v, dtype=np.float32) for name, v in fields.items()}
        out["displacement"] = (np.linalg.norm(positions - self.initial, axis=1) / self.scale).astype(np.float32)
        for name, values in self.triangle_fields.items():
            out[name] = vertex_means(values, self.faces, len(positions)).astype(np.float32)
        return out

    def point_data(self, positions: np.ndarray) -> dict[str, np.ndarray]:
        """The point data a ``.vtu`` snapshot adds: ``displacement`` (V, 3) from frame 0 [mm] and each
        triangle field averaged to the vertices (V,)."""
        out = {name: vertex_means(values, self.faces, len(positions)).astype(np.float32) for name, values in self.triangle_fields.items()}
        out["displacement"] = (positions - self.initial).astype(np.float32)
        return out

    def snapshot(self, frame: int, positions: np.ndarray, fields) -> None:
        """``gifti/frame_NNNNN.surf.gii``, and the overlays kept for the time series."""
        overlays = self.vertex_fields(positions, fields)
        if not self.gifti:
            return
        (self.out / "gifti").mkdir(exist_ok=True)
        write_gifti_surface(
            self.out / f"gifti/frame_{frame:05d}.surf.gii", positions / self.scale, self.faces, structure=self.structure
        )
        for name, values in overlays.items():
            self.series.setdefault(name, []).append(values)

    def final(self, positions: np.ndarray, fields) -> None:
        """The last frame: ``final.surf.gii`` with ``final.<name>.shape.gii`` overlays and the snapshots'
        time series ``gifti/series.<name>.func.gii``; ``freesurfer/final`` with morph files ``freesurfer/final.<name>``."""
        overlays = self.vertex_fields(positions, fields)
        coordinates = positions / self.scale
        if self.gifti:
            write_gifti_surface(self.out / "final.surf.gii", coordinates, self.faces, structure=self.structure)
            for name, values in overlays.items():
                write_gifti_overlay(self.out / f"final.{name}.shape.gii", values, name=name)
            for name, rows in self.series.items():
                write_gifti_overlay(self.out / f"gifti/series.{name}.func.gii", np.stack(rows), name=name)
        if self.freesurfer:
            nibabel = _nibabel("writing FreeSurfer files")
            (self.out / "freesurfer").mkdir(exist_ok=True)
            nibabel.freesurfer.write_geometry(self.out / "freesurfer/final", coordinates.astype(np.float64), self.faces)
            for name, values in overlays.items():
                nibabel.freesurfer.write_morph_data(self.out / f"freesurfer/final.{name}", np.nan_to_num(values))
