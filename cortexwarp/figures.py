"""The figures of the reproduction and each run's ``measures.png``, as PNG files.

Every function reads run folders (``frames.h5``, see ``docs/outputs.md``), draws with
matplotlib's Agg backend (imported on first use) and
writes one PNG. Surface pictures come from :func:`cortexwarp.render.render`, coloured by
mean curvature H [1/mm] through its diverging map. What each figure shows:
``docs/figures.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Mapping, Sequence

import numpy as np

from .errors import CortexwarpError
from .output import _MEASURE_LABELS, FramePositions, load_run
from .output import Trajectory as Run
from .render import CAMERAS, Camera, colorbar, render

__all__ = ["FramePositions", "Run", "figure3", "figure4", "figure5", "figure6", "load_run", "measures_figure", "sweep_figures", "seeds_figure", "difference_figure"]


PANEL_PIXELS = 420
"""Longer side [pixels] of each rendered surface picture."""

FRAME_MARGIN = 1.05
"""Rendered pictures span this many times the largest half-extent of the surfaces they show."""

DPI = 120
"""Resolution of the PNG files [dots per inch]."""


def _matplotlib() -> SimpleNamespace:
    """The matplotlib pieces the figures use, imported on first use."""
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import ListedColormap, Normalize
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    return SimpleNamespace(
        Figure=Figure,
        FigureCanvasAgg=FigureCanvasAgg,
        ListedColormap=ListedColormap,
        MaxNLocator=MaxNLocator,
        Normalize=Normalize,
        ScalarMappable=ScalarMappable,
        colormaps=matplotlib.colormaps,
    )


# ----------------------------------------------------------------------------- helpers


def _save(fig, path) -> Path:
    mpl = _matplotlib()
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.set_dpi(DPI)
        mpl.FigureCanvasAgg(fig).print_png(str(path), metadata={"Software": None})
    except OSError as error:
        raise CortexwarpError(f"{path}: cannot write the figure: {error.strerror or error}") from None
    return path


def _camera(camera) -> Camera:
    if isinstance(camera, Camera):
        return camera
    if camera not in CAMERAS:
        raise CortexwarpError(f"camera: unknown preset {camera!r}; valid: {', '.join(CAMERAS)} or a Camera")
    return CAMERAS[camera]


@dataclass(frozen=True)
class _Framing:
    """One view shared by several pictures: same scale, same centre, same image size."""

    camera: Camera
    center: np.ndarray
    extent: float
    width: int
    height: int


def _framing(surfaces: Sequence[np.ndarray], reference: np.ndarray, camera) -> _Framing:
    """Centre on ``reference``'s bounding box; scale so every surface fits; the image's aspect follows the surfaces."""
    camera = _camera(camera)
    _, right, up = camera.basis()
    center = 0.5 * (reference.min(axis=0) + reference.max(axis=0))
    half_right = FRAME_MARGIN * max(float(np.abs((x - center) @ right).max()) for x in surfaces)
    half_up = FRAME_MARGIN * max(float(np.abs((x - center) @ up).max()) for x in surfaces)
    pixel = 2.0 * max(half_right, half_up, 1e-12) / PANEL_PIXELS
    width = max(1, math.ceil(2.0 * half_right / pixel))
    height = max(1, math.ceil(2.0 * half_up / pixel))
    return _Framing(camera, center, pixel * min(width, height) / 2.0, width, height)


def _largest(surfaces: Sequence[np.ndarray]) -> np.ndarray:
    """The surface with the largest bounding sphere about its bounding-box centre."""

    def radius(x):
        return float(np.linalg.norm(x - 0.5 * (x.min(axis=0) + x.max(axis=0)), axis=1).max())

    return max(surfaces, key=radius)


def _draw(framing: _Framing, positions, faces, values, value_range, cmap="coolwarm", device="cpu") -> np.ndarray:
    return render(
        positions,
        faces,
        values,
        camera=framing.camera,
        width=framing.width,
        height=framing.height,
        extent=framing.extent,
        center=framing.center,
        value_range=value_range,
        cmap=cmap,
        device=device,
    )


def _symmetric_range(values: Sequence[np.ndarray]) -> tuple[float, float]:
    """+- the 98th percentile of the finite |values| of all arrays together (the renderer's default, shared).

    Each picture counts once: callers pass every distinct surface shown one time."""
    magnitude = np.abs(np.concatenate([np.ravel(v) for v in values]).astype(np.float64))
    magnitude = magnitude[np.isfinite(magnitude)]
    half = float(np.percentile(magnitude, 98.0)) if magnitude.size else 0.0
    if not half > 0.0:
        half = float(magnitude.max()) if magnitude.size and magnitude.max() > 0.0 else 1.0
    return -half, half


def _coolwarm():
    """The renderer's diverging map as a matplotlib colour map (for colour bars)."""
    return _matplotlib().ListedColormap(colorbar(width=2, height=257)[::-1, 0] / 255.0, name="cortexwarp-coolwarm")


def _colour_bar(fig, cax, cmap, value_range, label):
    mpl = _matplotlib()
    mappable = mpl.ScalarMappable(norm=mpl.Normalize(*value_range), cmap=cmap)
    bar = fig.colorbar(mappable, cax=cax)
    bar.set_label(label)
    return bar


def _image_axes(ax, image, title=None):
    ax.imshow(image, interpolation="antialiased")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)
    if title is not None:
        ax.set_title(title, fontsize=9)


