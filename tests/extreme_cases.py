"""Meshes and float64 checks shared by the stiff and extreme cases' tests and benchmark."""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

import cortexwarp as cw
from cortexwarp import stability

__all__ = ["strip_mesh", "energy_ratio", "max_strain", "exact_stable_dt"]


def strip_mesh(kind: str, *, cells: int = 20, rows: int = 4, length: float = 1.0, aspect: float = 100.0,
               radius: float = 1000.0) -> cw.TriangleMesh:
    """A strip of ``rows`` rows of triangles of aspect ratio ``aspect`` (longest edge over its altitude),
    ``cells`` of them long, bent along its length onto a cylinder of ``radius`` [mm].

    ``"needle"``: rectangles ``length`` by ``length / aspect`` cut along a diagonal (right triangles,
    shortest edge ``length / aspect``, smallest angle 0.57 degrees). ``"cap"``: a flattened triangular
    lattice, isosceles triangles of base ``length`` and height ``length / aspect`` (edges about
    ``length``, ``length / 2``, ``length / 2``; largest angle 177.7 degrees).
    """
    h = length / aspect
    faces = []
    if kind == "needle":
        u, v = np.meshgrid(np.arange(cells + 1) * length, np.arange(rows + 1) * h, indexing="ij")
        uv = np.column_stack([u.ravel(), v.ravel()])
        at = lambda i, j: i * (rows + 1) + j  # noqa: E731
        for i in range(cells):
            for j in range(rows):
                faces += [[at(i, j), at(i + 1, j), at(i + 1, j + 1)], [at(i, j), at(i + 1, j + 1), at(i, j + 1)]]
    elif kind == "cap":
        n = cells + 1
        uv = np.array([((i + 0.5 * (j % 2)) * length, j * h) for j in range(rows + 1) for i in range(n)])
        for j in range(rows):
            lo, hi = j * n, (j + 1) * n
            for i in range(cells):
                if j % 2 == 0:
                    faces += [[lo + i, lo + i + 1, hi + i], [lo + i + 1, hi + i + 1, hi + i]]
                else:
                    faces += [[lo + i, hi + i + 1, hi + i], [lo + i, lo + i + 1, hi + i + 1]]
    else:
        raise ValueError(kind)
    u, v = uv[:, 0], uv[:, 1]
    x = np.column_stack([radius * np.sin(u / radius), v, radius * (1.0 - np.cos(u / radius))])
    return cw.TriangleMesh(x, np.array(faces))


def energy_ratio(sim) -> float:
    return stability.energy(sim.model, sim.device_state)["total"] / stability.energy_floor(sim.model, sim.device_state)


def max_strain(sim) -> float:
    edges = sim.mesh.topology.edges
    x = sim.positions()
    lengths = np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1)
    return float(np.max(np.abs(lengths / sim.rest_lengths() - 1.0)))


def exact_stable_dt(sim) -> float:
    """2 / omega_max of the undamped explicit step linearised at the current state (float64).

    omega_max^2: the largest eigenvalue of M^-1 K, K the exact Hessian of the spring energy
    (per spring K_s [(l - L) / l^2 (I - n n^T) + L / l^2 n n^T], unprojected), M the lumped masses.
    """
    t = sim.mesh.topology
    x = sim.positions()
    V = len(x)
    rows, cols, vals = [], [], []

    def springs(pairs, rest, stiffness):
        d = x[pairs[:, 0]] - x[pairs[:, 1]]
        length = np.linalg.norm(d, axis=1)
        n = d / length[:, None]
        nn = n[:, :, None] * n[:, None, :]
        axial = (stiffness * rest / length**2)[:, None, None]
        transverse = (stiffness * (length - rest) / length**2)[:, None, None]
        block = transverse * (np.eye(3) - nn) + axial * nn
        for a, b, sign in ((0, 0, 1.0), (1, 1, 1.0), (0, 1, -1.0), (1, 0, -1.0)):
            i, j = pairs[:, a], pairs[:, b]
            r = (3 * i)[:, None, None] + np.arange(3)[None, :, None]
            c = (3 * j)[:, None, None] + np.arange(3)[None, None, :]
            rows.append(np.broadcast_to(r, block.shape).ravel())
            cols.append(np.broadcast_to(c, block.shape).ravel())
            vals.append((sign * block).ravel())

    model = sim.scene.model
    if model.elastic_stiffness:
        springs(t.edges, sim.rest_lengths(), model.elastic_stiffness)
    interior = t.flaps[:, 0] >= 0
    if model.bending_stiffness and interior.any():
        springs(t.flaps[interior], sim.bending_rest_lengths()[interior], model.bending_stiffness)
    stiffness = scipy.sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * V, 3 * V)
    )
    scale = scipy.sparse.diags(1.0 / np.sqrt(np.repeat(sim.masses(), 3)))
    a = scale @ stiffness @ scale
    a = 0.5 * (a + a.T)
    if 3 * V <= 600:
        omega2 = np.linalg.eigvalsh(a.toarray())[-1]
    else:
        omega2 = scipy.sparse.linalg.eigsh(a, k=1, which="LA", v0=np.ones(3 * V), tol=1e-10)[0][0]
    return 2.0 / math.sqrt(omega2)
