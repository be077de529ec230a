"""Triangle surfaces: reading them from files and validating them for simulation.

A :class:`TriangleMesh` is checked once, when it is made, and is then
immutable (its arrays are read-only), so its :attr:`TriangleMesh.topology`
always matches its faces. Every defect that would make the model
ill-defined raises :class:`~cortexwarp.errors.MeshError` with a one-line
message that starts with the mesh name (the file path); the two harmless
ones are repaired and recorded in :attr:`TriangleMesh.notes`:

- vertices that no triangle uses are dropped (faces renumbered);
- a closed surface with inward normals (negative signed volume) gets the
  winding of every triangle reversed.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import numpy as np

from .errors import MeshError, one_line
from .topology import Topology, build_topology

__all__ = ["TriangleMesh", "perturb_patch", "vertex_normals", "run_frame"]

logger = logging.getLogger("cortexwarp")

# A triangle is degenerate when its area is at most this fraction of the
# squared bounding-box diagonal.
_DEGENERATE_RTOL = 1e-12


class TriangleMesh:
    """A validated, consistently oriented manifold triangle surface.

    ``V`` is the number of vertices, ``T`` of triangles. Lengths are in the
    unit of the source (the built-in phantom uses millimetres).

    Attributes:
        vertices: (V, 3) float64, read-only: vertex positions.
        faces: (T, 3) int32, read-only: vertex indices of each triangle,
            counter-clockwise seen from outside on a closed surface.
        name: the file the surface was read from, or ``"<arrays>"``.
        notes: one sentence per repair made while validating (dropped
            unreferenced vertices, flipped inward normals); empty if none.
        topology: edges, flaps and incidence lists of :attr:`faces`.
    """

    def __init__(self, vertices, faces, *, name: str = "<arrays>"):
        """Validate ``vertices`` (V, 3) and ``faces`` (T, 3) and repair what is harmless.

        The inputs are copied, never modified. Raises :class:`MeshError` whose
        message starts with ``name``.
        """
        self.name = str(name)
        self.notes: list[str] = []
        v, f, used = _checked_arrays(vertices, faces, self.name)
        v, f, dropped = self._drop_unreferenced(v, f, used)
        diagonal = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
        _check_degenerate(v, f, diagonal, self.name)
        _check_duplicates(f, self.name)
        topology = _topology(f, len(v), self.name, dropped)
        inward, volumes = _inward_components(v, f, topology)
        if inward.any():
            f = f.copy()
            f[inward] = f[inward][:, [0, 2, 1]]
            topology = _topology(f, len(v), self.name, dropped)
            if inward.all():
                what = f"the closed surface had signed volume {volumes[0]:.6g} < 0; reversed the winding of all {len(f)} triangles"
            else:
                what = (
                    f"{len(volumes)} closed components had negative signed volume (first {volumes[0]:.6g}); "
                    f"reversed the winding of their {int(inward.sum())} triangles"
                )
            self._note(f"flipped inward-facing normals: {what}", logging.WARNING)
        self.topology: Topology = topology
        self.vertices = v
        self.faces = topology.faces  # (T, 3) int32, shared with the topology
        self.vertices.flags.writeable = False
        self.faces.flags.writeable = False
        self._diagonal = diagonal

    @classmethod
    def from_file(cls, path: str | os.PathLike, *, scale: float = 1.0) -> TriangleMesh:
        """Read and validate a triangle surface.

        Formats, chosen by file name: PLY, OBJ, OFF, STL (identical vertex
        copies merged exactly), VTK and VTU (triangle cells), and with the
        ``nifti`` extra GIfTI ``.gii`` or gzipped ``.gii.gz`` and FreeSurfer surfaces (``lh.pial``,
        ``rh.white``, ``*.pial``, ``*.white``, ``*.smoothwm``, ``*.orig``,
        ``*.sphere``, ``*.inflated``), and MEDIT ``.mesh`` (its triangles, or the boundary of
        its tetrahedra: :mod:`cortexwarp.surfaces`). Only triangles are accepted: a file
        with quads or other polygons is an error.

        Args:
            path: the surface file; it becomes :attr:`name`.
            scale: positive factor multiplying every coordinate (for example
                0.001 to turn micrometres into millimetres).
        """
        name = os.fspath(path)
        name = name if isinstance(name, str) else os.fsdecode(name)
        path = Path(name)
        if isinstance(scale, bool) or not isinstance(scale, (int, float, np.integer, np.floating)) or not (
            math.isfinite(scale) and scale > 0
        ):
            raise MeshError(f"{name}: scale must be a positive finite number, got {scale!r}")
        if not path.exists():
            raise MeshError(f"{name}: no such file")
        if not path.is_file():
            raise MeshError(f"{name}: not a file")
        from .surfaces import read_surface

        vertices, faces = read_surface(path, name)
        vertices = np.asarray(vertices, dtype=np.float64)
        if scale != 1:
            vertices = vertices * float(scale)
        return cls(vertices, faces, name=name)

    @property
    def num_vertices(self) -> int:
        """V, the number of vertices."""
        return len(self.vertices)

    @property
    def num_triangles(self) -> int:
        """T, the number of triangles."""
        return len(self.faces)

    @property
    def is_closed(self) -> bool:
        """Every edge lies in exactly two triangles."""
        return self.topology.is_closed

    @property
    def bounding_box_diagonal(self) -> float:
        """Length of the diagonal of the axis-aligned bounding box, in mesh length units."""
        return self._diagonal

    def __repr__(self) -> str:
        return f"TriangleMesh({self.name!r}, {self.num_vertices} vertices, {self.num_triangles} triangles)"

    def _note(self, note: str, level: int) -> None:
        self.notes.append(note)
        logger.log(level, "%s: %s", self.name, note)

    def _drop_unreferenced(
        self, v: np.ndarray, f: np.ndarray, used: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, int]:
        dropped = len(v) - int(np.count_nonzero(used))
        if dropped == 0:
            return v, f, 0
        first = ", ".join(str(i) for i in np.flatnonzero(~used)[:5])
        remap = np.cumsum(used) - 1
        self._note(
            f"dropped {dropped} unreferenced vertices (first: {first}{', ...' if dropped > 5 else ''}); "
            f"faces renumbered",
            logging.INFO,
        )
        return np.ascontiguousarray(v[used]), remap[f], dropped


def _fmt(indices) -> str:
    return "[" + ", ".join(str(int(i)) for i in indices) + "]"


def _checked_arrays(vertices, faces, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shapes, types, emptiness, index range, repeated and non-finite vertices.

    Returns float64 vertices, int64 faces and the (V,) mask of vertices some face uses.
    """
    try:
        v = np.array(vertices, order="C")
    except (ValueError, TypeError) as exc:
        raise MeshError(f"{name}: vertices must be a (V, 3) array of coordinates: {one_line(exc)}") from None
    try:
        f = np.asarray(faces)
    except (ValueError, TypeError) as exc:
        raise MeshError(f"{name}: faces must be a (T, 3) array of vertex indices: {one_line(exc)}") from None
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"{name}: vertices must be a (V, 3) array of coordinates, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        hint = "; only triangle meshes are supported" if f.ndim == 2 and f.shape[1] > 3 else ""
        raise MeshError(f"{name}: faces must be a (T, 3) array of vertex indices, got shape {f.shape}{hint}")
    if len(v) == 0:
        raise MeshError(f"{name}: the mesh has no vertices; a surface needs at least one triangle")
    if len(f) == 0:
        raise MeshError(
            f"{name}: the mesh has {len(v)} vertices but no triangles; a surface needs at least one triangle"
        )
    if v.dtype.kind not in "iuf":
        raise MeshError(f"{name}: vertices must be real numbers, got dtype {v.dtype}")
    if f.dtype.kind not in "iu":
        raise MeshError(f"{name}: faces must be integer vertex indices, got dtype {f.dtype}")
    if len(v) > np.iinfo(np.int32).max:
        raise MeshError(f"{name}: {len(v)} vertices is more than the {np.iinfo(np.int32).max} supported")
    v = v.astype(np.float64, copy=False)
    f = f.astype(np.int64)

    bad = np.flatnonzero(np.any((f < 0) | (f >= len(v)), axis=1))
    if len(bad):
        t = bad[0]
        raise MeshError(
            f"{name}: {len(bad)} face(s) use vertex indices out of range: first face {t} = {_fmt(f[t])}; "
            f"valid indices are 0..{len(v) - 1}"
        )
    bad = np.flatnonzero((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0]))
    if len(bad):
        t = bad[0]
        raise MeshError(
            f"{name}: {len(bad)} face(s) repeat a vertex: first face {t} = {_fmt(f[t])}; "
            f"a triangle needs three distinct vertices"
        )
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    bad = np.flatnonzero(used & ~np.all(np.isfinite(v), axis=1))
    if len(bad):
        i = bad[0]
        raise MeshError(
            f"{name}: {len(bad)} vertices have NaN or infinite coordinates: first vertex {i} = "
            f"{v[i].tolist()}; coordinates must be finite"
        )
    return v, f, used