def _same_mesh(what: str, runs: Mapping[str, Run]) -> None:
    """Raise unless every run is on the first run's mesh (same vertex count and triangles)."""
    (first_label, first), *rest = runs.items()
    for label, run in rest:
        if run.num_vertices != first.num_vertices or not np.array_equal(run.faces, first.faces):
            raise CortexwarpError(
                f"{what}: runs {first_label} ({first.folder}: {first.num_vertices} vertices, {len(first.faces)} triangles) "
                f"and {label} ({run.folder}: {run.num_vertices} vertices, {len(run.faces)} triangles) are not on the "
                "same mesh; the figure compares runs of one initial mesh"
            )


def _nearest(run: Run, wanted: int) -> int:
    """The frame of ``run`` nearest to frame number ``wanted`` (the earlier one on a tie)."""
    return int(run.frames[np.argmin(np.abs(run.frames - wanted))])


# ----------------------------------------------------------------------------- figures


def _measures_figure(run: Run):
    Figure = _matplotlib().Figure
    names = list(run.measures)
    if not names:
        raise CortexwarpError(f"{run.folder}: frames.h5 holds no scalar measures")
    columns = min(len(names), 3)
    rows = math.ceil(len(names) / columns)
    fig = Figure(figsize=(3.6 * columns, 2.7 * rows + 0.4), layout="constrained")
    fig.suptitle(f"{run.name}: measures against frame ({len(run.frames)} frames, {int(run.steps[-1])} steps)")
    for index, name in enumerate(names):
        ax = fig.add_subplot(rows, columns, index + 1)
        title, label = _MEASURE_LABELS.get(name, (name.replace("_", " "), name.replace("_", " ")))
        ax.plot(run.frames, run.measures[name], color="C0", linewidth=1.2)
        ax.set_title(title, fontsize=10)
        ax.xaxis.set_major_locator(_matplotlib().MaxNLocator(integer=True))
        ax.set_xlabel("frame")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    return fig


def measures_figure(folder, path=None) -> Path:
    """Write a run's ``measures.png``: every scalar measure of ``frames.h5`` against frame, one panel each.

    Args:
        folder: the run folder (or a :class:`Run`).
        path: the PNG file to write. None: ``measures.png`` in the run folder.

    Returns:
        The path written.
    """
    run = load_run(folder)
    return _save(_measures_figure(run), run.folder / "measures.png" if path is None else path)


