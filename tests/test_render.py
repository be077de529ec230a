"""The headless renderer: framing, shading, colours, camera presets, PNG files, devices."""

import struct
import zlib

import numpy as np
import pytest
import trimesh
import warp as wp

from cortexwarp.errors import CortexwarpError
from cortexwarp.render import AMBIENT, CAMERAS, NAN_COLOUR, PLAIN_COLOUR, Camera, colorbar, render, write_png

WHITE = np.array([255, 255, 255], dtype=np.uint8)


def _sphere(radii=(1.0, 1.0, 1.0), subdivisions=4):
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(sphere.vertices) * np.asarray(radii), np.asarray(sphere.faces)


def _foreground(image):
    return np.any(image != WHITE, axis=2)


def _pixel_centres(width, height, extent):
    """World offsets (right, up) of each pixel centre from the image centre, for an extent."""
    pixel = 2.0 * extent / min(width, height)
    right = ((np.arange(width) + 0.5) - width / 2.0) * pixel
    up = (height / 2.0 - (np.arange(height) + 0.5)) * pixel
    return np.meshgrid(right, up)


def test_sphere_covers_disc_of_expected_radius(device):
    vertices, faces = _sphere()
    image = render(vertices, faces, camera="frontal", width=200, height=160, extent=1.25, device=device)
    assert image.shape == (160, 200, 3) and image.dtype == np.uint8
    radius_px = 160 / (2.0 * 1.25)  # the shorter side spans 2 extents
    covered = _foreground(image).sum()
    assert covered == pytest.approx(np.pi * radius_px**2, rel=0.02)
    right, up = _pixel_centres(200, 160, 1.25)
    assert np.all(_foreground(image)[np.hypot(right, up) < 0.97])
    assert not np.any(_foreground(image)[np.hypot(right, up) > 1.01])


def test_default_framing_fits_the_mesh_and_fixed_extent_keeps_scale(device):
    vertices, faces = _sphere()
    small = render(vertices, faces, width=120, height=120, device=device)
    large = render(2.0 * vertices, faces, width=120, height=120, device=device)
    # Fitted: a sphere twice the size fills the same pixels (up to rounding at the rim).
    assert np.mean(_foreground(small) != _foreground(large)) < 0.002
    fixed_small = render(vertices, faces, width=120, height=120, extent=2.5, device=device)
    fixed_large = render(2.0 * vertices, faces, width=120, height=120, extent=2.5, device=device)
    assert _foreground(fixed_large).sum() / _foreground(fixed_small).sum() == pytest.approx(4.0, rel=0.03)
    # Framed around x = 0.5, the sphere sits 0.5 to the image's right (-x in the lateral view).
    shifted = render(vertices, faces, width=120, height=120, extent=2.5, center=(0.5, 0.0, 0.0), device=device)
    columns = np.nonzero(_foreground(shifted).any(axis=0))[0]
    reference = np.nonzero(_foreground(fixed_small).any(axis=0))[0]
    assert columns.mean() - reference.mean() == pytest.approx(0.5 / (5.0 / 120), abs=1.0)


def test_lambert_shading_of_a_sphere_follows_the_cosine(device):
    vertices, faces = _sphere()
    image = render(vertices, faces, camera="dorsal", width=160, height=160, extent=1.25, device=device)
    grey = image[..., 0].astype(float)
    assert np.all(image[..., 0] == image[..., 1]) and np.all(image[..., 1] == image[..., 2])
    right, up = _pixel_centres(160, 160, 1.25)
    rho = np.hypot(right, up)
    inside = rho < 0.9
    cosine = np.sqrt(1.0 - np.minimum(rho, 1.0) ** 2)
    expected = 255.0 * PLAIN_COLOUR[0] * (AMBIENT + (1.0 - AMBIENT) * cosine)
    assert np.abs(grey - expected)[inside].max() < 3.0
    centre = grey[79:81, 79:81]
    assert centre.min() == grey[_foreground(image)].max()
    assert grey[80, 80 + 60] < grey[80, 80 + 30] < grey[80, 80 + 5]


def _square_in_xz(num=9):
    """Flat square x, z in [-1, 1] in the plane y = 0 (facing the lateral camera), a num x num grid."""
    s = np.linspace(-1.0, 1.0, num)
    x, z = np.meshgrid(s, s, indexing="ij")
    vertices = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    index = np.arange(num * num).reshape(num, num)
    a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return vertices, faces


def test_values_interpolate_through_the_colour_table(device):
    # A flat square facing the camera has shade 1, so every pixel shows the table colour of
    # the value at its hit point; values = x are linear, hence exact there.
    vertices, faces = _square_in_xz()
    table = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]
    image = render(
        vertices, faces, vertices[:, 0], camera="lateral", width=100, height=100, extent=1.25,
        value_range=(-1.0, 1.0), cmap=table, device=device,
    )
    right, up = _pixel_centres(100, 100, 1.25)
    x = -right  # lateral view: the image's right is -x (the front is on the left)
    inside = (np.abs(right) < 0.98) & (np.abs(up) < 0.98)
    red = np.clip((x + 1.0) / 2.0, 0.0, 1.0)
    assert np.abs(image[..., 0].astype(float) - 255.0 * red)[inside].max() <= 1.0
    assert np.abs(image[..., 2].astype(float) - 255.0 * (1.0 - red))[inside].max() <= 1.0
    assert np.all(image[..., 1][inside] == 0)
    assert np.all(image[~((np.abs(right) < 1.01) & (np.abs(up) < 1.01))] == WHITE)


