"""The figures: PNG files from real run folders, what each panel holds, and the errors."""

import shutil

import h5py
import numpy as np
import pytest

from matplotlib.image import imread  # noqa: E402

import cortexwarp as cw  # noqa: E402
from cortexwarp import figures  # noqa: E402
from cortexwarp.errors import CortexwarpError  # noqa: E402

FRAMES = 4  # frames 0 .. 4 are written; the paper's 40, 80, .. are not


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """make(device, name) -> folder of a tiny real run, made once per (device, name)."""
    made = {}
    kinds = {
        "a": {"subdivisions": 2, "growth_rate": 0.002},
        "b": {"subdivisions": 2, "growth_rate": 0.02},
        "coarse": {"subdivisions": 1, "growth_rate": 0.002},
    }

    def make(device, name):
        if (device, name) not in made:
            kind = kinds[name]
            scene = cw.Scene(
                mesh={"phantom": {"subdivisions": kind["subdivisions"]}},
                model={"growth_rate": kind["growth_rate"]},
                solver={"frames": FRAMES, "steps_per_frame": 5},
                output={"mesh_every": 2},
            )
            out = tmp_path_factory.mktemp("runs") / f"{name}-{device.replace(':', '')}"
            cw.run(scene, out=out, device=device, quiet=True)
            made[device, name] = out
        return made[device, name]

    return make


def _check_png(path, *, min_width, min_height):
    """A valid PNG of at least that size that is not blank; returns the (H, W, C) image."""
    assert path.is_file()
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = imread(path)
    assert image.ndim == 3 and image.shape[2] in (3, 4)
    assert image.shape[0] >= min_height and image.shape[1] >= min_width
    assert len(np.unique(image.reshape(-1, image.shape[2]), axis=0)) > 100
    return image


def _h5(folder, name):
    with h5py.File(folder / "frames.h5", "r") as f:
        return f[name][()]


def _image_axes(fig):
    return [ax for ax in fig.axes if ax.images]


def _contour_points(ax):
    return np.concatenate([p.vertices for c in ax.collections for p in c.get_paths()] or [np.zeros((0, 2))])


def test_load_run_reads_frames_h5(device, runs):
    folder = runs(device, "a")
    run = figures.load_run(folder)
    assert run.name == folder.name and run.folder == folder
    np.testing.assert_array_equal(run.faces, _h5(folder, "mesh/faces"))
    np.testing.assert_array_equal(run.frames, np.arange(FRAMES + 1))
    np.testing.assert_array_equal(run.steps, [0, 5, 10, 15, 20])
    np.testing.assert_array_equal(run.mean_curvature, _h5(folder, "frames/mean_curvature"))
    assert list(run.measures)[:4] == list(cw.MEASURE_NAMES)
    for name, values in run.measures.items():
        np.testing.assert_array_equal(values, _h5(folder, f"measures/{name}"))
    positions = _h5(folder, "frames/positions")
    np.testing.assert_array_equal(run.positions[2], positions[2])
    np.testing.assert_array_equal(run.positions[-1], positions[-1])
    np.testing.assert_array_equal(run.positions[1:4:2], positions[1:4:2])
    np.testing.assert_array_equal(run.positions[[4, 0, 4]], positions[[4, 0, 4]])
    assert run.positions.shape == positions.shape and len(run.positions) == FRAMES + 1
    assert run.num_vertices == positions.shape[1]
    with pytest.raises(CortexwarpError, match="frames 0 to 4"):
        run.positions[FRAMES + 1]
    assert figures.load_run(run) is run


def test_load_run_rejects_a_folder_without_frames(tmp_path):
    with pytest.raises(CortexwarpError, match=f"{tmp_path}: not a run folder: it has no frames.h5"):
        figures.load_run(tmp_path)


