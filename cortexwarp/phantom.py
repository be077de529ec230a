"""The built-in phantom: a smooth, closed surface in millimetres, and the voxel masks around it.

Two shapes (:data:`PHANTOM_SHAPES`):

- ``"fetal"`` (the default): the cortical plate of a fetal brain at about 22-26
  gestational weeks, smooth (unfolded), with a flattened base, temporal poles, a
  shallow Sylvian depression on each side and a shallow interhemispheric groove
  along the top (``docs/phantom.md`` gives its sizes and their sources).
- ``"ellipsoid"``: an ellipsoid with a smooth low-frequency variation of its radius.

Axes: x front-back (front at +x), y left-right, z bottom-top. Both are a radial
map of an icosphere (every ray from the shape's centre meets the surface once),
so the surface is closed, genus 0 and free of self-intersections.

:func:`make_phantom_masks` gives the voxel image that goes with a phantom: its
skull (everything farther than ``skull_gap`` from the cortex) and the deep
tissues (lateral ventricles, basal ganglia, thalami), as a label image with an
affine, the same route an MRI segmentation takes through ``[skull] mask``.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from .errors import CortexwarpError
from .masks import save_mask

__all__ = ["MASK_LABELS", "PHANTOM_SHAPES", "SHAPE_DEFAULTS", "PhantomMasks", "make_phantom", "make_phantom_masks"]

#: The shapes of :func:`make_phantom`.
PHANTOM_SHAPES: tuple[str, ...] = ("fetal", "ellipsoid")

#: Per shape, the ``radii`` [mm] and ``amplitude`` [1] that :func:`make_phantom` uses when they are not given.
SHAPE_DEFAULTS = MappingProxyType(
    {
        "fetal": MappingProxyType({"radii": (36.5, 28.75, 23.75), "amplitude": 0.03}),
        "ellipsoid": MappingProxyType({"radii": (34.0, 27.0, 23.0), "amplitude": 0.06}),
    }
)

#: Label values of :attr:`PhantomMasks.labels` and what they mean.
MASK_LABELS = MappingProxyType({0: "free", 1: "skull", 2: "lateral ventricles", 3: "basal ganglia", 4: "thalami"})

#: Most voxels :func:`make_phantom_masks` makes (an image of 1 GB of labels).
_MAX_VOXELS = 10**9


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


# --------------------------------------------------------------------------- the shapes


@dataclass(frozen=True)
class _Variation:
    """The seed's smooth radial variation: a weighted mean of 8 plane waves over the unit sphere."""

    directions: np.ndarray  # (8, 3) unit vectors
    frequency: np.ndarray  # (8,) [rad per unit of u . direction]
    phase: np.ndarray  # (8,) [rad]
    weight: np.ndarray  # (8,) in [0.5, 1]

    @classmethod
    def of_seed(cls, seed: int) -> _Variation:
        rng = np.random.default_rng(seed)
        modes = 8
        directions = rng.normal(size=(modes, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        frequency = rng.uniform(1.0, 2.5, size=modes) * np.pi
        phase = rng.uniform(0.0, 2.0 * np.pi, size=modes)
        weight = rng.uniform(0.5, 1.0, size=modes)
        return cls(directions, frequency, phase, weight)

    def __call__(self, unit: np.ndarray) -> np.ndarray:
        """(N,) values in [-1, 1] at the (N, 3) unit directions."""
        return (self.weight * np.cos(unit @ self.directions.T * self.frequency + self.phase)).sum(axis=1) / self.weight.sum()


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


# The fetal profile is a radial function rho(u) on the unit sphere (a sphere
# reshaped by smooth factors), then stretched per axis so that its bounding box
# is [-1, 1]^3 (see _fetal_box), then by the radii. Constants of the factors,
# in the unit space before the stretch:
_BASE_HEIGHT = 0.88  # the base is a smoothed plane this far below the centre
_BASE_SHARPNESS = 6.0  # exponent of the smooth minimum of sphere and plane
_OCCIPITAL_NARROWING = 0.14  # the back of the brain is narrower than the front
_TEMPORAL_POLE = (0.50, 0.66, -0.56)  # direction of the right temporal pole (y mirrored for the left)
_TEMPORAL_HEIGHT = 0.13  # relative bulge of the pole
_TEMPORAL_WIDTH = 0.055  # angular width: exp(-(1 - u . pole) / width)
_SYLVIAN_CENTER = (0.12, 0.97, -0.10)  # centre of the right Sylvian depression
_SYLVIAN_ALONG = (-0.75, 0.0, 0.66)  # its long axis: from front-low to back-high
_SYLVIAN_DEPTH = 0.11  # relative depth
_SYLVIAN_LENGTH = 0.40  # Gaussian widths along and across the depression [unit-sphere lengths]
_SYLVIAN_WIDTH = 0.22
_MIDLINE_DEPTH = 0.06  # relative depth of the interhemispheric groove
_MIDLINE_WIDTH = 0.12  # its Gaussian half-width in u_y


def _sylvian_frames() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(centre, long axis, short axis) of the right and left Sylvian depressions, orthonormal."""
    frames = []
    for side in (1.0, -1.0):
        center = _unit(np.multiply(_SYLVIAN_CENTER, (1.0, side, 1.0)))
        along = np.asarray(_SYLVIAN_ALONG, dtype=np.float64)
        along = _unit(along - (along @ center) * center)
        frames.append((center, along, np.cross(center, along)))
    return frames


def _fetal_rho(unit: np.ndarray) -> np.ndarray:
    """(N,) radius of the fetal profile (before the per-axis stretch) along the (N, 3) unit directions."""
    ux, uy, uz = unit.T
    below = np.maximum(-uz, 0.0) / _BASE_HEIGHT
    rho = (1.0 + below**_BASE_SHARPNESS) ** (-1.0 / _BASE_SHARPNESS)
    rho = rho * (1.0 - _OCCIPITAL_NARROWING * np.maximum(-ux, 0.0) ** 2 * uy**2)
    for side in (1.0, -1.0):
        pole = _unit(np.multiply(_TEMPORAL_POLE, (1.0, side, 1.0)))
        rho = rho * (1.0 + _TEMPORAL_HEIGHT * np.exp(-(1.0 - unit @ pole) / _TEMPORAL_WIDTH))
    for center, along, across in _sylvian_frames():
        facing = np.maximum(unit @ center, 0.0) ** 2
        a, b = unit @ along / _SYLVIAN_LENGTH, unit @ across / _SYLVIAN_WIDTH
        rho = rho * (1.0 - _SYLVIAN_DEPTH * facing * np.exp(-(a * a) - (b * b)))
    top = np.clip((uz + 0.35) / 0.7, 0.0, 1.0)
    top = top * top * (3.0 - 2.0 * top)  # smoothstep: the groove fades out toward the base
    return rho * (1.0 - _MIDLINE_DEPTH * top * np.exp(-((uy / _MIDLINE_WIDTH) ** 2)))


@functools.lru_cache(maxsize=1)
def _fetal_box() -> tuple[np.ndarray, np.ndarray]:
    """(scale, offset), each (3,): ``scale * rho(u) u + offset`` has the bounding box [-1, 1]^3.

    Measured on a fixed latitude-longitude grid of directions (0.125 degree spacing
    near the extremes after a 1 degree search), so the box is exact to about 1e-5.
    """
    lo, hi = np.empty(3), np.empty(3)
    coarse = _lat_long(np.radians(np.arange(-90.0, 90.01, 1.0)), np.radians(np.arange(-180.0, 180.0, 1.0)))
    points = _fetal_rho(coarse)[:, None] * coarse
    for axis in range(3):
        for sign, out in ((1.0, hi), (-1.0, lo)):
            best = coarse[np.argmax(sign * points[:, axis])]
            lat0, lon0 = np.arcsin(np.clip(best[2], -1, 1)), np.arctan2(best[1], best[0])
            step = np.radians(np.arange(-1.5, 1.5001, 0.0625))
            fine = _lat_long(np.clip(lat0 + step, -np.pi / 2, np.pi / 2), lon0 + step)
            out[axis] = sign * np.max(sign * _fetal_rho(fine) * fine[:, axis])
    scale = 2.0 / (hi - lo)
    return scale, -(hi + lo) / (hi - lo)


def _lat_long(latitudes: np.ndarray, longitudes: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors of every latitude/longitude pair [rad]."""
    lat, lon = np.meshgrid(latitudes, longitudes, indexing="ij")
    lat, lon = lat.ravel(), lon.ravel()
    return np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=1)


@dataclass(frozen=True)
class _Shape:
    """A star-shaped surface: ``point(u) = radii * (scale * rho(u) u + offset)`` for unit u."""

    rho: object  # callable (N, 3) unit -> (N,)
    scale: np.ndarray  # (3,)
    offset: np.ndarray  # (3,)
    radii: np.ndarray  # (3,) [mm]

    def points(self, unit: np.ndarray) -> np.ndarray:
        """(N, 3) surface points [mm] along the (N, 3) unit directions."""
        return self.radii * (self.scale * (self.rho(unit)[:, None] * unit) + self.offset)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the point [mm] lies strictly inside the surface."""
        w = (points / self.radii - self.offset) / self.scale
        length = np.linalg.norm(w, axis=1)
        unit = w / np.maximum(length, 1e-300)[:, None]
        return length < self.rho(unit)


def _resolved(shape: str, radii, amplitude) -> tuple[np.ndarray, float]:
    if shape not in PHANTOM_SHAPES:
        raise CortexwarpError(f"phantom shape must be one of {', '.join(repr(s) for s in PHANTOM_SHAPES)}, got {shape!r}")
    defaults = SHAPE_DEFAULTS[shape]
    radii = np.asarray(defaults["radii"] if radii is None else radii, dtype=np.float64)
    amplitude = float(defaults["amplitude"] if amplitude is None else amplitude)
    if radii.shape != (3,) or not np.all(np.isfinite(radii) & (radii > 0)):
        raise CortexwarpError(f"phantom radii must be 3 finite numbers > 0 [mm], got {np.asarray(radii).tolist()}")
    if not (0.0 <= amplitude <= 0.3):
        raise CortexwarpError(f"phantom amplitude must be in [0, 0.3], got {amplitude!r}")
    return radii, amplitude


def _shape(shape: str, radii: np.ndarray, amplitude: float, seed: int) -> _Shape:
    variation = _Variation.of_seed(seed)
    if shape == "ellipsoid":
        return _Shape(lambda u: 1.0 + amplitude * variation(u), np.ones(3), np.zeros(3), radii)
    scale, offset = _fetal_box()
    return _Shape(lambda u: _fetal_rho(u) * (1.0 + amplitude * variation(u)), scale, offset, radii)


def make_phantom(
    *,
    subdivisions: int = 5,
    shape: str = "fetal",
    radii: tuple[float, float, float] | None = None,
    amplitude: float | None = None,
    seed: int = 0,
):
    """The phantom surface, a :class:`~cortexwarp.TriangleMesh` in millimetres.

    Args:
        subdivisions: icosphere subdivision level; the mesh has ``20 * 4**subdivisions``
            triangles (5: 20,480, the default and about the paper's 21,136; 7: 327,680; 8: 1,310,720).
        shape: ``"fetal"``, the cortical plate of a fetal brain at about 22-26 gestational
            weeks (``docs/phantom.md``), or ``"ellipsoid"``.
        radii: (3,) [mm]. Fetal: half the length (front-back), width (left-right) and height
            (bottom-top) of the shape, whose bounding box at ``amplitude = 0`` is
            [-radii, radii]; default (36.5, 28.75, 23.75), 73 x 57.5 x 47.5 mm.
            Ellipsoid: its semi-axes; default (34, 27, 23).
        amplitude: relative size [1] of the seed's smooth radial variation, in [0, 0.3];
            0 gives the plain shape. Default: 0.03 (fetal), 0.06 (ellipsoid).
        seed: seed of that variation; equal arguments give identical meshes.

    Both shapes map the vertices of a unit icosphere radially, so the mesh is closed,
    genus 0 and does not intersect itself. ``shape="ellipsoid"`` gives the same
    vertices and faces as this function did before it had the fetal shape.
    Vertices and faces are sorted along a space-filling curve so that neighbours
    sit close in memory, which keeps the simulator's gathers cache friendly.
    """
    from .mesh import TriangleMesh

    radii, amplitude = _resolved(shape, radii, amplitude)
    unit, faces = _icosphere(subdivisions)
    if shape == "ellipsoid":
        # This exact expression and order: the ellipsoid phantom is fixed bit for bit (tests hold its digests).
        vertices = unit * (1.0 + amplitude * _Variation.of_seed(seed)(unit))[:, None] * radii
    else:
        vertices = _shape(shape, radii, amplitude, seed).points(unit)

    order = _morton_order(vertices)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    vertices = vertices[order]
    faces = rank[faces]
    faces = faces[_morton_order(vertices[faces].mean(axis=1))]
    size = tuple(float(r) for r in radii)
    if shape == "ellipsoid":
        name = f"phantom(subdivisions={subdivisions}, radii={size}, amplitude={amplitude}, seed={seed})"
    else:
        name = f"phantom(shape={shape!r}, subdivisions={subdivisions}, radii={size}, amplitude={amplitude}, seed={seed})"
    return TriangleMesh(vertices, faces, name=name)


# --------------------------------------------------------------------------- the masks

# Deep tissues of the fetal phantom at its default size [mm], in the phantom's axes;
# for other radii they are stretched with the shape (per axis, by radii / default radii).
# Lateral ventricles: a tube along a polyline (frontal horn, body, atrium, temporal horn),
# its radius varying linearly along each segment. Right side; the left is mirrored in y.
_VENTRICLE_PATH = np.array(
    [
        # x, y, z, tube radius
        [15.0, 5.5, 3.0, 2.0],  # tip of the frontal horn
        [6.0, 6.0, 6.0, 2.6],
        [-6.0, 7.0, 6.5, 2.6],  # body, above the thalamus
        [-15.0, 9.5, 3.5, 3.4],  # atrium
        [-16.0, 12.5, -3.0, 2.6],
        [-9.0, 14.0, -7.0, 1.8],  # temporal horn, running down and forward
    ]
)
# Basal ganglia (caudate head and lentiform nucleus as one ellipsoid) and thalami:
# (centre x, y, z), (semi-axes); right side, the left mirrored in y.
_BASAL_GANGLIA = ((5.0, 12.0, -1.0), (8.5, 3.6, 6.5))
_THALAMUS = ((-5.0, 5.5, -2.5), (8.0, 4.2, 4.5))


def _in_ellipsoid(points: np.ndarray, center, radii) -> np.ndarray:
    return np.sum(((points - np.asarray(center)) / np.asarray(radii)) ** 2, axis=1) < 1.0


def _in_tube(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """(N,) bool: within the varying radius of the polyline ``path`` (M, 4): x, y, z, radius."""
    inside = np.zeros(len(points), dtype=bool)
    for (a, ra), (b, rb) in zip(((p[:3], p[3]) for p in path[:-1]), ((p[:3], p[3]) for p in path[1:])):
        d = b - a
        s = np.clip((points - a) @ d / (d @ d), 0.0, 1.0)
        distance = np.linalg.norm(points - (a + s[:, None] * d), axis=1)
        inside |= distance < ra + s * (rb - ra)
    return inside


def _deep_labels(points: np.ndarray, stretch: np.ndarray) -> np.ndarray:
    """(N,) uint8 label of each point [mm] (0 where none): ventricles over thalami over basal ganglia."""
    p = points / stretch  # into the default-size frame
    labels = np.zeros(len(points), dtype=np.uint8)
    for side in (1.0, -1.0):
        q = p * np.array([1.0, side, 1.0])  # the left side mirrored onto the right
        labels[_in_ellipsoid(q, *_BASAL_GANGLIA)] = 3
        labels[_in_ellipsoid(q, *_THALAMUS)] = 4
        labels[_in_tube(q, _VENTRICLE_PATH)] = 2
    return labels


@dataclass(frozen=True, eq=False)
class PhantomMasks:
    """The voxel segmentation around a phantom: skull and deep tissues.

    Attributes:
        labels: (I, J, K) uint8, read-only: the label of each voxel, one of
            :data:`MASK_LABELS` (0 free, 1 skull and everything outside the skull's inner
            boundary, 2 lateral ventricles, 3 basal ganglia, 4 thalami).
        affine: (4, 4) float64, read-only: voxel index (i, j, k, 1) -> world [mm]
            (diagonal: axis-aligned cubic voxels).
        voxel: edge of a voxel [mm].
        skull_gap: distance from the cortex to the skull's inner boundary [mm].

    Every label but 0 is forbidden space for ``[skull] mask`` (give no ``labels``).
    """

    labels: np.ndarray
    affine: np.ndarray
    voxel: float
    skull_gap: float

    def save(self, path: str | os.PathLike) -> None:
        """Write the masks as a file that ``[skull] mask`` reads, by its name: ``.npz`` or
        ``.nii`` / ``.nii.gz`` (:func:`cortexwarp.masks.save_mask`)."""
        save_mask(path, self.labels, self.affine)


def make_phantom_masks(
    *,
    shape: str = "fetal",
    radii: tuple[float, float, float] | None = None,
    amplitude: float | None = None,
    seed: int = 0,
    voxel: float = 1.0,
    skull_gap: float = 3.0,
    padding: float = 2.0,
) -> PhantomMasks:
    """The skull and deep tissues of the phantom of these shape arguments, as a label image.

    Args:
        shape, radii, amplitude, seed: the phantom, as for :func:`make_phantom`
            (the masks hold for any ``subdivisions``: every vertex of the phantom lies on
            the same smooth surface).
        voxel: edge of the cubic voxels [mm], > 0 and at most ``skull_gap``.
        skull_gap: the skull's inner boundary lies this far outside the cortex [mm]:
            a voxel is skull (label 1) when its centre is outside the cortex and farther
            than ``skull_gap`` from it (an outward offset of the surface, not a scaled
            copy). So every vertex is at least ``skull_gap`` from the centre of any skull
            voxel, and the free space around the cortex is ``skull_gap`` give or take
            half a voxel.
        padding: skull voxels beyond the inner boundary on every side of the image [mm], >= 0.

    The deep tissues (labels 2 to 4) sit where they do in a fetal brain, scaled with
    ``radii``; at the default size each is at least 8 mm inside the cortex.
    Voxel centres lie on multiples of ``voxel``. Raises CortexwarpError for bad arguments.
    """
    from scipy.spatial import cKDTree

    radii, amplitude = _resolved(shape, radii, amplitude)
    for name, value, ok, valid in (
        ("voxel", voxel, np.isfinite(voxel) and voxel > 0, "> 0"),
        ("skull_gap", skull_gap, np.isfinite(skull_gap) and skull_gap > 0, "> 0"),
        ("padding", padding, np.isfinite(padding) and padding >= 0, ">= 0"),
    ):
        if not ok:
            raise CortexwarpError(f"phantom masks: {name} must be a finite number {valid} [mm], got {value!r}")
    voxel, skull_gap, padding = float(voxel), float(skull_gap), float(padding)
    if voxel > skull_gap:
        raise CortexwarpError(
            f"phantom masks: voxel ({voxel:g} mm) must be at most skull_gap ({skull_gap:g} mm), "
            "so that every vertex of the cortex lies in a free voxel"
        )
    reach = skull_gap + padding + voxel
    estimate = float(np.prod(2.0 * (radii * (1.0 + amplitude) + reach) / voxel))
    if estimate > _MAX_VOXELS:
        raise CortexwarpError(
            f"phantom masks: about {estimate:,.0f} voxels of {voxel:g} mm is more than {_MAX_VOXELS:,}; give a larger voxel"
        )
    surface = _shape(shape, radii, amplitude, seed)
    # Samples of the smooth surface: the vertices of a fine phantom, edges at most about a third
    # of the gap or of a voxel.
    target = min(voxel, skull_gap) / 3.0
    level = int(np.clip(np.ceil(np.log2(0.8 * radii.max() / target)), 4, 8))
    unit, sample_faces = _icosphere(level)
    samples = surface.points(unit)
    corners = samples[sample_faces]
    edge = float(np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max())
    lo = np.floor((samples.min(axis=0) - reach) / voxel).astype(np.int64)
    hi = np.ceil((samples.max(axis=0) + reach) / voxel).astype(np.int64)
    shape_ijk = tuple(int(n) for n in hi - lo + 1)
    affine = np.diag([voxel, voxel, voxel, 1.0])
    affine[:3, 3] = lo * voxel
    axes = [lo[a] * voxel + voxel * np.arange(shape_ijk[a]) for a in range(3)]
    labels = np.ones(shape_ijk, dtype=np.uint8)
    # Every point of the surface is within h = edge / sqrt(3) of a sample, so the distance to the
    # nearest sample exceeds the distance to the surface by about h^2 / (2 d) at distance d (more
    # where the surface curves away). The skull starts twice that much farther out, so that it
    # keeps its gap from the smooth surface and not only from the samples.
    threshold = skull_gap + edge**2 / (3.0 * skull_gap)
    tree = cKDTree(samples)
    for i, x in enumerate(axes[0]):
        grid = np.stack(np.meshgrid([x], axes[1], axes[2], indexing="ij"), axis=-1).reshape(-1, 3)
        free = surface.inside(grid)
        distance, _ = tree.query(grid[~free], distance_upper_bound=threshold)
        free[~free] = distance <= threshold
        deep = _deep_labels(grid, radii / np.asarray(SHAPE_DEFAULTS["fetal"]["radii"]))
        layer = np.where(free, 0, 1).astype(np.uint8)
        layer[deep > 0] = deep[deep > 0]
        labels[i] = layer.reshape(shape_ijk[1], shape_ijk[2])
    labels.flags.writeable = False
    affine.flags.writeable = False
    return PhantomMasks(labels, affine, voxel, skull_gap)