def _figure3(with_skull: Run, without_skull: Run, frames, camera, device):
    Figure = _matplotlib().Figure
    try:
        wanted = [int(f) for f in frames]
    except (TypeError, ValueError):
        wanted = []
    if not wanted or any(f < 0 for f in wanted):
        raise CortexwarpError(f"frames: must be a non-empty list of frame numbers >= 0, got {frames!r}")
    rows = {"with skull": with_skull, "without skull": without_skull}
    shown = {label: [_nearest(run, f) for f in wanted] for label, run in rows.items()}
    positions = {label: [run.positions[f] for f in shown[label]] for label, run in rows.items()}
    framing = _framing(
        [x for xs in positions.values() for x in xs],
        _largest([with_skull.positions[-1], without_skull.positions[-1]]),
        camera,
    )
    value_range = _symmetric_range([run.mean_curvature[sorted(set(shown[label]))] for label, run in rows.items()])

    fig = Figure(figsize=(1.9 * len(wanted) + 1.2, 1.9 * 2 * framing.height / framing.width + 1.0), layout="constrained")
    grid = fig.add_gridspec(2, len(wanted) + 1, width_ratios=[1.0] * len(wanted) + [0.06])
    for row, (label, run) in enumerate(rows.items()):
        for column, frame in enumerate(shown[label]):
            ax = fig.add_subplot(grid[row, column])
            image = _draw(framing, positions[label][column], run.faces, run.mean_curvature[frame], value_range, device=device)
            asked = wanted[column]
            _image_axes(ax, image, f"frame {frame}" if frame == asked else f"frame {frame} (nearest to {asked})")
            if column == 0:
                ax.set_ylabel(f"{label}\n({run.name})", fontsize=9)
    _colour_bar(fig, fig.add_subplot(grid[:, -1]), _coolwarm(), value_range, "mean curvature H [1/mm]")
    title = "Folding with and without the skull: surfaces coloured by mean curvature"
    missing = sorted({f for label in rows for f, s in zip(wanted, shown[label]) if f != s})
    if missing:
        title += f"\nframes {', '.join(map(str, missing))} are not in every run: the nearest frames are shown"
    fig.suptitle(title, fontsize=10)
    return fig


def figure3(
    with_skull,
    without_skull,
    path,
    *,
    frames: Sequence[int] = (0, 40, 80, 120, 160, 200),
    camera: str | Camera = "lateral",
    device: str | None = "cpu",
) -> Path:
    """Figure 3: snapshots of two runs (with and without the skull) at the given frames.

    Two rows of surfaces coloured by mean curvature H [1/mm], one shared symmetric colour
    range with its colour bar, and one framing (scale and centre, from the larger final
    surface) for every picture. A frame a run lacks is replaced by its nearest frame, and
    the title says so.

    Args:
        with_skull, without_skull: run folders (or :class:`Run`).
        path: the PNG file to write.
        frames: frame numbers to show, one column each.
        camera: a camera preset name of :data:`cortexwarp.render.CAMERAS` or a :class:`~cortexwarp.render.Camera`.
        device: Warp device that renders ("cpu", "cuda:N"; None: CUDA if available).

    Returns:
        The path written.
    """
    return _save(_figure3(load_run(with_skull), load_run(without_skull), frames, camera, device), path)


def _figure4(with_skull: Run, without_skull: Run):
    mpl = _matplotlib()
    fig = mpl.Figure(figsize=(9.0, 3.6), layout="constrained")
    for index, name in enumerate(("area", "mean_abs_gaussian_curvature")):
        title, label = _MEASURE_LABELS[name]
        ax = fig.add_subplot(1, 2, index + 1)
        for run, what, style in ((with_skull, "with skull", "-"), (without_skull, "without skull", "--")):
            if name not in run.measures:
                raise CortexwarpError(f"{run.folder}: frames.h5 lacks /measures/{name}")
            ax.plot(run.frames, run.measures[name], style, linewidth=1.5, label=f"{what} ({run.name})")
        ax.set_title(title)
        ax.xaxis.set_major_locator(mpl.MaxNLocator(integer=True))
        ax.set_xlabel("frame")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Total area and mean |K| against frame, with and without the skull")
    return fig


def figure4(with_skull, without_skull, path) -> Path:
    """Figure 4: total area [mm²] and mean |K| [1/mm²] against frame, both runs in each of the two panels.

    Args:
        with_skull, without_skull: run folders (or :class:`Run`).
        path: the PNG file to write.

    Returns:
        The path written.
    """
    return _save(_figure4(load_run(with_skull), load_run(without_skull)), path)


