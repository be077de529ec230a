"""``python -m cortexwarp phantom --out DIR``: write the phantom's surface, its masks and a scene.

The files, in DIR (``docs/phantom.md``):

- ``cortex.ply``, ``cortex.vtu``: the cortical surface (:func:`cortexwarp.make_phantom`), mm;
- ``masks.npz`` (arrays ``mask``, uint8 labels, and ``affine``) and, with the ``nifti``
  extra, ``masks.nii.gz``: the skull and deep tissues (:func:`cortexwarp.phantom.make_phantom_masks`);
- ``labels.json``: label value -> name;
- ``scene.toml``: the phantom from these files in its skull, self-intersection on.

Exit status: 0 written, 2 bad arguments or a file that cannot be written (one line).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

from .errors import CortexwarpError

__all__ = ["main"]

DEFAULT_SUBDIVISIONS = 5
DEFAULT_CARRYING_CAPACITY = 3.0
"""The scene defaults' resolution and carrying capacity k [mm^2], the pair the scene's parameters are set for."""

#: File formats the command can write: ``--format`` values and the file each gives.
FORMATS = {"ply": "cortex.ply", "vtu": "cortex.vtu", "npz": "masks.npz", "nifti": "masks.nii.gz"}

_NIFTI_MISSING = "needs the nifti extra: pip install 'cortexwarp[nifti]'"


class _Parser(argparse.ArgumentParser):
    """Bad arguments raise CortexwarpError (one line, exit 2) instead of printing the usage."""

    def error(self, message: str):
        raise CortexwarpError(f"phantom: {message} (see 'cortexwarp phantom --help')")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="cortexwarp phantom",
        description="Write the fetal-brain phantom: its cortical surface (PLY, VTU), the voxel masks of "
        "its skull and deep tissues (NPZ, NIfTI), labels.json and a scene.toml that runs it in its skull.",
        epilog="exit status: 0 written, 2 bad arguments or a file that cannot be written",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write into (created if missing)")
    parser.add_argument("--subdivisions", type=int, default=DEFAULT_SUBDIVISIONS, metavar="N",
                        help="icosphere level, 0 to 9: 20 * 4^N triangles (default 5: 20,480)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the smooth shape variation, >= 0 (default 0)")
    parser.add_argument("--voxel", type=float, default=1.0, metavar="MM", help="voxel edge of the masks [mm] (default 1)")
    parser.add_argument("--skull-gap", type=float, default=3.0, metavar="MM",
                        help="distance from the cortex to the skull's inner boundary [mm] (default 3)")
    parser.add_argument("--format", default=None, metavar="LIST",
                        help="comma-separated files to write, from ply, vtu, npz, nifti "
                        "(default: all; nifti only where nibabel is installed)")
    parser.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    return parser


def _formats(text: str | None) -> tuple[list[str], list[str]]:
    """The formats to write and the lines saying which were left out."""
    nibabel = importlib.util.find_spec("nibabel") is not None
    if text is None:
        chosen = [f for f in FORMATS if f != "nifti" or nibabel]
        skipped = [] if nibabel else [f"{FORMATS['nifti']}: not written ({_NIFTI_MISSING})"]
        return chosen, skipped
    chosen = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [f for f in chosen if f not in FORMATS]
    if unknown or not chosen or len(set(chosen)) != len(chosen):
        raise CortexwarpError(
            f"phantom: --format: must be distinct values from {', '.join(FORMATS)}, comma-separated, got {text!r}"
        )
    if not {"ply", "vtu"} & set(chosen) or not {"npz", "nifti"} & set(chosen):
        raise CortexwarpError(
            f"phantom: --format: needs a surface (ply or vtu) and a mask (npz or nifti) for scene.toml, got {text!r}"
        )
    if "nifti" in chosen and not nibabel:
        raise CortexwarpError(f"phantom: --format nifti {_NIFTI_MISSING}")
    return [f for f in FORMATS if f in chosen], []


def _check(args: argparse.Namespace) -> None:
    if not 0 <= args.subdivisions <= 9:
        raise CortexwarpError(f"phantom: --subdivisions: must be an integer in [0, 9], got {args.subdivisions}")
    if args.seed < 0:
        raise CortexwarpError(f"phantom: --seed: must be an integer >= 0, got {args.seed}")
    if not (args.voxel > 0 and args.voxel < float("inf")):
        raise CortexwarpError(f"phantom: --voxel: must be a number > 0 [mm], got {args.voxel:g}")
    if not (args.skull_gap >= args.voxel and args.skull_gap < float("inf")):
        raise CortexwarpError(
            f"phantom: --skull-gap: must be a number >= --voxel ({args.voxel:g} mm) so that the cortex "
            f"lies in free voxels, got {args.skull_gap:g}"
        )


def _scene_text(surface: str, mask: str, args: argparse.Namespace) -> str:
    return f"""# The fetal-brain phantom in its skull, read from the files beside this scene, as an
