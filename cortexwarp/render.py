"""Headless pictures of a surface: an orthographic Warp ray caster over the surface's BVH.

:func:`render` gives an RGB image (a NumPy array) of a triangle surface seen from one
of the fixed :data:`CAMERAS`, Lambert shaded with a light at the eye and coloured by a
per-vertex value (mean curvature, say) through a diverging colour map;
:func:`write_png` stores it as a PNG file and :func:`colorbar` draws the matching
colour bar. Method, camera conventions and cost: ``docs/rendering.md``.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from .errors import CortexwarpError
from .kernels.render import cast_rays
from .mesh import vertex_normals

__all__ = ["CAMERAS", "Camera", "colorbar", "render", "write_png"]


@dataclass(frozen=True)
class Camera:
    """An orthographic view: where it looks and which way is up.

    Attributes:
        direction: (3,) view direction, from the eye into the scene (any length > 0).
        up: (3,) world direction that points up in the image; its part along
            ``direction`` is ignored (must not be parallel to ``direction``).

    The image's right-hand side is ``direction x up``.
    """

    direction: tuple[float, float, float]
    up: tuple[float, float, float]

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit (forward, right, up) vectors of the image, each (3,) float64."""
        forward = np.asarray(self.direction, dtype=np.float64)
        up = np.asarray(self.up, dtype=np.float64)
        if forward.shape != (3,) or up.shape != (3,) or not np.all(np.isfinite(forward) & np.isfinite(up)):
            raise CortexwarpError("camera: direction and up must be 3 finite numbers each")
        if not np.linalg.norm(forward) > 0.0:
            raise CortexwarpError("camera: direction must not be the zero vector")
        forward = forward / np.linalg.norm(forward)
        right = np.cross(forward, up)
        if not np.linalg.norm(right) > 1e-9 * max(np.linalg.norm(up), 1e-300):
            raise CortexwarpError("camera: up must not be zero or parallel to direction")
        right /= np.linalg.norm(right)
        return forward, right, np.cross(right, forward)


CAMERAS: dict[str, Camera] = {
    # World frame: x to the front, z up, right-handed, so +y is the brain's left.
    "lateral": Camera(direction=(0.0, -1.0, 0.0), up=(0.0, 0.0, 1.0)),  # from the left; front on the image's left
    "dorsal": Camera(direction=(0.0, 0.0, -1.0), up=(1.0, 0.0, 0.0)),  # from above; front up, left on the left
    "frontal": Camera(direction=(-1.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)),  # from the front; left on the image's right
}
"""Fixed camera presets by name (world frame: x front, y left, z up; see ``docs/rendering.md``)."""

FRAME_MARGIN = 1.05
"""With ``extent=None`` the shorter image side spans this many bounding-sphere diameters."""

AMBIENT = 0.2
"""Share of a surface colour that does not depend on the light (the rest is Lambert)."""

PLAIN_COLOUR = (0.8, 0.8, 0.8)
"""Surface colour (RGB in [0, 1]) when no values are given."""

NAN_COLOUR = (0.5, 0.5, 0.5)
"""Colour (RGB in [0, 1]) of triangles with a NaN value at any corner."""


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1.0 / 2.4) - 0.055)


# sRGB primaries, D65 white.
_RGB_TO_XYZ = np.array(
    [[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750], [0.0193339, 0.1191920, 0.9503041]]
)
_WHITE = np.array([0.95047, 1.0, 1.08883])
_DELTA = 6.0 / 29.0


def _srgb_to_msh(rgb: np.ndarray) -> np.ndarray:
    """sRGB in [0, 1] -> CIELAB -> polar (M, s, h): magnitude, saturation angle, hue angle."""
    xyz = _RGB_TO_XYZ @ _srgb_to_linear(np.asarray(rgb, dtype=np.float64)) / _WHITE
    f = np.where(xyz > _DELTA**3, np.cbrt(xyz), xyz / (3.0 * _DELTA**2) + 4.0 / 29.0)
    lab = np.array([116.0 * f[1] - 16.0, 500.0 * (f[0] - f[1]), 200.0 * (f[1] - f[2])])
    m = np.linalg.norm(lab)
    return np.array([m, math.acos(lab[0] / m), math.atan2(lab[2], lab[1])])