def test_coolwarm_gradient_has_the_right_sign_and_default_symmetric_range(device):
    vertices, faces = _sphere()
    values = vertices[:, 0]
    image = render(vertices, faces, values, camera="lateral", width=120, height=120, device=device).astype(int)
    fg = _foreground(image)
    left, right = fg.copy(), fg.copy()
    left[:, 55:] = False  # image left: x > 0 (front), high values
    right[:, :65] = False
    assert np.all(image[left][:, 0] > image[left][:, 2])
    assert np.all(image[right][:, 2] > image[right][:, 0])
    # The default range is +- the 98th percentile of |values|.
    half = np.percentile(np.abs(values), 98.0)
    explicit = render(
        vertices, faces, values, camera="lateral", width=120, height=120, value_range=(-half, half), device=device
    )
    assert np.array_equal(image, explicit)
    # The coolwarm ends and middle on a flat square (shade 1): blue, neutral grey, red.
    # An odd width puts the centre of column 50 on x = 0.
    square, square_faces = _square_in_xz()
    flat = render(square, square_faces, square[:, 0], width=101, height=101, extent=1.25,
                  value_range=(-0.5, 0.5), device=device).astype(int)
    assert np.abs(flat[50, 20] - [180, 4, 38]).max() <= 1  # x = 0.74 > high: clamped red end
    assert np.abs(flat[50, 80] - [59, 76, 192]).max() <= 1  # x = -0.74 < low: blue end
    assert np.abs(flat[30:70, 50] - 221).max() <= 1  # x = 0: the neutral middle


def test_nan_values_render_grey(device):
    vertices, faces = _sphere()
    values = np.where(vertices[:, 0] > 0.0, np.nan, vertices[:, 0])
    image = render(vertices, faces, values, camera="lateral", width=120, height=120, extent=1.25, device=device)
    plain = render(vertices, faces, None, camera="lateral", width=120, height=120, extent=1.25, device=device)
    right, _ = _pixel_centres(120, 120, 1.25)
    fg = _foreground(image)
    nan_side = fg & (-right > 0.1)
    value_side = fg & (-right < -0.3)
    # Grey: the NaN colour under the same shading as the plain surface.
    expected = plain[nan_side][:, 0] * (NAN_COLOUR[0] / PLAIN_COLOUR[0])
    assert np.all(image[nan_side][:, 0] == image[nan_side][:, 1]) and np.all(image[nan_side][:, 1] == image[nan_side][:, 2])
    assert np.abs(image[nan_side][:, 0] - expected).max() <= 1.0
    assert np.all(image[value_side][:, 2] > image[value_side][:, 0])
    all_nan = render(vertices, faces, np.full(len(vertices), np.nan), width=80, height=80, device=device)
    assert np.all(all_nan[..., 0] == all_nan[..., 1]) and np.all(all_nan[..., 1] == all_nan[..., 2])


@pytest.mark.parametrize(
    "camera, half_width, half_height",
    [("dorsal", 1.0, 2.0), ("lateral", 2.0, 0.5), ("frontal", 1.0, 0.5)],
)
def test_camera_presets_see_the_expected_ellipse(device, camera, half_width, half_height):
    # Ellipsoid long in x (front-back), then y (left-right), flat in z (up).
    vertices, faces = _sphere(radii=(2.0, 1.0, 0.5))
    image = render(vertices, faces, camera=camera, width=200, height=200, extent=2.5, device=device)
    fg = _foreground(image)
    pixel = 5.0 / 200
    rows, columns = np.nonzero(fg.any(axis=1))[0], np.nonzero(fg.any(axis=0))[0]
    assert (columns.max() - columns.min() + 1) * pixel / 2.0 == pytest.approx(half_width, abs=1.5 * pixel)
    assert (rows.max() - rows.min() + 1) * pixel / 2.0 == pytest.approx(half_height, abs=1.5 * pixel)
    assert fg.sum() * pixel**2 == pytest.approx(np.pi * half_width * half_height, rel=0.03)


def test_camera_orientations():
    # Lateral: from the left (+y) with the front (+x) on the image's left; dorsal: from above
    # with the front up and the left (+y) on the image's left; frontal: from the front.
    expected = {
        "lateral": ((0, -1, 0), (-1, 0, 0), (0, 0, 1)),
        "dorsal": ((0, 0, -1), (0, -1, 0), (1, 0, 0)),
        "frontal": ((-1, 0, 0), (0, 1, 0), (0, 0, 1)),
    }
    for name, (forward, right, up) in expected.items():
        basis = CAMERAS[name].basis()
        for got, want in zip(basis, (forward, right, up)):
            assert np.allclose(got, want)
    # An oblique custom camera: orthonormal basis, right = forward x up.
    forward, right, up = Camera(direction=(1.0, 1.0, -1.0), up=(0.0, 0.0, 1.0)).basis()
    assert np.allclose(np.stack([forward, right, up]) @ np.stack([forward, right, up]).T, np.eye(3))
    assert np.allclose(np.cross(forward, up), right) and up[2] > 0.0


