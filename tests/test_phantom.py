"""The phantom: the fetal shape's facts, its validity at every resolution, the ellipsoid kept
bit for bit, the skull and deep-tissue masks, and ``cortexwarp phantom``."""

import hashlib
import importlib.util
import json

import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp.errors import CortexwarpError
from cortexwarp.masks import load_mask
from cortexwarp.phantom import MASK_LABELS, SHAPE_DEFAULTS, make_phantom_masks
from cortexwarp.phantom_command import main as phantom_main
from cortexwarp.scene import Scene
from constraint_checks import intersecting_pairs, mask_violations, outside_closed_surface

RADII = np.array(SHAPE_DEFAULTS["fetal"]["radii"])  # half length, width, height [mm]

# Documented sizes of the default phantom (docs/phantom.md) [mm].
LENGTH, WIDTH, HEIGHT = (70.0, 75.0), (55.0, 60.0), (45.0, 50.0)
SKULL_GAP = 3.0
DEEP_CLEARANCE = 8.0  # each deep tissue is at least this far inside the cortex at the default size


def digest(mesh) -> str:
    data = np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes() + np.ascontiguousarray(mesh.faces, dtype="<i4").tobytes()
    return hashlib.sha256(data).hexdigest()


def ray_hits(mesh, origin, direction) -> np.ndarray:
    """Sorted distances along the ray at which it crosses the mesh (Moeller-Trumbore, every triangle)."""
    v, f = mesh.vertices, mesh.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    e1, e2 = b - a, c - a
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    inv = 1.0 / np.where(det == 0.0, np.inf, det)
    s = np.asarray(origin, dtype=np.float64) - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    w = q @ d * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    return np.sort(t[(det != 0.0) & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)])


def surface_point(mesh, origin, direction) -> np.ndarray:
    """Where the ray from ``origin`` (inside) leaves the closed mesh."""
    t = ray_hits(mesh, origin, direction)
    assert len(t) == 1, "a ray from inside a star-shaped surface crosses it once"
    d = np.asarray(direction, dtype=np.float64)
    return np.asarray(origin) + t[0] * d / np.linalg.norm(d)


def min_angle_degrees(vertices, faces) -> float:
    p = vertices[faces]
    worst = 180.0
    for k in range(3):
        a, b = p[:, (k + 1) % 3] - p[:, k], p[:, (k + 2) % 3] - p[:, k]
        cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        worst = min(worst, float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).min()))
    return worst


def volume_centroid(mesh) -> np.ndarray:
    """Centroid of the solid bounded by a closed outward mesh (signed tetrahedra from the origin)."""
    p = mesh.vertices[mesh.faces]
    volume = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])) / 6.0
    return (volume[:, None] * p.sum(axis=1) / 4.0).sum(axis=0) / volume.sum()


@pytest.fixture(scope="module")
def default_mesh():
    return cw.make_phantom()


@pytest.fixture(scope="module")
def default_masks():
    return make_phantom_masks()


# --------------------------------------------------------------------------- the fetal shape


def test_the_default_is_the_fetal_shape_of_documented_size(default_mesh):
    assert len(default_mesh.faces) == 20 * 4**5 == 20_480
    assert np.array_equal(default_mesh.vertices, cw.make_phantom(shape="fetal", radii=tuple(RADII), amplitude=0.03).vertices)
    for seed in range(4):
        mesh = default_mesh if seed == 0 else cw.make_phantom(subdivisions=4, seed=seed)
        length, width, height = np.ptp(mesh.vertices, axis=0)
        assert LENGTH[0] <= length <= LENGTH[1] and WIDTH[0] <= width <= WIDTH[1] and HEIGHT[0] <= height <= HEIGHT[1]
        assert length > width > height  # longer front to back than across, flatter than wide


def test_radii_are_half_the_bounding_box_and_scale_the_shape():
    plain = cw.make_phantom(subdivisions=6, amplitude=0.0)
    lo, hi = plain.vertices.min(axis=0), plain.vertices.max(axis=0)
    assert np.allclose(hi, RADII, rtol=2e-3) and np.allclose(lo, -RADII, rtol=2e-3)
    stretched = cw.make_phantom(subdivisions=3, radii=(2 * RADII[0], RADII[1], 0.5 * RADII[2]), amplitude=0.0)
    assert np.allclose(stretched.vertices, cw.make_phantom(subdivisions=3, amplitude=0.0).vertices * [2.0, 1.0, 0.5], atol=1e-12)