def test_measures_figure_has_one_panel_per_measure(device, runs, tmp_path):
    # A copy of a run with one more measure, as a run with [skull] writes it.
    folder = tmp_path / "with-extra"
    shutil.copytree(runs(device, "a"), folder)
    extra = np.array([0.0, 0.0, 1.0, 0.0, 2.0])
    with h5py.File(folder / "frames.h5", "a") as f:
        f["measures/skull_violations"] = extra
        names = list(f["measures"])
    assert len(names) == 5

    path = figures.measures_figure(folder)
    assert path == folder / "measures.png"
    _check_png(path, min_width=600, min_height=400)

    fig = figures._measures_figure(figures.load_run(folder))
    assert len(fig.axes) == len(names)
    plotted = {}
    for ax in fig.axes:
        (line,) = ax.get_lines()
        np.testing.assert_array_equal(line.get_xdata(), np.arange(FRAMES + 1))
        plotted[ax.get_title()] = line.get_ydata()
        assert ax.get_xlabel() == "frame" and ax.get_ylabel()
    assert sorted(plotted) == sorted(["total area", "mean |K|", "mean |H|", "gyrification index", "skull violations"])
    np.testing.assert_array_equal(plotted["skull violations"], extra)
    np.testing.assert_array_equal(plotted["total area"], _h5(folder, "measures/area"))
    assert "[mm²]" in fig.axes[0].get_ylabel()

    # Deterministic: the same run gives the same bytes.
    again = figures.measures_figure(folder, tmp_path / "again" / "measures.png")
    assert again.read_bytes() == path.read_bytes()


def test_figure3_shows_the_nearest_frames_in_one_framing(device, runs, tmp_path):
    a, b = runs(device, "a"), runs(device, "b")
    path = figures.figure3(a, b, tmp_path / "figure3.png", device=device)
    _check_png(path, min_width=1000, min_height=300)

    run_a, run_b = figures.load_run(a), figures.load_run(b)
    fig = figures._figure3(run_a, run_b, (0, 40, 80, 120, 160, 200), "lateral", device)
    panels = _image_axes(fig)
    assert len(panels) == 12
    expected = ["frame 0"] + [f"frame {FRAMES} (nearest to {f})" for f in (40, 80, 120, 160, 200)]
    assert [ax.get_title() for ax in panels] == expected * 2
    assert "frames 40, 80, 120, 160, 200 are not in every run" in fig.get_suptitle()
    assert panels[0].get_ylabel().startswith("with skull") and panels[6].get_ylabel().startswith("without skull")

    images = [ax.images[0].get_array() for ax in panels]
    assert len({image.shape for image in images}) == 1
    # Same framing and colours: both runs start from the same mesh, so frame 0 looks the same.
    np.testing.assert_array_equal(images[0], images[6])
    # Every surface, the largest final one included, lies inside its picture (white border).
    for image in images:
        border = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
        assert np.all(border == 255)
    # One symmetric colour range for all twelve: the 98th percentile of |H| over the frames shown.
    shown = np.concatenate([run_a.mean_curvature[[0, FRAMES]], run_b.mean_curvature[[0, FRAMES]]]).astype(np.float64)
    half = np.percentile(np.abs(shown), 98.0)
    np.testing.assert_allclose(fig.axes[-1].get_ylim(), (-half, half), rtol=1e-6)

    fig = figures._figure3(run_a, run_b, (0, 2, 4), "dorsal", device)
    assert [ax.get_title() for ax in _image_axes(fig)] == ["frame 0", "frame 2", "frame 4"] * 2
    assert "nearest" not in fig.get_suptitle()
    with pytest.raises(CortexwarpError, match="frames: must be a non-empty list"):
        figures.figure3(a, b, tmp_path / "none.png", frames=(), device=device)
    with pytest.raises(CortexwarpError, match="camera: unknown preset 'side'"):
        figures.figure3(a, b, tmp_path / "none.png", camera="side", device=device)


def test_figure4_plots_both_runs(device, runs, tmp_path):
    a, b = runs(device, "a"), runs(device, "b")
    _check_png(figures.figure4(a, b, tmp_path / "figure4.png"), min_width=600, min_height=300)
    fig = figures._figure4(figures.load_run(a), figures.load_run(b))
    assert len(fig.axes) == 2
    for ax, name in zip(fig.axes, ("area", "mean_abs_gaussian_curvature")):
        lines = ax.get_lines()
        assert len(lines) == 2 and ax.get_xlabel() == "frame" and "[" in ax.get_ylabel()
        np.testing.assert_array_equal(lines[0].get_ydata(), _h5(a, f"measures/{name}"))
        np.testing.assert_array_equal(lines[1].get_ydata(), _h5(b, f"measures/{name}"))
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert labels == [f"with skull ({a.name})", f"without skull ({b.name})"]