def _check_degenerate(v: np.ndarray, f: np.ndarray, diagonal: float, name: str) -> None:
    p0 = v[f[:, 0]]
    doubled_area = np.linalg.norm(np.cross(v[f[:, 1]] - p0, v[f[:, 2]] - p0), axis=1)
    tolerance = _DEGENERATE_RTOL * diagonal**2
    bad = np.flatnonzero(0.5 * doubled_area <= tolerance)
    if len(bad):
        t = bad[0]
        raise MeshError(
            f"{name}: {len(bad)} degenerate (zero-area) triangle(s): first face {t} = {_fmt(f[t])} has area "
            f"{0.5 * doubled_area[t]:.3g}; areas must exceed {tolerance:.3g} "
            f"({_DEGENERATE_RTOL:g} x the squared bounding-box diagonal)"
        )


def _check_duplicates(f: np.ndarray, name: str) -> None:
    s = np.sort(f, axis=1)
    order = np.lexsort((s[:, 2], s[:, 1], s[:, 0]))
    s = s[order]
    same = np.all(s[1:] == s[:-1], axis=1)
    if not np.any(same):
        return
    later = np.maximum(order[1:], order[:-1])
    k = np.flatnonzero(same)[np.argmin(later[same])]
    a, b = sorted((int(order[k]), int(order[k + 1])))
    # Two triangles on the same vertices have the same orientation iff their
    # vertex orders have the same permutation parity.
    fa, fb = f[a], f[b]
    count = int(np.count_nonzero(same))
    if _parity(fa) == _parity(fb):
        what = f"duplicate triangles: faces {a} = {_fmt(fa)} and {b} = {_fmt(fb)} are the same triangle"
    else:
        what = (
            f"flap with p == q: faces {a} = {_fmt(fa)} and {b} = {_fmt(fb)} are folded onto each other "
            f"(same vertices, opposite orientation)"
        )
    raise MeshError(
        f"{name}: {what}; {count} triangle(s) repeat another's vertices (each triangle must appear once)"
    )