def _figure5(runs: Mapping[str, Run], camera, device):
    Figure = _matplotlib().Figure
    if not runs:
        raise CortexwarpError("figure5: no runs given")
    _same_mesh("figure5", runs)
    finals = {label: run.positions[-1] for label, run in runs.items()}
    framing = _framing(list(finals.values()), _largest(list(finals.values())), camera)
    value_range = _symmetric_range([run.mean_curvature[-1] for run in runs.values()])
    columns = min(len(runs), 2)
    rows = math.ceil(len(runs) / columns)
    panel = 3.6
    fig = Figure(figsize=(panel * columns + 1.0, panel * rows * framing.height / framing.width + 0.9), layout="constrained")
    grid = fig.add_gridspec(rows, columns + 1, width_ratios=[1.0] * columns + [0.05])
    for index, (label, run) in enumerate(runs.items()):
        if "mean_abs_mean_curvature" not in run.measures:
            raise CortexwarpError(f"{run.folder}: frames.h5 lacks /measures/mean_abs_mean_curvature")
        ax = fig.add_subplot(grid[index // columns, index % columns])
        image = _draw(framing, finals[label], run.faces, run.mean_curvature[-1], value_range, device=device)
        mean_h = float(run.measures["mean_abs_mean_curvature"][-1])
        _image_axes(ax, image, f"{label}: mean |H| = {mean_h:.3f} 1/mm (frame {int(run.frames[-1])})")
    _colour_bar(fig, fig.add_subplot(grid[:, -1]), _coolwarm(), value_range, "mean curvature H [1/mm]")
    fig.suptitle("Final surfaces coloured by mean curvature", fontsize=11)
    return fig


def figure5(runs: Mapping, path, *, camera: str | Camera = "lateral", device: str | None = "cpu") -> Path:
    """Figure 5: the final surfaces of several runs of one mesh in a grid of two columns.

    Each picture is coloured by mean curvature H [1/mm] (one shared symmetric range and
    colour bar, one framing) and titled with its key and its final area-weighted mean |H|
    [1/mm] (``/measures/mean_abs_mean_curvature``).

    Args:
        runs: title -> run folder (or :class:`Run`), in reading order, e.g. "skull-m0.002",
            "noskull-m0.002", "skull-m0.004", "noskull-m0.004". Every run must be on the same
            mesh (vertex count and triangles), else :class:`CortexwarpError`.
        path: the PNG file to write.
        camera: a camera preset name or a :class:`~cortexwarp.render.Camera`.
        device: Warp device that renders.

    Returns:
        The path written.
    """
    return _save(_figure5({str(k): load_run(v) for k, v in runs.items()}, camera, device), path)


def _outline(ax, framing: _Framing, positions, faces, reach, radius, device) -> None:
    """Draw the line ``reach == 0`` of the per-vertex ``reach`` ((V,), positive inside the patch) as it appears in the picture.

    ``reach`` is rendered with a colour table whose red channel carries it (linear over
    +- ``radius``) and whose green channel is constant, so red / green undoes the
    shading; the outline is that ratio's 0.5 contour where the surface is seen.
    """
    table = np.array([[0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    picture = render(
        positions,
        faces,
        reach,
        camera=framing.camera,
        width=framing.width,
        height=framing.height,
        extent=framing.extent,
        center=framing.center,
        value_range=(-radius, radius),
        cmap=table,
        background=(0.0, 0.0, 0.0),
        device=device,
    ).astype(np.float64)
    seen = picture[..., 1] > 0.0
    share = np.divide(picture[..., 0], picture[..., 1], out=np.zeros(seen.shape), where=seen)
    if share.max() > 0.5 > share.min():
        ax.contour(share, levels=[0.5], colors="black", linewidths=1.4)


def _figure6(original: Run, perturbed: Run, patch_center, patch_radius, camera, device):
    mpl = _matplotlib()
    _same_mesh("figure6", {"original": original, "perturbed": perturbed})
    center = np.asarray(patch_center, dtype=np.float64)
    if center.shape != (3,) or not np.all(np.isfinite(center)):
        raise CortexwarpError(f"patch_center: must be 3 finite coordinates [mm], got {patch_center!r}")
    radius = float(patch_radius)
    if not (math.isfinite(radius) and radius > 0.0):
        raise CortexwarpError(f"patch_radius: must be a positive finite length [mm], got {patch_radius!r}")
    reach = radius - np.linalg.norm(original.positions[0] - center, axis=1)  # [mm], >= 0 on the patch
    if not np.any(reach >= 0.0):
        raise CortexwarpError(
            f"patch_center, patch_radius: no vertex of the initial surface of {original.folder} lies within "
            f"{radius:g} mm of {tuple(center.tolist())}"
        )
    x_original, x_perturbed = original.positions[-1], perturbed.positions[-1]
    h_original, h_perturbed = original.mean_curvature[-1], perturbed.mean_curvature[-1]
    difference = np.abs(h_perturbed.astype(np.float64) - h_original)
    framing = _framing([x_original, x_perturbed], _largest([x_original, x_perturbed]), camera)
    value_range = _symmetric_range([h_original, h_perturbed])
    finite = difference[np.isfinite(difference)]
    largest = float(finite.max()) if finite.size else 0.0
    difference_range = (0.0, largest if largest > 0.0 else 1.0)
    sequential = mpl.colormaps["viridis"]
    table = sequential(np.linspace(0.0, 1.0, 256))[:, :3]

    panel = 3.4
    fig = mpl.Figure(figsize=(3 * panel + 1.6, panel * framing.height / framing.width + 1.0), layout="constrained")
    grid = fig.add_gridspec(1, 5, width_ratios=[1.0, 1.0, 0.05, 1.0, 0.05])
    pictures = (
        (grid[0, 0], x_original, h_original, value_range, "coolwarm",
         f"original ({original.name})\nH, frame {int(original.frames[-1])}"),
        (grid[0, 1], x_perturbed, h_perturbed, value_range, "coolwarm",
         f"perturbed ({perturbed.name})\nH, frame {int(perturbed.frames[-1])}"),
        (grid[0, 3], x_original, difference, difference_range, table, "|H perturbed - H original|\non the original surface"),
    )
    for cell, positions, values, span, cmap, title in pictures:
        ax = fig.add_subplot(cell)
        _image_axes(ax, _draw(framing, positions, original.faces, values, span, cmap=cmap, device=device), title)
        _outline(ax, framing, positions, original.faces, reach, radius, device)
    _colour_bar(fig, fig.add_subplot(grid[0, 2]), _coolwarm(), value_range, "mean curvature H [1/mm]")
    _colour_bar(fig, fig.add_subplot(grid[0, 4]), sequential, difference_range, "|ΔH| [1/mm]")
    note = "" if largest > 0.0 else " (the final H maps are identical)"
    fig.suptitle(
        f"Original against perturbed: patch of {radius:g} mm around ({', '.join(f'{c:g}' for c in center)}) mm outlined{note}",
        fontsize=10,
    )
    return fig


def figure6(
    original,
    perturbed,
    path,
    *,
    patch_center,
    patch_radius: float,
    camera: str | Camera = "lateral",
    device: str | None = "cpu",
) -> Path:
    """Figure 6: original against perturbed final surfaces and where their final H differs.

    Three pictures in one framing: the original and the perturbed final surface coloured by
    mean curvature H [1/mm] (shared symmetric range), and |H_perturbed - H_original| per
    vertex on the original final surface (sequential map from 0 to its largest value). The
    perturbed patch, the vertices within ``patch_radius`` of ``patch_center`` on the
    original run's initial surface, is outlined in black on all three.

    Args:
        original, perturbed: run folders (or :class:`Run`) of the same mesh (vertex count
            and triangles), else :class:`CortexwarpError`.
        path: the PNG file to write.
        patch_center: (3,) centre of the perturbed patch [mm], in initial positions.
        patch_radius: radius of the patch [mm].
        camera: a camera preset name or a :class:`~cortexwarp.render.Camera`.
        device: Warp device that renders.

    Returns:
        The path written.
    """
    fig = _figure6(load_run(original), load_run(perturbed), patch_center, patch_radius, camera, device)
    return _save(fig, path)


# ----------------------------------------------------------------------------- sweeps

SHEET_MEMBERS = 64
"""The contact sheet of a sweep shows at most this many members (the first, in member order)."""

SHEET_PIXELS = 200
"""Longer side [pixels] of each picture on a contact sheet."""


def _is_seed_axis(key: str) -> bool:
    """A seeds axis (``mesh.phantom.seed``): the members it tells apart are repeats, not a variable."""
    return key.rsplit(".", 1)[-1] == "seed"


def _numeric(values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _axis_figure(rows: Sequence[Mapping], axis: str, others: Sequence[str], measures: Sequence[str], grouped: bool):
    from .stats import mean_interval

    Figure = _matplotlib().Figure
    done = [r for r in rows if r["status"] == "done"]
    groups: dict[tuple, list[Mapping]] = {}
    for row in done:
        groups.setdefault(tuple(row[k] for k in others), []).append(row)
    columns = min(len(measures), 3)
    panels = math.ceil(len(measures) / columns)
    fig = Figure(figsize=(3.8 * columns, 2.9 * panels + 0.5), layout="constrained")
    fig.suptitle(f"final measures against {axis}: mean and 95% interval across seeds ({len(done)} members done)")
    for index, name in enumerate(measures):
        ax = fig.add_subplot(panels, columns, index + 1)
        for number, (label, members) in enumerate(sorted(groups.items(), key=lambda item: str(item[0]))):
            xs = sorted({r[axis] for r in members})
            stats = [mean_interval([r[name] for r in members if r[axis] == x and r.get(name) is not None]) for x in xs]
            mean = np.array([s[0] for s in stats])
            colour = f"C{number % 10}"
            text = ", ".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in zip(others, label)) or None
            ax.plot(xs, mean, "o-" if grouped else "o", color=colour, linewidth=1.2, markersize=3, label=text)
            ax.fill_between(xs, [s[1] for s in stats], [s[2] for s in stats], color=colour, alpha=0.2, linewidth=0)
        title, unit = _MEASURE_LABELS.get(name, (name.replace("_", " "), name.replace("_", " ")))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(axis)
        ax.set_ylabel(unit)
        ax.grid(True, alpha=0.3)
        if index == 0 and 1 < len(groups) <= 8:
            ax.legend(fontsize=7)
    return fig


def _contact_sheet(folders: Sequence[tuple[str, Path]], device):
    Figure = _matplotlib().Figure
    runs = [(label, load_run(folder)) for label, folder in folders]
    finals = [run.positions[-1] for _, run in runs]
    value_range = _symmetric_range([run.mean_curvature[-1] for _, run in runs])
    framing = _framing(finals, _largest(finals), "lateral")
    scale = SHEET_PIXELS / max(framing.width, framing.height)
    width, height = max(1, round(framing.width * scale)), max(1, round(framing.height * scale))
    columns = min(len(runs), 8)
    rows = math.ceil(len(runs) / columns)
    panel = 1.9
    fig = Figure(figsize=(panel * columns + 0.8, panel * rows * height / width + 0.7), layout="constrained")
    grid = fig.add_gridspec(rows, columns + 1, width_ratios=[1.0] * columns + [0.06])
    for index, ((label, run), final) in enumerate(zip(runs, finals)):
        image = render(final, run.faces, run.mean_curvature[-1], camera=framing.camera, width=width, height=height,
                       extent=framing.extent, value_range=value_range, device=device)
        ax = fig.add_subplot(grid[index // columns, index % columns])
        _image_axes(ax, image)
        ax.set_title(label, fontsize=5)
    _colour_bar(fig, fig.add_subplot(grid[:, -1]), _coolwarm(), value_range, "mean curvature H [1/mm]")
    fig.suptitle("final surfaces, one scale, coloured by mean curvature", fontsize=10)
    return fig


def sweep_figures(
    out, rows: Sequence[Mapping], axes: Sequence[str], measures: Sequence[str], *, grouped: bool = True, device: str | None = "cpu"
) -> list[Path]:
    """A sweep's figures in ``out/figures/``: ``<axis>.png`` for each numeric axis that is not a
    seeds axis (every final measure against it, the mean and the 95% Student-t interval over the
    members that share the other non-seed axes' values, one line per such combination), and
    ``contact_sheet.png`` (the final surfaces of the first :data:`SHEET_MEMBERS` members done,
    one scale, coloured by mean curvature H [1/mm]).

    Args:
        out: the sweep folder (members in ``out/members/<member>``).
        rows: the rows of ``sweep.csv`` as dicts.
        axes: the axes (dotted scene keys).
        measures: the final measures to plot.
        grouped: False (random draws, where no two members share values): every member is one
            point, nothing is averaged.
        device: Warp device that renders.

    Returns:
        The paths written.
    """
    out = Path(out)
    written = []
    done = [r for r in rows if r["status"] == "done"]
    if not done:
        return written
    plotted = [name for name in measures if any(r.get(name) is not None for r in done)]
    variables = [k for k in axes if not _is_seed_axis(k) and len({str(r[k]) for r in rows}) > 1]
    for axis in variables:
        if not _numeric(r[axis] for r in rows) or not plotted:
            continue
        others = [k for k in variables if k != axis] if grouped else []
        written.append(_save(_axis_figure(rows, axis, others, plotted, grouped), out / "figures" / f"{axis}.png"))
    sheet = [(r["member"], out / "members" / r["member"]) for r in done[:SHEET_MEMBERS]]
    written.append(_save(_contact_sheet(sheet, device), out / "figures" / "contact_sheet.png"))
    return written


_BAND_MEASURES = ("mean_abs_gaussian_curvature", "mean_abs_mean_curvature", "area", "gyrification_index")


def seeds_figure(runs: Mapping[str, Sequence], path) -> Path:
    """Mean |K|, mean |H|, total area and gyrification index against frame for several runs over
    seeds: per run the mean across its seeds and the Student-t 95% interval as a band.

    Args:
        runs: label -> the run folders (or :class:`Run`) of its seeds.
        path: the PNG file to write.

    Returns:
        The path written.
    """
    from .stats import mean_interval

    Figure = _matplotlib().Figure
    loaded = {label: [load_run(r) for r in folders] for label, folders in runs.items()}
    fig = Figure(figsize=(11.0, 7.6), layout="constrained")
    seeds = sorted({len(v) for v in loaded.values()})
    fig.suptitle(f"measures against frame: mean and 95% interval across {'/'.join(map(str, seeds))} seeds")
    for index, name in enumerate(_BAND_MEASURES):
        ax = fig.add_subplot(2, 2, index + 1)
        for number, (label, members) in enumerate(loaded.items()):
            frames = min(len(r.measures[name]) for r in members)
            values = np.array([r.measures[name][:frames] for r in members])
            stats = np.array([mean_interval(values[:, f]) for f in range(frames)])
            colour = f"C{number % 10}"
            ax.plot(np.arange(frames), stats[:, 0], color=colour, linewidth=1.2, label=label)
            if len(members) > 1:
                ax.fill_between(np.arange(frames), stats[:, 1], stats[:, 2], color=colour, alpha=0.2, linewidth=0)
        title, unit = _MEASURE_LABELS[name]
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("frame")
        ax.set_ylabel(unit)
        ax.grid(True, alpha=0.3)
        if index == 0:
            ax.legend(fontsize=7)
    return _save(fig, path)


def difference_figure(frames: Sequence[int], series: Mapping[str, Mapping], path, *, title: str, ylabel: str) -> Path:
    """Paired differences against frame, each with its 95% interval as a band and the zero line.

    Args:
        frames: the frame numbers.
        series: label -> ``{"mean_difference": [...], "ci95": [[low, high], ...]}`` per frame
            (as :func:`cortexwarp.stats.paired` gives them, one per frame).
        path: the PNG file to write.
        title, ylabel: the figure's title and the y axis label.

    Returns:
        The path written.
    """
    Figure = _matplotlib().Figure
    fig = Figure(figsize=(7.5, 4.2), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    x = np.asarray(frames)
    for number, (label, s) in enumerate(series.items()):
        mean = np.array([np.nan if v is None else v for v in s["mean_difference"]], dtype=float)
        low = np.array([np.nan if c[0] is None else c[0] for c in s["ci95"]], dtype=float)
        high = np.array([np.nan if c[1] is None else c[1] for c in s["ci95"]], dtype=float)
        ax.plot(x, mean, color=f"C{number}", linewidth=1.3, label=label)
        ax.fill_between(x, low, high, color=f"C{number}", alpha=0.2, linewidth=0)
    ax.axhline(0.0, color="black", linewidth=0.8)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("frame")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)
