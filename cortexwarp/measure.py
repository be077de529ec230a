"""Surface measures (docs/model.md, *Measures*): total area, mean |K|, mean |H|, gyrification index.

Per-vertex area, K and H are computed on the device
(:func:`cortexwarp.kernels.measures.vertex_curvature`); the area-weighted sums
are taken in float64 on the host, in a fixed order, and the convex hull
(for the gyrification index) by Qhull through SciPy.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels.measures import vertex_curvature

__all__ = ["MEASURE_NAMES", "measures"]

MEASURE_NAMES = (
    "area",
    "mean_abs_gaussian_curvature",
    "mean_abs_mean_curvature",
    "gyrification_index",
)
"""The per-frame scalar measures: total area [mm^2], area-weighted mean |K| [1/mm^2],
area-weighted mean |H| [1/mm], area / convex-hull area [1]."""


def convex_hull_area(points: np.ndarray) -> float:
    """Surface area of the convex hull of (N, 3) points [mm^2]; NaN if the points span no volume."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(points).area)
    except (QhullError, ValueError):
        return float("nan")


def _gyrification_index(area: float, positions: np.ndarray) -> float:
    """area / convex-hull area of ``positions`` [1] (NaN where the hull fails), without NumPy warnings."""
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        return area / convex_hull_area(positions)


def summarize(
    positions: np.ndarray,
    vertex_area: np.ndarray,
    gaussian_curvature: np.ndarray,
    mean_curvature: np.ndarray,
    *,
    per_vertex: bool,
    hull=None,
) -> dict:
    """The measure dictionary from per-vertex quantities (boundary vertices carry NaN curvature).

    A surface that has blown up to infinity gets NaN measures, without NumPy warnings.
    ``hull``: a :class:`concurrent.futures.Executor` to compute the gyrification index's convex
    hull in (the measures' largest cost, on the host); its value is then a Future of the float.
    """
    area = vertex_area.astype(np.float64)
    interior = np.isfinite(gaussian_curvature) & np.isfinite(mean_curvature)
    weight = area[interior]
    with np.errstate(invalid="ignore", over="ignore"):
        total = float(area.sum())
        result = {
            "area": total,
            "mean_abs_gaussian_curvature": float(np.abs(gaussian_curvature[interior].astype(np.float64)) @ weight / weight.sum()),
            "mean_abs_mean_curvature": float(np.abs(mean_curvature[interior].astype(np.float64)) @ weight / weight.sum()),
        }
    if hull is None:
        result["gyrification_index"] = _gyrification_index(total, positions)
    else:
        result["gyrification_index"] = hull.submit(_gyrification_index, total, positions)
    if per_vertex:
        result["gaussian_curvature"] = gaussian_curvature
        result["mean_curvature"] = mean_curvature
        result["vertex_area"] = vertex_area
    return result


def vertex_components(topology) -> np.ndarray:
    """(V,) int64 connected component of each vertex, numbered in the order of their lowest vertex."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    e, n = topology.edges, topology.num_vertices
    _, label = connected_components(csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)), directed=False)
    _, first = np.unique(label, return_index=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(np.argsort(first))] = np.arange(len(first))
    return rank[label]


class MeasureEvaluator:
    """Evaluates the measures of a :class:`~cortexwarp.model.Model` at given device positions.

    A mesh of several connected components also gets each component's measures, as
    ``component<c>_<name>`` for every name of :data:`MEASURE_NAMES` (component c: the c-th in
    the order of their lowest vertex index).
    """

    def __init__(self, model):
        self.model = model
        n, d = model.num_vertices, model.device
        self._area = wp.empty(n, dtype=wp.float32, device=d)
        self._k = wp.empty(n, dtype=wp.float32, device=d)
        self._h = wp.empty(n, dtype=wp.float32, device=d)
        labels = vertex_components(model.topology)
        self._components = [labels == c for c in range(int(labels.max()) + 1)] if n and labels.max() > 0 else []

    def __call__(self, x: wp.array, *, per_vertex: bool = False, hull=None) -> dict:
        m = self.model
        wp.launch(
            vertex_curvature,
            dim=m.num_vertices,
            inputs=[m.faces, m.vertex_triangle_start, m.vertex_triangles, m.boundary_vertex, x],
            outputs=[self._area, self._k, self._h],
            device=m.device,
        )
        # Copies: on the CPU numpy() is a view of device memory the next call overwrites.
        values = (x.numpy().astype(np.float64), self._area.numpy().copy(), self._k.numpy().copy(), self._h.numpy().copy())
        result = summarize(*values, per_vertex=per_vertex, hull=hull)
        for c, mine in enumerate(self._components):
            part = summarize(*(v[mine] for v in values), per_vertex=False, hull=hull)
            result.update({f"component{c}_{name}": value for name, value in part.items()})
        return result


def measures(vertices, faces=None, *, device: str | None = "cpu", per_vertex: bool = False) -> dict:
    """The measures of any triangle mesh, without a simulation.

    Args:
        vertices: (V, 3) positions [mm], or a :class:`~cortexwarp.TriangleMesh` (then no faces).
        faces: (T, 3) vertex indices, consistently oriented.
        device: Warp device to compute on ("cpu", "cuda", "cuda:N"; None: CUDA if present).
        per_vertex: also return "gaussian_curvature" and "mean_curvature" (V,) float32
            (NaN on boundary vertices) and "vertex_area" (V,) float32.

    Returns:
        A dict with the keys of :data:`MEASURE_NAMES` (floats), plus the per-vertex arrays on request.

    The mesh is validated as :class:`~cortexwarp.TriangleMesh` does: unreferenced vertices are
    dropped and a closed surface with inward normals is flipped first, so per-vertex arrays
    follow the validated mesh (pass a TriangleMesh to know its vertices exactly).
    """
    from .mesh import TriangleMesh
    from .model import Model
    from .device import resolve_device

    mesh = vertices if isinstance(vertices, TriangleMesh) else TriangleMesh(vertices, faces)
    device = resolve_device(device)
    model = Model(
        mesh.vertices,
        mesh.topology,
        elastic_stiffness=0.0,
        elastic_relaxation_time=float("inf"),
        bending_stiffness=0.0,
        bending_relaxation_time=float("inf"),
        growth_rate=0.0,
        carrying_capacity=1.0,
        density=1.0,
        damping=0.0,
        device=device,
    )
    x = wp.array(model.initial_vertices, dtype=wp.vec3, device=device)
    return MeasureEvaluator(model)(x, per_vertex=per_vertex)