def _parity(face: np.ndarray) -> int:
    """0 for an even permutation of the sorted vertices (same winding), 1 for an odd one."""
    a, b, c = (int(x) for x in face)
    return ((a > b) + (a > c) + (b > c)) % 2


def _topology(f: np.ndarray, num_vertices: int, name: str, dropped: int) -> Topology:
    try:
        return build_topology(f, num_vertices)
    except MeshError as exc:
        where = f" (vertex indices after dropping {dropped} unreferenced vertices)" if dropped else ""
        raise MeshError(f"{name}: {exc}{where}") from None


def _inward_components(v: np.ndarray, f: np.ndarray, topology: Topology) -> tuple[np.ndarray, list[float]]:
    """(T,) bool: the triangles of closed connected components with negative signed volume,
    and those volumes; each component (two hemispheres in one file) is oriented on its own."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    e = topology.edges
    count, label = connected_components(csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v))), directed=False)
    triangle_label = label[f[:, 0]]
    open_label = np.unique(label[e[topology.edge_triangles[:, 1] < 0].reshape(-1)])
    inward = np.zeros(len(f), dtype=bool)
    volumes = []
    for c in np.setdiff1d(np.arange(count), open_label):
        mine = triangle_label == c
        volume = _signed_volume(v, f[mine])
        if mine.any() and volume < 0:
            inward |= mine
            volumes.append(volume)
    return inward, volumes


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Volume enclosed by a closed surface, positive for outward normals."""
    p = v - v.mean(axis=0)
    return float(np.einsum("ij,ij->", p[f[:, 0]], np.cross(p[f[:, 1]], p[f[:, 2]]))) / 6.0


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float64 area-weighted unit vertex normals (outward for an outward-oriented surface)."""
    p = vertices[faces]
    weighted = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    normals = np.zeros_like(vertices, dtype=np.float64)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], weighted)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0.0, length, 1.0)


def perturb_patch(mesh: TriangleMesh, *, center, radius: float, depth: float) -> TriangleMesh:
    """``mesh`` with a smooth patch pushed inward along the normal (the paper's third experiment).

    Each vertex at distance d < ``radius`` [length] from ``center`` moves by
    ``depth * (1 + cos(pi d / radius)) / 2`` against its area-weighted normal. Raises
    ValueError when no vertex lies within ``radius`` of ``center``.
    """
    x = mesh.vertices
    distance = np.linalg.norm(x - np.asarray(center, dtype=np.float64), axis=1)
    inside = distance < radius
    if not inside.any():
        raise ValueError(
            f"no vertex lies within radius {radius:g} of center {tuple(float(c) for c in center)}; "
            f"the nearest is {distance.min():.4g} away: give a point on the surface"
        )
    weight = np.where(inside, 0.5 * (1.0 + np.cos(np.pi * np.minimum(distance / radius, 1.0))), 0.0)
    moved = x - (depth * weight)[:, None] * vertex_normals(x, mesh.faces)
    out = TriangleMesh(moved, mesh.faces, name=f"{mesh.name} perturbed")
    out.notes = [*mesh.notes, f"a patch of radius {radius:g} at {tuple(float(c) for c in center)} pushed in by {depth:g}"]
    return out


FRAMES_COMMITTED = "frames_committed"
"""Root attribute of a run's ``frames.h5``: the frames committed, each one's datasets whole
and forced to the disk before the writer raised it (``docs/outputs.md``)."""


def frames_readable(h5) -> int:
    """Frames of a run's ``frames.h5`` (an open h5py File) a reader may use: those committed
    (:data:`FRAMES_COMMITTED`) that every dataset holds. A frame being written when the run
    was stopped, its datasets extended but not committed, is not counted. A file without the
    marker counts the frames every dataset holds."""
    lengths = [ds.shape[0] for group in ("frames", "measures") if group in h5 for ds in h5[group].values()]
    whole = min(lengths) if lengths else 0
    committed = h5.attrs.get(FRAMES_COMMITTED)
    return whole if committed is None else max(0, min(whole, int(committed)))


def run_frame(path: str | os.PathLike, frame: int | None = None, *, scale: float = 1.0) -> tuple[TriangleMesh, int]:
    """Frame ``frame`` (None: the last) of the run whose ``frames.h5`` is ``path``, as a
    :class:`TriangleMesh` (coordinates times ``scale``) named ``"<path> frame N"``, and N.

    Raises:
        MeshError: ``path`` is not a readable run ``frames.h5``, or has no frame ``frame``.
    """
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r", locking=False) as h5:
            count = frames_readable(h5)
            index = count - 1 if frame is None else int(frame)
            if not 0 <= index < count:
                raise MeshError(f"{path}: mesh.frame = {frame}: no such frame; valid: 0 to {count - 1}")
            vertices = np.asarray(h5["frames/positions"][index], dtype=np.float64) * float(scale)
            faces = np.asarray(h5["mesh/faces"][()])
    except (OSError, KeyError) as e:
        raise MeshError(f"{path}: not a readable run frames.h5 ({e})") from None
    return TriangleMesh(vertices, faces, name=f"{path} frame {index}"), index