def _msh_to_srgb(msh: np.ndarray) -> np.ndarray:
    """(N, 3) (M, s, h) -> (N, 3) sRGB in [0, 1]."""
    m, s, h = msh.T
    lab_l, a, b = m * np.cos(s), m * np.sin(s) * np.cos(h), m * np.sin(s) * np.sin(h)
    fy = (lab_l + 16.0) / 116.0
    f = np.stack([fy + a / 500.0, fy, fy - b / 200.0], axis=1)
    xyz = np.where(f > _DELTA, f**3, 3.0 * _DELTA**2 * (f - 4.0 / 29.0)) * _WHITE
    return _linear_to_srgb(xyz @ np.linalg.inv(_RGB_TO_XYZ).T)


def _diverging_table(low: tuple, high: tuple, entries: int = 257) -> np.ndarray:
    """(entries, 3) sRGB diverging map from ``low`` through a neutral white to ``high``.

    Moreland's construction (Diverging Color Maps for Scientific Visualization, 2009):
    each half is a straight line in the polar (M, s, h) form of CIELAB, from the end
    colour to an unsaturated middle of magnitude max(M_low, M_high, 88).
    """
    ends = [_srgb_to_msh(np.asarray(low)), _srgb_to_msh(np.asarray(high))]
    middle = np.array([max(ends[0][0], ends[1][0], 88.0), 0.0, 0.0])
    t = np.linspace(0.0, 1.0, entries)
    table = np.empty((entries, 3))
    for half, end in enumerate(ends):
        sel = t <= 0.5 if half == 0 else t > 0.5
        # Share of the end colour: 1 at the map's end, 0 at its middle.
        share = (1.0 - 2.0 * t[sel] if half == 0 else 2.0 * t[sel] - 1.0)[:, None]
        # An unsaturated middle has no hue: give it the end's hue, spun a little so the
        # lightness ramps evenly (Moreland's hue adjustment).
        spin = end[1] * math.sqrt(middle[0] ** 2 - end[0] ** 2) / (end[0] * math.sin(end[1]))
        mid = np.array([middle[0], 0.0, end[2] + (spin if end[2] > -math.pi / 3.0 else -spin)])
        table[sel] = _msh_to_srgb(share * end + (1.0 - share) * mid)
    return table


_COLOUR_MAPS = {"coolwarm": _diverging_table((0.230, 0.299, 0.754), (0.706, 0.016, 0.150))}


def _colour_table(cmap) -> np.ndarray:
    if isinstance(cmap, str):
        if cmap not in _COLOUR_MAPS:
            raise CortexwarpError(f"cmap: unknown colour map {cmap!r}; valid: {', '.join(_COLOUR_MAPS)} or an (N, 3) RGB table")
        return _COLOUR_MAPS[cmap]
    table = np.asarray(cmap, dtype=np.float64)
    if table.ndim != 2 or table.shape[1] != 3 or len(table) < 2 or not np.all((table >= 0.0) & (table <= 1.0)):
        raise CortexwarpError(f"cmap: a colour table must be (N >= 2, 3) RGB values in [0, 1], got shape {table.shape}")
    return table


def _value_range(values: np.ndarray, value_range) -> tuple[float, float]:
    if value_range is not None:
        low, high = (float(v) for v in value_range)
        if not (math.isfinite(low) and math.isfinite(high) and high > low):
            raise CortexwarpError(f"value_range: must be (low, high) finite with high > low, got {value_range!r}")
        return low, high
    magnitude = np.abs(values[np.isfinite(values)])
    half = float(np.percentile(magnitude, 98.0)) if magnitude.size else 0.0
    if not half > 0.0:
        half = float(magnitude.max()) if magnitude.size and magnitude.max() > 0.0 else 1.0
    return -half, half