def test_front_is_on_the_left_in_lateral_view(device):
    # A sphere with a small bump in front (+x): the lateral image is wider on its left.
    vertices, faces = _sphere(radii=(1.0, 1.0, 1.0))
    vertices = vertices.copy()
    vertices[vertices[:, 0] > 0.9, 0] += 0.5
    fg = _foreground(render(vertices, faces, width=200, height=200, extent=2.0, center=(0, 0, 0), device=device))
    columns = np.nonzero(fg.any(axis=0))[0]
    assert 100 - columns.min() > columns.max() - 100 + 10


def _read_png(path):
    """Decode an 8-bit RGB PNG with filter type 0 on every scanline (what write_png writes)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    position, chunks = 8, []
    while position < len(data):
        (length,) = struct.unpack(">I", data[position : position + 4])
        kind, body = data[position + 4 : position + 8], data[position + 8 : position + 8 + length]
        (crc,) = struct.unpack(">I", data[position + 8 + length : position + 12 + length])
        assert crc == zlib.crc32(kind + body)
        chunks.append((kind, body))
        position += 12 + length
    assert chunks[0][0] == b"IHDR" and chunks[-1] == (b"IEND", b"")
    width, height, depth, colour_type, _, _, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    assert (depth, colour_type, interlace) == (8, 2, 0)
    raw = zlib.decompress(b"".join(body for kind, body in chunks if kind == b"IDAT"))
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(height, 1 + 3 * width)
    assert np.all(rows[:, 0] == 0)
    return rows[:, 1:].reshape(height, width, 3)


def test_png_round_trip(tmp_path):
    image = np.random.default_rng(3).integers(0, 256, size=(37, 53, 3), dtype=np.uint8)
    path = tmp_path / "random.png"
    write_png(path, image)
    assert np.array_equal(_read_png(path), image)
    image_mpl = pytest.importorskip("matplotlib.image")
    decoded = image_mpl.imread(path)
    assert decoded.shape == (37, 53, 3)
    assert np.array_equal(np.round(decoded * 255.0).astype(np.uint8), image)


def test_write_png_rejects_bad_input(tmp_path):
    with pytest.raises(CortexwarpError, match="uint8"):
        write_png(tmp_path / "a.png", np.zeros((4, 4, 3)))
    with pytest.raises(CortexwarpError, match="cannot write"):
        write_png(tmp_path / "missing" / "a.png", np.zeros((4, 4, 3), dtype=np.uint8))


def test_render_rejects_bad_input():
    vertices, faces = _sphere(subdivisions=1)
    with pytest.raises(CortexwarpError, match="camera.*valid: lateral, dorsal, frontal"):
        render(vertices, faces, camera="ventral")
    with pytest.raises(CortexwarpError, match=r"values.*\(42,\)"):
        render(vertices, faces, np.zeros(5))
    with pytest.raises(CortexwarpError, match="value_range"):
        render(vertices, faces, np.zeros(len(vertices)), value_range=(1.0, 1.0))
    with pytest.raises(CortexwarpError, match="faces.*indices"):
        render(vertices, faces + 1)
    with pytest.raises(CortexwarpError, match="cmap"):
        render(vertices, faces, cmap="jet")
    with pytest.raises(CortexwarpError, match="width"):
        render(vertices, faces, width=0)


def test_colorbar_runs_from_high_at_the_top_to_low():
    bar = colorbar(width=6, height=65).astype(int)
    assert bar.shape == (65, 6, 3)
    assert np.all(bar == bar[:, :1])
    assert np.abs(bar[0, 0] - [180, 4, 38]).max() <= 1 and np.abs(bar[-1, 0] - [59, 76, 192]).max() <= 1
    assert np.ptp(bar[32, 0]) <= 1 and bar[32, 0, 0] > 215
    linear = colorbar(cmap=[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], width=2, height=256)
    assert np.array_equal(linear[:, 0, 0], np.arange(255, -1, -1))


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
def test_cpu_and_cuda_images_agree():
    import cortexwarp as cw
    from cortexwarp import measures

    mesh = cw.make_phantom(subdivisions=4)
    values = measures(mesh.vertices, mesh.faces, per_vertex=True)["mean_curvature"]
    for camera in CAMERAS:
        cpu = render(mesh.vertices, mesh.faces, values, camera=camera, width=320, height=240, device="cpu")
        gpu = render(mesh.vertices, mesh.faces, values, camera=camera, width=320, height=240, device="cuda:0")
        differ = np.abs(cpu.astype(int) - gpu.astype(int)).max(axis=2)
        assert np.mean(differ > 0) < 0.001 and np.mean(differ > 1) < 0.001