def test_figure5_titles_the_final_mean_abs_h(device, runs, tmp_path):
    a, b = runs(device, "a"), runs(device, "b")
    given = {"skull-m0.002": a, "noskull-m0.002": b, "skull-m0.004": b, "noskull-m0.004": a}
    _check_png(figures.figure5(given, tmp_path / "figure5.png", device=device), min_width=600, min_height=400)
    fig = figures._figure5({k: figures.load_run(v) for k, v in given.items()}, "lateral", device)
    panels = _image_axes(fig)
    assert len(panels) == 4
    for ax, (key, folder) in zip(panels, given.items()):
        final = _h5(folder, "measures/mean_abs_mean_curvature")[-1]
        assert ax.get_title().startswith(f"{key}: mean |H| = {final:.3f} 1/mm")
    assert len({ax.images[0].get_array().shape for ax in panels}) == 1

    with pytest.raises(CortexwarpError, match=r"figure5: runs skull \(.*162 vertices.*\) and noskull \(.*42 vertices.*not on the same mesh"):
        figures.figure5({"skull": a, "noskull": runs(device, "coarse")}, tmp_path / "bad.png", device=device)


def test_figure6_outlines_the_patch_and_maps_the_difference(device, runs, tmp_path):
    a, b = runs(device, "a"), runs(device, "b")
    initial = _h5(a, "frames/positions")[0].astype(np.float64)
    near = initial[np.argmax(initial[:, 1])]  # the brain's left: seen by the lateral camera
    far = initial[np.argmin(initial[:, 1])]  # the right: hidden from it
    radius = 12.0
    path = figures.figure6(a, b, tmp_path / "figure6.png", patch_center=near, patch_radius=radius, device=device)
    _check_png(path, min_width=900, min_height=300)

    original, perturbed = figures.load_run(a), figures.load_run(b)
    fig = figures._figure6(original, perturbed, near, radius, "lateral", device)
    panels = _image_axes(fig)
    assert len(panels) == 3
    # The outline surrounds the patch centre's place in the picture.
    final = [original.positions[-1], perturbed.positions[-1]]
    framing = figures._framing(final, figures._largest(final), "lateral")
    _, right, up = framing.camera.basis()
    pixel = 2.0 * framing.extent / min(framing.width, framing.height)
    for ax, x in zip(panels, (final[0], final[1], final[0])):
        points = _contour_points(ax)
        assert len(points) > 10
        centre = x[np.argmax(initial[:, 1])] - framing.center
        column = centre @ right / pixel + framing.width / 2.0 - 0.5
        row = framing.height / 2.0 - centre @ up / pixel - 0.5
        assert np.hypot(*(points.mean(axis=0) - (column, row))) * pixel < 0.15 * radius
        distance = np.hypot(points[:, 0] - column, points[:, 1] - row) * pixel
        # The rim lies 12 mm from the centre in 3D; seen from the side it is no farther in the picture.
        assert distance.min() > 0.7 * radius and distance.max() < 1.02 * radius
    # The third picture maps |H_b - H_a| from 0 to its largest value.
    difference = np.abs(_h5(b, "frames/mean_curvature")[-1].astype(np.float64) - _h5(a, "frames/mean_curvature")[-1])
    assert difference.max() > 0.0
    np.testing.assert_allclose(fig.axes[-1].get_ylim(), (0.0, difference.max()), rtol=1e-6)

    hidden = figures._figure6(original, perturbed, far, radius, "lateral", device)
    assert all(len(_contour_points(ax)) == 0 for ax in _image_axes(hidden))
    same = figures._figure6(original, original, near, radius, "lateral", device)
    assert "identical" in same.get_suptitle()

    with pytest.raises(CortexwarpError, match="figure6: runs original .* and perturbed .* are not on the same mesh"):
        figures.figure6(a, runs(device, "coarse"), tmp_path / "bad.png", patch_center=near, patch_radius=radius, device=device)
    with pytest.raises(CortexwarpError, match="no vertex of the initial surface"):
        figures.figure6(a, b, tmp_path / "bad.png", patch_center=(100.0, 0.0, 0.0), patch_radius=1.0, device=device)
    with pytest.raises(CortexwarpError, match="patch_radius: must be a positive"):
        figures.figure6(a, b, tmp_path / "bad.png", patch_center=near, patch_radius=0.0, device=device)
