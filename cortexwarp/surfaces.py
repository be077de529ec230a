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

:func:`write_surface` writes any format :meth:`cortexwarp.TriangleMesh.from_file`
reads, chosen by the file name.
"""

from __future__ import annotations

import gzip
import os
from pathlib import Path

import numpy as np

__all__ = [
    "FieldFiles",
    "anatomical_structure",
    "read_gifti_surface",
    "read_medit",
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

    from .errors import MeshError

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