def test_the_base_is_flatter_than_the_top(default_mesh):
    v = default_mesh.vertices
    center = volume_centroid(default_mesh)
    assert center[2] - v[:, 2].min() < v[:, 2].max() - center[2] - 1.5
    # Over the middle of the footprint the base varies in height much less than the top.
    middle = (np.abs(v[:, 0]) < 0.5 * RADII[0]) & (np.abs(v[:, 1]) < 0.5 * RADII[1])
    base, top = v[middle & (v[:, 2] < center[2]), 2], v[middle & (v[:, 2] > center[2]), 2]
    assert np.ptp(base) < 0.7 * np.ptp(top)


def test_temporal_poles_bulge_low_lateral_and_forward():
    mesh = cw.make_phantom(subdivisions=5, amplitude=0.0)
    v = mesh.vertices
    # How far out each vertex lies relative to the ellipsoid with the same half extents.
    reach = np.sqrt(((v / RADII) ** 2).sum(axis=1))
    for side in (1.0, -1.0):
        pole = (v[:, 0] > 0.2 * RADII[0]) & (side * v[:, 1] > 0.5 * RADII[1]) & (v[:, 2] < -0.3 * RADII[2])
        others = ~pole & (side * v[:, 1] > 0)
        assert reach[pole].max() > reach[others].max() + 0.03
        tip = v[pole][np.argmax(reach[pole])]
        assert tip[0] > 0.3 * RADII[0] and side * tip[1] > 0.6 * RADII[1] and tip[2] < -0.5 * RADII[2]
    mirrored = v * [1.0, -1.0, 1.0]
    from scipy.spatial import cKDTree

    assert cKDTree(v).query(mirrored)[0].max() < 1e-9  # left and right are mirror images at amplitude 0


def test_a_shallow_sylvian_depression_on_each_side():
    mesh = cw.make_phantom(subdivisions=6, amplitude=0.0)
    for side in (1.0, -1.0):
        # Across the depression (running up and back above the temporal pole): lateral
        # surface positions along a line from front-high to back-low, through its centre.
        center = np.array([4.0, 0.0, -4.4])
        across = np.array([0.78, 0.0, 0.62])
        heights = []
        for offset in (-9.0, 0.0, 9.0):
            origin = center + offset * across
            heights.append(side * surface_point(mesh, origin, [0.0, side, 0.0])[1])
        rim = min(heights[0], heights[2])
        assert 0.5 < rim - heights[1] < 3.0  # lower than both rims, but shallow


def test_a_shallow_interhemispheric_groove(default_mesh):
    tops = {y: 100.0 - ray_hits(default_mesh, [0.0, y, 100.0], [0.0, 0.0, -1.0])[0] for y in (-5.0, 0.0, 5.0)}
    assert 0.3 < min(tops[-5.0], tops[5.0]) - tops[0.0] < 3.0


def test_seeds_are_deterministic_and_different():
    a, b = cw.make_phantom(subdivisions=3, seed=7), cw.make_phantom(subdivisions=3, seed=7)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    c = cw.make_phantom(subdivisions=3, seed=8)
    from scipy.spatial import cKDTree

    apart = cKDTree(c.vertices).query(a.vertices)[0].max()  # one-sided Hausdorff distance [mm]
    assert 0.2 < apart < 0.03 * np.linalg.norm(RADII)  # the seeds differ, by the small variation only
    plain = [cw.make_phantom(subdivisions=2, seed=s, amplitude=0.0).vertices for s in (1, 2)]
    assert np.array_equal(*plain)  # the seed drives the variation only


@pytest.mark.parametrize("subdivisions", range(1, 8))
def test_every_resolution_is_a_valid_closed_star_shaped_mesh(subdivisions):
    mesh = cw.make_phantom(subdivisions=subdivisions)
    v, f = mesh.vertices, mesh.faces
    assert isinstance(mesh, cw.TriangleMesh) and mesh.is_closed and not mesh.notes
    assert len(f) == 20 * 4**subdivisions and len(v) - len(mesh.topology.edges) + len(f) == 2  # genus 0
    assert min_angle_degrees(v, f) > 35.0
    # No folded triangle: each faces away from an interior point that sees the whole surface.
    center = volume_centroid(mesh)
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    radial = v[f].mean(axis=1) - center
    cos = np.einsum("ij,ij->i", normal, radial) / (np.linalg.norm(normal, axis=1) * np.linalg.norm(radial, axis=1))
    assert cos.min() > 0.5
    # Morton order: most consecutive vertices are about an edge apart.
    steps = np.linalg.norm(np.diff(v, axis=0), axis=1)
    edge = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2).mean()
    assert np.median(steps) < 2.0 * edge


