"""``cortexwarp show RUN``: a movie or a picture of a run folder, drawn with the project's ray
caster (:mod:`cortexwarp.render`), with a colour bar and the frame number and time burned in.

GIF and PNG need nothing beyond cortexwarp's own dependencies (Pillow, which matplotlib
brings); MP4 needs the ``video`` extra (imageio with imageio-ffmpeg).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import CortexwarpError

__all__ = ["COLORS", "show", "main"]

COLORS = ("mean_curvature", "gaussian_curvature", "displacement")
"""What colours the surface: a per-vertex curvature of the run, or the distance each vertex
has moved from frame 0 [mm]."""
_UNITS = {"mean_curvature": "H [1/mm]", "gaussian_curvature": "K [1/mm^2]", "displacement": "|x - x0| [mm]"}
_FORMATS = (".gif", ".mp4", ".png")
BAR_WIDTH = 90
"""Pixels on the right of each frame for the colour bar and its labels."""


def _pillow():
    from PIL import Image, ImageDraw, ImageFont  # Pillow comes with matplotlib, a dependency

    return Image, ImageDraw, ImageFont


@dataclass(frozen=True)
class _Look:
    """What every frame of a movie shares, so that frames line up and colours compare."""

    center: np.ndarray
    extent: float
    value_range: tuple[float, float]
    cmap: object


def parse_frames(text: str | None, count: int) -> range:
    """``"A:B"`` (Python slice rules: B excluded, negatives from the end, either side may be
    left out; ``"A:B:S"`` every S-th), or one frame ``"N"``; None: every frame."""
    if text is None:
        return range(count)
    parts = text.split(":")
    try:
        numbers = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        numbers = None
    if numbers is None or len(parts) > 3 or (len(parts) == 1 and numbers[0] is None):
        raise CortexwarpError(f"--frames: {text!r} is not A:B, A:B:S or N (whole numbers, e.g. 0:200 or -1)")
    if len(numbers) == 1:
        n = numbers[0]
        selected = range(count)[n : n + 1 if n != -1 else None]
    else:
        if len(numbers) == 3 and numbers[2] is not None and numbers[2] <= 0:
            raise CortexwarpError(f"--frames: the step of {text!r} must be a positive whole number")
        selected = range(count)[slice(*numbers)]
    if not selected:
        raise CortexwarpError(f"--frames: {text!r} selects no frame; the run has frames 0 to {count - 1}")
    return selected


def _values(run, color: str, frame: int) -> np.ndarray:
    if color == "displacement":
        return np.linalg.norm(run.positions[frame].astype(np.float64) - run.positions[0], axis=1)
    return run.fields[color][frame]


def _look(run, color: str, frames: range) -> _Look:
    from .render import FRAME_MARGIN, _COLOUR_MAPS

    first, last = run.positions[frames[0]].astype(np.float64), run.positions[frames[-1]].astype(np.float64)
    both = np.concatenate([first, last])
    lo, hi = both.min(axis=0), both.max(axis=0)
    center = 0.5 * (lo + hi)
    extent = FRAME_MARGIN * float(np.linalg.norm(both - center, axis=1).max())
    values = _values(run, color, frames[-1])
    finite = np.abs(values[np.isfinite(values)])
    top = float(np.percentile(finite, 98.0)) if finite.size else 0.0
    top = top if top > 0.0 else 1.0
    if color == "displacement":  # a magnitude: the white-to-red half of the diverging map
        table = _COLOUR_MAPS["coolwarm"]
        return _Look(center, extent, (0.0, top), table[len(table) // 2 :])
    return _Look(center, extent, (-top, top), "coolwarm")


def _frame_image(run, frame: int, color: str, view: str, look: _Look, size: tuple[int, int], device: str | None):
    """One frame as a (height, width + BAR_WIDTH, 3) uint8 image with its bar and caption."""
    from .render import colorbar, render

    width, height = size
    surface = render(
        run.positions[frame], run.faces, _values(run, color, frame), camera=view, width=width, height=height,
        extent=look.extent, center=look.center, value_range=look.value_range, cmap=look.cmap, device=device,
    )
    image = np.full((height, width + BAR_WIDTH, 3), 255, dtype=np.uint8)
    image[:, :width] = surface
    bar_height = max(2, height // 2)
    top = (height - bar_height) // 2
    image[top : top + bar_height, width + 10 : width + 30] = colorbar(cmap=look.cmap, width=20, height=bar_height)
    Image, ImageDraw, ImageFont = _pillow()
    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture)
    size = max(12, height // 32)
    font = ImageFont.load_default(size=size)
    low, high = look.value_range
    draw.text((8, 6), f"frame {frame}   t = {run.times[frame]:.6g}", fill=(0, 0, 0), font=font)
    draw.text((width + 6, max(0, top - 2 * size - 4)), _UNITS[color], fill=(0, 0, 0), font=font)
    draw.text((width + 34, top - size // 2), f"{high:.3g}", fill=(0, 0, 0), font=font)
    draw.text((width + 34, top + bar_height - size // 2), f"{low:.3g}", fill=(0, 0, 0), font=font)
    return np.asarray(picture)


def show(
    run_folder,
    out=None,
    *,
    frames: str | None = None,
    color: str = "mean_curvature",
    view: str = "lateral",
    size: tuple[int, int] = (640, 480),
    fps: int = 20,
    device: str | None = None,
) -> Path:
    """Render a run folder to ``out`` (``.gif``, ``.mp4`` or ``.png``); return its path.

    Args:
        run_folder: the run folder (read with :func:`cortexwarp.open_run`).
        out: the file; None: ``fold.gif`` in the run folder. A PNG holds one frame: the
            last one selected.
        frames: which frames, as :func:`parse_frames` reads them; None: all.
        color: one of :data:`COLORS`.
        view: a camera preset of :data:`cortexwarp.render.CAMERAS`.
        size: (width, height) of the surface's part of each frame [pixels]; the colour bar
            adds :data:`BAR_WIDTH` on the right.
        fps: frames per second of a GIF or MP4.
        device: the ray caster's Warp device; None: CUDA if available, else the CPU.

    Every frame uses the same camera centre and extent (those that hold the first and the
    last frame selected) and the same colour range (from the last frame: symmetric
    +- the 98th percentile of |value| for curvatures, 0 to its 98th percentile for displacement).
    """
    from .output import open_run
    from .render import CAMERAS

    if color not in COLORS:
        raise CortexwarpError(f"--color: unknown {color!r}; valid: {', '.join(COLORS)}")
    if view not in CAMERAS:
        raise CortexwarpError(f"--view: unknown {view!r}; valid: {', '.join(CAMERAS)}")
    out = Path(run_folder) / "fold.gif" if out is None else Path(out)
    kind = out.suffix.lower()
    if kind not in _FORMATS:
        raise CortexwarpError(f"--out: {out.name}: unknown file type; valid: {', '.join(_FORMATS)}")
    writer = None
    if kind == ".mp4":
        from .optional import require

        imageio = require("imageio", "writing MP4")
        require("imageio_ffmpeg", "writing MP4")
    with open_run(run_folder) as run:
        if len(run) == 0 or run.positions is None:
            raise CortexwarpError(f"{run.path}: the run has no frame to show")
        if color != "displacement" and color not in run.fields:
            raise CortexwarpError(f"--color: {run.path} has no per-vertex {color}; valid: {', '.join(COLORS)}")
        selected = parse_frames(frames, len(run))
        if kind == ".png":
            selected = selected[-1:]
        look = _look(run, color, selected)
        images = (_frame_image(run, f, color, view, look, size, device) for f in selected)
        try:
            if kind == ".png":
                from .render import write_png

                write_png(out, next(images))
            elif kind == ".gif":
                Image, _, _ = _pillow()
                pictures = [Image.fromarray(image).quantize(colors=255, method=Image.Quantize.FASTOCTREE) for image in images]
                pictures[0].save(out, save_all=True, append_images=pictures[1:], duration=round(1000 / fps), loop=0)
            else:
                writer = imageio.get_writer(out, fps=fps, codec="libx264", quality=8, macro_block_size=16)
                for image in images:
                    writer.append_data(_even(image))
        except OSError as e:
            raise CortexwarpError(f"{out}: cannot write: {e.strerror or e}") from None
        finally:
            if writer is not None:
                writer.close()
    return out


def _even(image: np.ndarray) -> np.ndarray:
    """Pad to a multiple of 16 pixels each way (what H.264 encoders want), white."""
    h, w = image.shape[:2]
    padded = np.full((-(-h // 16) * 16, -(-w // 16) * 16, 3), 255, dtype=np.uint8)
    padded[:h, :w] = image
    return padded


def _parser() -> argparse.ArgumentParser:
    from .render import CAMERAS

    parser = argparse.ArgumentParser(
        prog="cortexwarp show",
        description="Render a run folder as a movie (GIF, MP4) or a picture (PNG) with the project's ray caster.",
        epilog="MP4 needs the video extra: pip install 'cortexwarp[video]'. exit status: 0 done, 2 bad input",
    )
    parser.add_argument("run", metavar="RUN", help="the run folder")
    parser.add_argument("--out", metavar="FILE", help="fold.gif, fold.mp4 or frame.png (default: RUN/fold.gif)")
    parser.add_argument("--frames", metavar="A:B", help="frames A to B-1 (A:B:S every S-th; N one frame; default: all)")
    parser.add_argument("--color", default="mean_curvature", choices=COLORS, help="what colours the surface")
    parser.add_argument("--view", default="lateral", choices=tuple(CAMERAS), help="camera preset")
    parser.add_argument("--size", default="640x480", metavar="WxH", help="surface image size in pixels (default 640x480)")
    parser.add_argument("--fps", type=int, default=20, help="frames per second of a movie (default 20)")
    parser.add_argument("--device", metavar="DEVICE", help="cpu, cuda or cuda:N for the ray caster (default: cuda if available)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """``cortexwarp show``; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        try:
            width, height = (int(v) for v in args.size.lower().split("x"))
            if width < 16 or height < 16:
                raise ValueError
        except ValueError:
            raise CortexwarpError(f"--size: {args.size!r} is not WxH with both at least 16, e.g. 640x480") from None
        if args.fps < 1:
            raise CortexwarpError(f"--fps: must be at least 1, got {args.fps}")
        out = show(
            args.run, args.out, frames=args.frames, color=args.color, view=args.view, size=(width, height),
            fps=args.fps, device=args.device,
        )
    except CortexwarpError as e:
        print(f"cortexwarp show: error: {e}", file=sys.stderr)
        return e.exit_code
    print(f"wrote {out}")
    return 0