def _rgb(name: str, colour) -> np.ndarray:
    rgb = np.asarray(colour, dtype=np.float64)
    if rgb.shape != (3,) or not np.all((rgb >= 0.0) & (rgb <= 1.0)):
        raise CortexwarpError(f"{name}: must be 3 RGB values in [0, 1], got {colour!r}")
    return rgb


def render(
    vertices,
    faces,
    values=None,
    *,
    camera: str | Camera = "lateral",
    width: int = 800,
    height: int = 600,
    extent: float | None = None,
    center=None,
    value_range: tuple[float, float] | None = None,
    cmap="coolwarm",
    background=(1.0, 1.0, 1.0),
    device: str | None = "cpu",
) -> np.ndarray:
    """An image of a triangle surface, coloured by a per-vertex value.

    Args:
        vertices: (V, 3) positions [any length unit, mm for the simulator].
        faces: (T, 3) vertex indices of the triangles (T >= 1).
        values: (V,) per-vertex values (e.g. mean curvature [1/mm]), interpolated across
            each triangle; a triangle with a NaN corner is drawn grey (:data:`NAN_COLOUR`).
            None: a plain light grey surface.
        camera: a name in :data:`CAMERAS` ("lateral", "dorsal", "frontal") or a :class:`Camera`.
        width, height: image size [pixels].
        extent: half the world length [vertex unit] that the shorter image side spans.
            None: fit this mesh, :data:`FRAME_MARGIN` times its bounding-sphere radius.
            Pass the same ``extent`` and ``center`` for every frame of a run so the frames line up.
        center: (3,) world point at the image centre. None: the centre of this mesh's
            bounding sphere (the middle of its axis-aligned bounding box).
        value_range: (low, high) values mapped to the two ends of the colour map (values
            beyond are clamped). None: symmetric, +- the 98th percentile of the finite |values|.
        cmap: "coolwarm" (diverging blue - white - red) or an (N, 3) table of RGB in [0, 1]
            from low to high.
        background: RGB in [0, 1] of pixels that see no surface.
        device: Warp device ("cpu", "cuda", "cuda:N"); None: CUDA if available, else the CPU.

    Returns:
        (height, width, 3) uint8 RGB image, row 0 at the top.

    The projection is orthographic; each pixel casts one ray (no anti-aliasing). The
    shading is two-sided Lambert with the light at the eye: ``AMBIENT + (1 - AMBIENT) |n . v|``
    with n the interpolated vertex normal and v the view direction.
    """
    from .device import resolve_device

    device = resolve_device(device)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0 or not np.all(np.isfinite(vertices)):
        raise CortexwarpError(f"vertices: must be a non-empty (V, 3) array of finite numbers, got shape {vertices.shape}")
    num_vertices = len(vertices)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or not np.issubdtype(faces.dtype, np.integer):
        raise CortexwarpError(f"faces: must be a non-empty (T, 3) integer array, got shape {faces.shape} of {faces.dtype}")
    if faces.min() < 0 or faces.max() >= num_vertices:
        raise CortexwarpError(f"faces: vertex indices must lie in [0, {num_vertices - 1}], found {faces.min()}..{faces.max()}")
    faces = faces.astype(np.int32)
    if values is None:
        values = np.zeros(num_vertices)
        use_values = 0
    else:
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (num_vertices,):
            raise CortexwarpError(f"values: must be one number per vertex, shape ({num_vertices},), got {values.shape}")
        use_values = 1
    low, high = _value_range(values, value_range)
    table = _colour_table(cmap)
    if isinstance(camera, str):
        if camera not in CAMERAS:
            raise CortexwarpError(f"camera: unknown preset {camera!r}; valid: {', '.join(CAMERAS)} or a Camera")
        camera = CAMERAS[camera]
    forward, right, up = camera.basis()
    for name, size in (("width", width), ("height", height)):
        if not isinstance(size, (int, np.integer)) or isinstance(size, bool) or size < 1:
            raise CortexwarpError(f"{name}: must be a positive whole number of pixels, got {size!r}")

    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    if center is None:
        center = 0.5 * (lo + hi)
    else:
        center = np.asarray(center, dtype=np.float64)
        if center.shape != (3,) or not np.all(np.isfinite(center)):
            raise CortexwarpError(f"center: must be 3 finite numbers, got {center!r}")
    if extent is None:
        extent = FRAME_MARGIN * float(np.linalg.norm(vertices - 0.5 * (lo + hi), axis=1).max())
        if not extent > 0.0:
            extent = 1.0
    elif not (math.isfinite(extent) and extent > 0.0):
        raise CortexwarpError(f"extent: must be a positive finite length, got {extent!r}")
    pixel = 2.0 * float(extent) / min(width, height)
    # Rays start on a plane behind every vertex and end in front of all of them.
    reach = float(np.linalg.norm(vertices - center, axis=1).max()) * 1.01 + pixel
    corner = center - forward * reach - right * (pixel * width / 2.0) + up * (pixel * height / 2.0)

    with wp.ScopedDevice(device):
        mesh = wp.Mesh(
            points=wp.array(vertices, dtype=wp.vec3),
            indices=wp.array(faces.reshape(-1), dtype=wp.int32),
        )
        image = wp.empty((height, width, 3), dtype=wp.uint8)
        wp.launch(
            cast_rays,
            dim=(height, width),
            inputs=[
                mesh.id,
                mesh.indices,
                wp.array(vertex_normals(vertices, faces), dtype=wp.vec3),
                wp.array(values, dtype=wp.float32),
                wp.vec3(*corner),
                wp.vec3(*(right * pixel)),
                wp.vec3(*(-up * pixel)),
                wp.vec3(*forward),
                2.0 * reach,
                wp.array(table, dtype=wp.vec3),
                low,
                high,
                use_values,
                wp.vec3(*PLAIN_COLOUR),
                wp.vec3(*NAN_COLOUR),
                wp.vec3(*_rgb("background", background)),
                AMBIENT,
            ],
            outputs=[image],
        )
        return image.numpy()