@pytest.mark.parametrize("subdivisions", range(1, 5))
@pytest.mark.parametrize("shape", ["fetal", "ellipsoid"])
def test_no_self_intersection(subdivisions, shape):
    mesh = cw.make_phantom(subdivisions=subdivisions, shape=shape, seed=subdivisions)
    assert len(intersecting_pairs(mesh.vertices, mesh.faces)) == 0


# --------------------------------------------------------------------------- the ellipsoid, as before

# Computed with make_phantom before it had the fetal shape (SHA-256 of the little-endian
# float64 vertices followed by the int32 faces).
OLD_ELLIPSOID = [
    (dict(subdivisions=3), "3f6df648c817acdf90988e00ef029972dad59ee08652838da3b05ac3147ffe39",
     [-19.293112178579076, -13.939507063072826, -14.955370709948076]),
    (dict(subdivisions=2, radii=(5.0, 4.0, 3.0), amplitude=0.1, seed=3),
     "5ebd4b4d968e02133b73629e261abb4cf9c0e491e20a36878da864a9cf252aba",
     [-1.5244246731893518, -3.1927964861589384, -1.4799425607055932]),
    (dict(subdivisions=5), "f3818268e1af21f261c706c934176df2e583cfb0d04a0c0d993efe77780e932c",
     [-16.494487162399174, -13.66084135575634, -16.511007103654162]),
    (dict(subdivisions=1, amplitude=0.0, seed=7), "a2586d5b498217ee3d1f9048034fc08eea4019fffefa14a8ba760d2ca39d7fe6",
     [0.0, -14.194740027216607, -19.56496859209692]),
]


@pytest.mark.parametrize("arguments, sha256, first_vertex", OLD_ELLIPSOID)
def test_the_ellipsoid_is_the_old_phantom_bit_for_bit(arguments, sha256, first_vertex):
    mesh = cw.make_phantom(shape="ellipsoid", **arguments)
    assert mesh.vertices[0].tolist() == first_vertex
    assert digest(mesh) == sha256


def test_bad_shape_arguments_are_one_line_errors():
    for kwargs, words in [
        (dict(shape="sphere"), "phantom shape must be one of 'fetal', 'ellipsoid', got 'sphere'"),
        (dict(radii=(1.0, 0.0, 1.0)), "phantom radii must be 3 finite numbers > 0"),
        (dict(amplitude=0.5), "phantom amplitude must be in [0, 0.3], got 0.5"),
    ]:
        with pytest.raises(CortexwarpError) as info:
            cw.make_phantom(subdivisions=1, **kwargs)
        assert str(info.value).startswith(words) and "\n" not in str(info.value)


def test_the_scene_builds_either_shape():
    for shape in ("fetal", "ellipsoid"):
        options = {"shape": shape, "subdivisions": 2, "seed": 4}
        built = Scene(mesh={"phantom": options}).build_mesh()
        assert np.array_equal(built.vertices, cw.make_phantom(**options).vertices)
    with pytest.raises(cw.SceneError) as info:
        Scene(mesh={"phantom": {"shape": "sphere"}})
    assert info.value.problems == ['<scene>: mesh.phantom.shape: must be one of "fetal", "ellipsoid", got "sphere"']


# --------------------------------------------------------------------------- the masks


def voxel_centres(masks, label) -> np.ndarray:
    index = np.argwhere(masks.labels == label)
    return index @ masks.affine[:3, :3].T + masks.affine[:3, 3]


def test_the_masks_are_a_label_image_with_every_label(default_masks):
    m = default_masks
    assert m.labels.dtype == np.uint8 and m.labels.ndim == 3 and not m.labels.flags.writeable
    assert np.array_equal(m.affine[:3, :3], np.eye(3)) and np.array_equal(m.affine[3], [0.0, 0.0, 0.0, 1.0])
    assert np.all(np.round(m.affine[:3, 3]) == m.affine[:3, 3])  # voxel centres on whole millimetres
    assert set(np.unique(m.labels).tolist()) == set(MASK_LABELS) == {0, 1, 2, 3, 4}
    # Skull on every face of the image, so the free space is closed by the image itself.
    for axis in range(3):
        assert np.all(np.take(m.labels, 0, axis=axis) == 1) and np.all(np.take(m.labels, -1, axis=axis) == 1)


