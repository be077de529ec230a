"""Forbidden regions read from files for the ``[skull]`` scene section.

A voxel mask (:func:`load_mask`) is a 3-D image and an affine that maps a
voxel index (i, j, k, 1) to world coordinates [mm]. The format follows the
file name (case-insensitive):

- ``.npy``: the image alone; the affine is given separately (``skull.affine``).
- ``.npz``: the arrays ``mask`` (the image) and ``affine`` (4 x 4).
- ``.h5`` / ``.hdf5``: the dataset ``mask`` with a 4 x 4 attribute ``affine``,
  set on the dataset or on the file's root group (if both are set they must
  be equal).
- ``.nii`` / ``.nii.gz``: a NIfTI-1 or NIfTI-2 image with the affine of its
  header (nibabel's ``image.affine``: the sform if set, else the qform); needs
  the ``nifti`` extra. Trailing axes of length 1 (a 4-D image holding one
  volume) are dropped.
- ``.mgz`` / ``.mgh``: a FreeSurfer volume (``aseg.mgz``, ``aparc+aseg.mgz``)
  with the vox2ras affine of its header, read like NIfTI.

The image may be boolean, integer or floating-point (finite). Without
``labels`` every non-zero voxel is forbidden; with ``labels`` (a segmentation)
the voxels whose value is one of them. A skull surface
(:func:`load_skull_surface`) is any closed surface that
:meth:`cortexwarp.TriangleMesh.from_file` reads. Every problem raises one
line that names the file and the field. :func:`save_mask` writes a label image
as ``.npz`` or NIfTI, for :func:`load_mask` to read.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import CortexwarpError, MeshError, not_valid

__all__ = ["MASK_SUFFIXES", "MaskError", "VoxelMask", "load_mask", "load_skull_surface", "save_mask"]

#: The file name endings of the mask formats, matched case-insensitively.
MASK_SUFFIXES: tuple[str, ...] = (".npy", ".npz", ".h5", ".hdf5", ".nii", ".nii.gz", ".mgz", ".mgh")

_VALID = ", ".join(MASK_SUFFIXES)

#: Labels found in an image that an error message names, at most.
_SHOWN_LABELS = 10


class MaskError(CortexwarpError):
    """A voxel mask that cannot be used: the message names the file and the field."""


@dataclass(frozen=True, eq=False)
class VoxelMask:
    """A voxel image of forbidden space.

    A point x [mm] lies in the voxel ``round(inverse(affine) @ (x, 1))[:3]``
    (the nearest voxel); it is forbidden when that voxel is True or lies
    outside the image.

    Attributes:
        forbidden: (I, J, K) bool, read-only: True for a forbidden voxel.
        affine: (4, 4) float64, read-only: voxel index (i, j, k, 1) -> world [mm];
            finite, last row 0 0 0 1, invertible 3 x 3 part.
        name: the file the mask was read from (for messages).

    Made directly, the arrays are checked and copied (MaskError when invalid).
    """

    forbidden: np.ndarray
    affine: np.ndarray
    name: str = "<arrays>"

    def __post_init__(self) -> None:
        forbidden = np.asarray(self.forbidden)
        if forbidden.dtype != np.bool_ or forbidden.ndim != 3 or forbidden.size == 0:
            raise MaskError(
                f"{self.name}: forbidden must be a non-empty 3-D bool array, "
                f"got {forbidden.dtype} with shape {forbidden.shape}"
            )
        forbidden = np.array(forbidden, dtype=np.bool_, order="C")
        affine = _checked_affine(self.affine, self.name, "affine")
        forbidden.flags.writeable = False
        object.__setattr__(self, "forbidden", forbidden)
        object.__setattr__(self, "affine", affine)
        object.__setattr__(self, "name", str(self.name))

    @property
    def shape(self) -> tuple[int, int, int]:
        """(I, J, K), the number of voxels along each index axis."""
        return self.forbidden.shape


def _mask_suffix(path: str | os.PathLike) -> str | None:
    """The mask format ending of ``path`` (one of :data:`MASK_SUFFIXES`), or None."""
    name = os.fspath(path)
    name = (name if isinstance(name, str) else os.fsdecode(name)).lower()
    return next((s for s in MASK_SUFFIXES if name.endswith(s)), None)


def _affine_problem(affine: np.ndarray) -> str | None:
    """Why the (4, 4) float64 ``affine`` cannot map voxels to world, or None."""
    if not np.all(np.isfinite(affine)):
        return "must be finite, got a NaN or infinite entry"
    if not np.array_equal(affine[3], [0.0, 0.0, 0.0, 1.0]):
        return "must have the last row 0 0 0 1, got " + " ".join(f"{x:g}" for x in affine[3])
    linear = affine[:3, :3]
    size = float(np.abs(linear).max())
    if size == 0.0 or abs(float(np.linalg.det(linear))) <= 1e-12 * size**3:
        return "must have an invertible 3 x 3 part (voxel axes spanning 3-D space), but it is singular"
    return None


def _checked_affine(affine: Any, name: str, field: str) -> np.ndarray:
    """``affine`` as a read-only (4, 4) float64 array; MaskError naming ``field`` when invalid."""
    array = np.asarray(affine)
    if array.dtype.kind not in "iuf":
        raise MaskError(f"{name}: {field} must be a 4 x 4 matrix of numbers, got {array.dtype} values")
    if array.shape != (4, 4):
        raise MaskError(f"{name}: {field} must be 4 x 4, got {array.shape}")
    array = np.array(array, dtype=np.float64)
    problem = _affine_problem(array)
    if problem:
        raise MaskError(f"{name}: {field} {problem}")
    array.flags.writeable = False
    return array


def _checked_image(image: np.ndarray, name: str, field: str) -> np.ndarray:
    if image.dtype.kind not in "biuf":
        raise MaskError(f"{name}: {field} must be boolean, integer or floating-point, got dtype {image.dtype}")
    if image.ndim != 3:
        raise MaskError(f"{name}: {field} must be 3-D (I x J x K voxels), got shape {image.shape}")
    if image.size == 0:
        raise MaskError(f"{name}: {field} must not be empty, got shape {image.shape}")
    if image.dtype.kind == "f":
        bad = int(np.count_nonzero(~np.isfinite(image)))
        if bad:
            raise MaskError(f"{name}: {field} has {bad} NaN or infinite values; a mask needs finite values")
    return image


def _checked_labels(labels: Any, name: str) -> list[int]:
    values = list(labels) if isinstance(labels, (list, tuple, np.ndarray)) else None
    if (
        not values
        or not all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in values)
        or len(set(int(v) for v in values)) != len(values)
    ):
        raise MaskError(f"{name}: labels must be a non-empty list of distinct integers, got {labels!r}")
    return [int(v) for v in values]


def _forbidden(image: np.ndarray, labels: Any, name: str, field: str) -> np.ndarray:
    """The (I, J, K) bool forbidden voxels of a checked image."""
    if labels is None:
        return image != 0
    wanted = _checked_labels(labels, name)
    if image.dtype.kind == "b":
        raise MaskError(
            f"{name}: labels need an integer label image, but {field} is boolean; "
            "leave labels out to forbid every True voxel"
        )
    if image.dtype.kind == "f":
        fractional = image[image != np.round(image)]
        if fractional.size:
            raise MaskError(
                f"{name}: labels need an integer label image, but {field} has non-integer values "
                f"(such as {float(fractional[0]):g}); leave labels out to forbid every non-zero voxel"
            )
    found = np.unique(image)
    missing = [v for v in wanted if not np.any(found == v)]
    if missing:
        shown = ", ".join(f"{v:g}" for v in found[:_SHOWN_LABELS].tolist())
        more = f", ... ({found.size} in all)" if found.size > _SHOWN_LABELS else ""
        raise MaskError(
            f"{name}: labels {', '.join(str(v) for v in missing)} do not occur in {field}; "
            f"labels found: {shown}{more}"
        )
    return np.isin(image, wanted)


# --- readers: each returns (image, its field name, affine or None, the affine's field name) ---


def _read_npy(path: Path, name: str):
    with open(path, "rb") as stream:  # closed also where numpy fails on it
        image = np.load(stream, allow_pickle=False)
        if not isinstance(image, np.ndarray):
            raise MaskError(f"{name}: is a .npz archive, not a .npy array; name it .npz")
    return image, "the array", None, "affine"


def _read_npz(path: Path, name: str):
    with open(path, "rb") as stream, np.load(stream, allow_pickle=False) as archive:
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise MaskError(f"{name}: is a .npy array, not a .npz archive of arrays mask and affine")
        missing = [a for a in ("mask", "affine") if a not in archive.files]
        if missing:
            found = ", ".join(f'"{a}"' for a in archive.files) or "none"
            raise MaskError(f'{name}: no array "{missing[0]}"; a .npz mask holds arrays "mask" and "affine"; found: {found}')
        return archive["mask"], 'array "mask"', archive["affine"], 'array "affine"'


def _read_hdf5(path: Path, name: str):
    import h5py

    with h5py.File(path, "r") as file:
        dataset = file.get("mask")
        if not isinstance(dataset, h5py.Dataset):
            found = ", ".join(f'"{k}"' for k in file.keys()) or "none"
            raise MaskError(f'{name}: no dataset "mask" at the file root; found: {found}')
        on_dataset, on_root = "affine" in dataset.attrs, "affine" in file.attrs
        if not (on_dataset or on_root):
            raise MaskError(f'{name}: no attribute "affine" on dataset "mask" or on the file root; one of them must hold the 4 x 4 affine')
        if on_dataset and on_root:
            a, b = np.asarray(dataset.attrs["affine"]), np.asarray(file.attrs["affine"])
            if a.shape != b.shape or not np.array_equal(a, b):
                raise MaskError(f'{name}: attribute "affine" differs between dataset "mask" and the file root; keep one')
        field = 'attribute "affine" of dataset "mask"' if on_dataset else 'attribute "affine" of the file root'
        affine = np.asarray(dataset.attrs["affine"] if on_dataset else file.attrs["affine"])
        return dataset[()], 'dataset "mask"', affine, field


def _nibabel(name: str):
    from .optional import require

    try:
        return require("nibabel", f"{name}: reading NIfTI masks")
    except CortexwarpError as e:
        raise MaskError(str(e)) from None


def _read_nifti(path: Path, name: str):
    nibabel = _nibabel(name)
    image = nibabel.load(path)
    if not isinstance(image, (nibabel.Nifti1Image, nibabel.Nifti2Image, nibabel.MGHImage)):
        raise MaskError(f"{name}: not a NIfTI or FreeSurfer MGH image")
    data = np.asanyarray(image.dataobj)
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    return data, "the image", image.affine, "the header's affine"


_READERS = {
    ".npy": (_read_npy, "NumPy .npy"),
    ".npz": (_read_npz, "NumPy .npz"),
    ".h5": (_read_hdf5, "HDF5"),
    ".hdf5": (_read_hdf5, "HDF5"),
    ".nii": (_read_nifti, "NIfTI"),
    ".nii.gz": (_read_nifti, "NIfTI"),
    ".mgz": (_read_nifti, "FreeSurfer MGH"),
    ".mgh": (_read_nifti, "FreeSurfer MGH"),
}


def load_mask(path: str | os.PathLike, *, affine: Any = None, labels: Any = None) -> VoxelMask:
    """Read a voxel mask of forbidden space.

    Args:
        path: the image file, one of the formats of :data:`MASK_SUFFIXES`; it becomes
            :attr:`VoxelMask.name`.
        affine: (4, 4) voxel index -> world [mm]; required for a ``.npy`` file and
            an error for the other formats, which carry their own.
        labels: label values whose voxels are forbidden (integers, each occurring
            in the image; the image must hold integer values); None: every
            non-zero voxel.

    Raises:
        MaskError: one line naming the file and the field (an unknown format, a
            missing file, array or attribute, a bad shape, dtype or affine, labels
            that do not occur).
    """
    name = os.fspath(path)
    name = name if isinstance(name, str) else os.fsdecode(name)
    path = Path(name)
    suffix = _mask_suffix(name)
    if suffix is None:
        raise MaskError(f"{name}: unknown mask format {path.suffix or '(no extension)'!r}; valid: {_VALID}")
    if not path.exists():
        raise MaskError(f"{name}: no such file")
    if not path.is_file():
        raise MaskError(f"{name}: not a file")
    if suffix == ".npy" and affine is None:
        raise MaskError(f"{name}: a .npy mask needs an affine (skull.affine: the 4 x 4 voxel index -> world matrix [mm])")
    if suffix != ".npy" and affine is not None:
        raise MaskError(f"{name}: an affine was given, but a {suffix} mask carries its own; give an affine only with a .npy mask")
    reader, label = _READERS[suffix]
    try:
        image, image_field, file_affine, affine_field = reader(path, name)
    except MaskError:
        raise
    except Exception as exc:  # any failure of a reader means the file is unreadable
        raise MaskError(not_valid(name, label, exc)) from exc
    checked_affine = _checked_affine(affine if suffix == ".npy" else file_affine, name, affine_field)
    image = _checked_image(np.asarray(image), name, image_field)
    return VoxelMask(_forbidden(image, labels, name, image_field), checked_affine, name)


def save_mask(path: str | os.PathLike, labels: np.ndarray, affine: np.ndarray) -> None:
    """Write a label image ``labels`` (I, J, K) with its (4, 4) voxel index -> world [mm] ``affine``
    as a file that :func:`load_mask` reads, by its name: ``.npz`` (arrays ``mask`` and ``affine``)
    or ``.nii`` / ``.nii.gz`` (a NIfTI-1 label image in mm; needs the ``nifti`` extra). Raises
    CortexwarpError naming the file for another ending or without nibabel."""
    name = os.fspath(path)
    lower = name.lower()
    if lower.endswith(".npz"):
        np.savez_compressed(name, mask=labels, affine=affine)
    elif lower.endswith((".nii", ".nii.gz")):
        from .optional import require

        nibabel = require("nibabel", f"{name}: writing NIfTI")
        image = nibabel.Nifti1Image(np.asarray(labels), np.asarray(affine))
        image.header.set_xyzt_units("mm")
        image.header.set_intent("label")
        image.set_qform(np.asarray(affine), code=1)
        image.set_sform(np.asarray(affine), code=1)
        nibabel.save(image, name)
    else:
        raise CortexwarpError(f"{name}: unknown mask file type; valid: .npz, .nii, .nii.gz")


def load_skull_surface(path: str | os.PathLike):
    """Read a closed skull surface (outside it is forbidden) as a :class:`~cortexwarp.TriangleMesh`.

    Any format :meth:`cortexwarp.TriangleMesh.from_file` reads; its normals point
    outward (inward ones are flipped when it is read). Raises MeshError naming
    the file for an unreadable or invalid surface, and for one that is not closed.
    """
    from .mesh import TriangleMesh

    mesh = TriangleMesh.from_file(path)
    if not mesh.is_closed:
        open_edges = int(np.count_nonzero(mesh.topology.edge_triangles[:, 1] < 0))
        raise MeshError(
            f"{mesh.name}: a skull surface must be closed (every edge in two triangles), "
            f"but {open_edges} edges lie on its boundary"
        )
    return mesh