def colorbar(*, cmap="coolwarm", width: int = 20, height: int = 256) -> np.ndarray:
    """(height, width, 3) uint8 vertical colour bar: the map's high end at the top row, low at the bottom.

    Row r shows the colour :func:`render` gives the value
    ``low + (high - low) * (height - 1 - r) / (height - 1)`` of its ``value_range``.
    """
    table = _colour_table(cmap)
    if min(width, height) < 2:
        raise CortexwarpError(f"colorbar: width and height must be at least 2 pixels, got {width} x {height}")
    position = np.linspace(1.0, 0.0, height) * (len(table) - 1)
    lower = np.minimum(np.floor(position).astype(int), len(table) - 2)
    fraction = (position - lower)[:, None]
    rows = (1.0 - fraction) * table[lower] + fraction * table[lower + 1]
    bar = np.clip(rows * 255.0 + 0.5, 0.0, 255.0).astype(np.uint8)
    return np.repeat(bar[:, None, :], width, axis=1)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def write_png(path, image) -> None:
    """Write ``image``, a (height, width, 3) uint8 RGB array (row 0 at the top), as an 8-bit RGB PNG file."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
        raise CortexwarpError(f"{path}: image must be a (height, width, 3) uint8 array, got {image.shape} of {image.dtype}")
    height, width = image.shape[:2]
    # Every scanline starts with filter type 0 (none).
    scanlines = np.concatenate([np.zeros((height, 1), dtype=np.uint8), image.reshape(height, 3 * width)], axis=1)
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    data = (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(scanlines.tobytes(), 6))
        + _chunk(b"IEND", b"")
    )
    try:
        Path(path).write_bytes(data)
    except OSError as error:
        raise CortexwarpError(f"{path}: cannot write the PNG file: {error.strerror or error}") from None