def test_the_default_phantom_lies_in_free_space_with_its_gaps(default_masks, default_mesh):
    m = default_masks
    from scipy.spatial import cKDTree

    v = default_mesh.vertices
    assert not np.any(mask_violations(v, m.labels, m.affine))
    tree = cKDTree(v)
    skull_distance = tree.query(voxel_centres(m, 1))[0]
    assert skull_distance.min() >= SKULL_GAP
    # An offset surface, not a scaled copy: the gap is about the same all around.
    nearest_skull = cKDTree(voxel_centres(m, 1)).query(v)[0]
    assert nearest_skull.min() >= SKULL_GAP and nearest_skull.max() <= SKULL_GAP + np.sqrt(3.0)
    for label in (2, 3, 4):
        assert tree.query(voxel_centres(m, label))[0].min() >= DEEP_CLEARANCE, MASK_LABELS[label]


def test_deep_tissues_sit_inside_the_cortex_where_they_belong(default_masks):
    m = default_masks
    coarse = cw.make_phantom(subdivisions=3)
    for label in (2, 3, 4):
        centres = voxel_centres(m, label)
        assert not np.any(outside_closed_surface(centres, coarse.vertices, coarse.faces)), MASK_LABELS[label]
        assert np.any(centres[:, 1] > 2) and np.any(centres[:, 1] < -2)  # both hemispheres
        assert not np.any(np.abs(centres[:, 1]) < 1.0)  # none crosses the midline
    ventricles, ganglia, thalami = (voxel_centres(m, label) for label in (2, 3, 4))
    assert np.ptp(ventricles[:, 0]) > 25.0  # elongated front to back
    assert np.median(np.abs(ganglia[:, 1])) > np.median(np.abs(thalami[:, 1]))  # basal ganglia lateral to the thalami
    below = thalami[:, 2].mean() < ventricles[np.abs(ventricles[:, 0] + 5) < 5, 2].mean()
    assert below  # the thalami lie under the bodies of the ventricles


def test_masks_hold_for_other_seeds_voxels_and_shapes():
    for kwargs in (dict(seed=5, voxel=1.5, skull_gap=4.0), dict(shape="ellipsoid", voxel=1.0, skull_gap=2.0)):
        m = make_phantom_masks(**kwargs)
        mesh = cw.make_phantom(subdivisions=4, **{k: v for k, v in kwargs.items() if k in ("seed", "shape")})
        assert not np.any(mask_violations(mesh.vertices, m.labels, m.affine))
        from scipy.spatial import cKDTree

        assert cKDTree(mesh.vertices).query(voxel_centres(m, 1))[0].min() >= kwargs["skull_gap"]
        assert np.allclose(np.diag(m.affine)[:3], kwargs["voxel"])


def test_mask_files_load_as_skull_masks(tmp_path, default_masks):
    m = default_masks
    m.save(tmp_path / "m.npz")
    loaded = load_mask(tmp_path / "m.npz")
    assert np.array_equal(loaded.forbidden, m.labels != 0) and np.array_equal(loaded.affine, m.affine)
    with np.load(tmp_path / "m.npz") as archive:
        assert archive["mask"].dtype == np.uint8 and np.array_equal(archive["mask"], m.labels)
    pytest.importorskip("nibabel")
    m.save(tmp_path / "m.nii.gz")
    ventricles = load_mask(tmp_path / "m.nii.gz", labels=[2])
    assert np.array_equal(ventricles.forbidden, m.labels == 2) and np.allclose(ventricles.affine, m.affine)


def test_bad_mask_arguments_are_one_line_errors(default_masks, tmp_path):
    for kwargs, words in [
        (dict(voxel=0.0), "phantom masks: voxel must be a finite number > 0 [mm], got 0.0"),
        (dict(voxel=2.0, skull_gap=1.0), "phantom masks: voxel (2 mm) must be at most skull_gap (1 mm)"),
        (dict(padding=-1.0), "phantom masks: padding must be a finite number >= 0 [mm], got -1.0"),
        (dict(voxel=0.01), "phantom masks: about 347,797,100,395 voxels of 0.01 mm is more than 1,000,000,000"),
    ]:
        with pytest.raises(CortexwarpError) as info:
            make_phantom_masks(**kwargs)
        assert str(info.value).startswith(words) and "\n" not in str(info.value)
    with pytest.raises(CortexwarpError, match=r"m\.h5: unknown mask file type; valid: \.npz, \.nii, \.nii\.gz"):
        default_masks.save(tmp_path / "m.h5")


