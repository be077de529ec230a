"""The built-in phantom: a smooth, closed, brain-like surface in millimetres."""

from __future__ import annotations

import numpy as np

__all__ = ["make_phantom"]


def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere with 20 * 4**subdivisions triangles, outward (counter-clockwise) faces."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(sphere.vertices, dtype=np.float64), np.asarray(sphere.faces, dtype=np.int64)


def _morton_order(points: np.ndarray) -> np.ndarray:
    """Order of points along a 3D Z-order curve (10 bits per axis), for memory locality."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-30) * 1023).astype(np.uint64)
    code = np.zeros(len(points), dtype=np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


def make_phantom(
    *,
    subdivisions: int = 5,
    radii: tuple[float, float, float] = (34.0, 27.0, 23.0),
    amplitude: float = 0.06,
    seed: int = 0,
):
    """An ellipsoid with smooth low-frequency shape variation, as a :class:`~cortexwarp.TriangleMesh`.

    Args:
        subdivisions: icosphere subdivision level; the mesh has ``20 * 4**subdivisions``
            triangles (5: 20,480, the default and about the paper's 21,136; 7: 327,680; 8: 1,310,720).
        radii: semi-axes front-back, left-right, bottom-top [mm].
        amplitude: relative size of the radial shape variation (0 gives the plain ellipsoid).
        seed: seed of the random shape variation; equal seeds give identical meshes.

    Vertices and faces are sorted along a space-filling curve so that neighbours
    sit close in memory, which keeps the simulator's gathers cache friendly.
    """
    from .mesh import TriangleMesh

    unit, faces = _icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    modes = 8
    directions = rng.normal(size=(modes, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    frequency = rng.uniform(1.0, 2.5, size=modes) * np.pi
    phase = rng.uniform(0.0, 2.0 * np.pi, size=modes)
    weight = rng.uniform(0.5, 1.0, size=modes)
    variation = (weight * np.cos(unit @ directions.T * frequency + phase)).sum(axis=1) / weight.sum()
    vertices = unit * (1.0 + amplitude * variation)[:, None] * np.asarray(radii, dtype=np.float64)

    order = _morton_order(vertices)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    vertices = vertices[order]
    faces = rank[faces]
    faces = faces[_morton_order(vertices[faces].mean(axis=1))]
    name = f"phantom(subdivisions={subdivisions}, radii={tuple(float(r) for r in radii)}, amplitude={amplitude}, seed={seed})"
    return TriangleMesh(vertices, faces, name=name)