# MRI segmentation would be: the cortical plate ({surface}) and a label image ({mask};
# labels.json names the labels). Every non-zero label is forbidden space: the skull
# ({args.skull_gap:g} mm outside the cortex), the lateral ventricles, basal ganglia and thalami.
# Every key not set here has its default: the parameters of the paper, 200 frames of
# 100 steps at dt = 0.05. Reference: docs/phantom.md, docs/scene-format.md.
#
# Written by: cortexwarp phantom --subdivisions {args.subdivisions} --seed {args.seed} --voxel {args.voxel:g} --skull-gap {args.skull_gap:g}
#
#   python -m cortexwarp scene.toml

[mesh]
source = "{surface}"          # relative to this file

[skull]
mask = "{mask}"

[self_intersection]
enabled = true
{_model_section(args.subdivisions)}"""


def _model_section(subdivisions: int) -> str:
    """``[model]`` for a phantom of another resolution than the default: the carrying capacity
    k is an area per triangle, so it scales with the triangles' area (4 times larger per level
    fewer) to keep the growth the default scene has (k about 5 times the initial mean area);
    with the default's k = 3 mm^2 a coarse phantom would shrink instead of folding."""
    if subdivisions == DEFAULT_SUBDIVISIONS:
        return ""
    k = DEFAULT_CARRYING_CAPACITY * 4.0 ** (DEFAULT_SUBDIVISIONS - subdivisions)
    return f"""
[model]
carrying_capacity = {k:g}   # mm^2 per triangle: {DEFAULT_CARRYING_CAPACITY:g} at --subdivisions {DEFAULT_SUBDIVISIONS}, x4 per level fewer
"""


def _write(out: Path, args: argparse.Namespace, formats: list[str]) -> list[Path]:
    import meshio

    from .phantom import MASK_LABELS, make_phantom, make_phantom_masks

    mesh = make_phantom(subdivisions=args.subdivisions, seed=args.seed)
    masks = make_phantom_masks(seed=args.seed, voxel=args.voxel, skull_gap=args.skull_gap)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    surface = meshio.Mesh(mesh.vertices, [("triangle", mesh.faces)])
    for fmt in formats:
        path = out / FORMATS[fmt]
        if fmt == "ply":
            meshio.write(path, surface, file_format="ply", binary=True)
        elif fmt == "vtu":
            meshio.write(path, surface, file_format="vtu")
        else:
            masks.save(path)
        written.append(path)
    labels = out / "labels.json"
    labels.write_text(json.dumps({str(k): v for k, v in MASK_LABELS.items()}, indent=2) + "\n")
    scene = out / "scene.toml"
    surface_file = FORMATS["ply" if "ply" in formats else "vtu"]
    mask_file = FORMATS["npz" if "npz" in formats else "nifti"]
    scene.write_text(_scene_text(surface_file, mask_file, args))
    return written + [labels, scene]


def main(argv: list[str]) -> int:
    """Run ``cortexwarp phantom`` with ``argv`` (the arguments after ``phantom``); return the exit status."""
    from . import signals

    with signals.handled():
        try:
            return _main(argv)
        except KeyboardInterrupt as e:
            return signals.report(e, command="cortexwarp phantom", where="; the files it was writing may be incomplete")


def _main(argv: list[str]) -> int:
    try:
        try:
            args = _parser().parse_args(argv)
        except SystemExit as e:  # --help
            return int(e.code or 0)
        _check(args)
        formats, skipped = _formats(args.format)
        out = Path(args.out).expanduser()
        try:
            written = _write(out, args, formats)
        except OSError as e:
            where = e.filename if e.filename is not None else out
            raise CortexwarpError(f"{where}: cannot write: {e.strerror or e}") from None
    except CortexwarpError as e:
        print(f"cortexwarp: error: {e}", file=sys.stderr)
        return e.exit_code
    if not args.quiet:
        for path in written:
            print(path)
        for line in skipped:
            print(line)
    return 0