# --------------------------------------------------------------------------- the command


def test_the_command_without_the_nifti_extra_writes_the_rest_and_says_so(tmp_path, capsys, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "nibabel" else real(name, *a))
    out = tmp_path / "phantom"
    assert phantom_main(["--out", str(out), "--subdivisions", "1"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[-1] == "masks.nii.gz: not written (needs the nifti extra: pip install 'cortexwarp[nifti]')"
    assert not (out / "masks.nii.gz").exists() and (out / "masks.npz").is_file() and (out / "scene.toml").is_file()


def test_the_command_writes_a_runnable_phantom(tmp_path, capsys, device):
    out = tmp_path / "phantom"
    assert phantom_main(["--out", str(out), "--subdivisions", "2", "--seed", "1"]) == 0
    printed = capsys.readouterr().out.splitlines()
    nifti = importlib.util.find_spec("nibabel") is not None  # the optional extra
    files = ["cortex.ply", "cortex.vtu", "masks.npz", *(["masks.nii.gz"] if nifti else []), "labels.json", "scene.toml"]
    skipped = [] if nifti else ["masks.nii.gz: not written (needs the nifti extra: pip install 'cortexwarp[nifti]')"]
    assert printed == [str(out / name) for name in files] + skipped
    assert all((out / name).is_file() for name in files)
    assert json.loads((out / "labels.json").read_text()) == {str(k): v for k, v in MASK_LABELS.items()}

    scene = cw.load_scene(out / "scene.toml")
    assert scene.mesh.source == out / "cortex.ply" and scene.skull.mask == out / "masks.npz"
    assert scene.skull.labels is None and scene.self_intersection.enabled
    reference = cw.make_phantom(subdivisions=2, seed=1)
    mesh = scene.build_mesh()
    assert np.array_equal(mesh.vertices, reference.vertices) and np.array_equal(mesh.faces, reference.faces)
    assert np.array_equal(cw.TriangleMesh.from_file(out / "cortex.vtu").vertices, reference.vertices)
    assert np.array_equal(load_mask(out / "masks.npz").forbidden, make_phantom_masks(seed=1).labels != 0)

    sim = cw.Simulation(scene, device=device)  # the initial mesh is valid under [skull] and [self_intersection]
    sim.step(2, check=True)
    measures = sim.measures()
    assert measures["skull_violations"] == 0 and measures["self_intersections"] == 0


def test_the_command_formats_and_quiet(tmp_path, capsys):
    out = tmp_path / "p"
    assert phantom_main(["--out", str(out), "--subdivisions", "1", "--format", "vtu,nifti", "--quiet", "--voxel", "2"]) == 0
    assert capsys.readouterr().out == ""
    assert sorted(p.name for p in out.iterdir()) == ["cortex.vtu", "labels.json", "masks.nii.gz", "scene.toml"]
    scene = cw.load_scene(out / "scene.toml")
    assert scene.mesh.source.name == "cortex.vtu" and scene.skull.mask.name == "masks.nii.gz"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--subdivisions", "10"], "phantom: --subdivisions: must be an integer in [0, 9], got 10"),
        (["--seed", "-1"], "phantom: --seed: must be an integer >= 0, got -1"),
        (["--voxel", "0"], "phantom: --voxel: must be a number > 0 [mm], got 0"),
        (["--skull-gap", "0.5"], "phantom: --skull-gap: must be a number >= --voxel (1 mm)"),
        (["--format", "ply,obj"], "phantom: --format: must be distinct values from ply, vtu, npz, nifti"),
        (["--format", "ply"], "phantom: --format: needs a surface (ply or vtu) and a mask (npz or nifti)"),
        (["--voxel", "fine"], "phantom: argument --voxel: invalid float value: 'fine'"),
        ([], None),
    ],
)
def test_command_errors_are_one_line_with_exit_status_2(tmp_path, capsys, argv, message):
    out = tmp_path / "never"
    args = argv if not argv else ["--out", str(out), *argv]
    assert phantom_main(args) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert captured.err.startswith("cortexwarp: error: " + (message or "phantom: the following arguments are required: --out"))
    assert not out.exists()


def test_command_reports_a_folder_it_cannot_write(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert phantom_main(["--out", str(blocker / "sub"), "--subdivisions", "0", "--voxel", "3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"cortexwarp: error: {blocker / 'sub'}: cannot write") and err.count("\n") == 1
