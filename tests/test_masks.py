"""Voxel masks and skull surfaces: every format round-trips, every bad input names the file and the field."""

from __future__ import annotations

import sys

import h5py
import numpy as np
import pytest

from cortexwarp.errors import CortexwarpError, MeshError
from cortexwarp.masks import MASK_SUFFIXES, MaskError, VoxelMask, load_mask, load_skull_surface

TETRA_FACES = ["3 0 2 1", "3 0 1 3", "3 0 3 2", "3 1 2 3"]


def rotated_anisotropic_affine() -> np.ndarray:
    """Voxels of 0.5 x 1.25 x 2 mm, rotated 30 degrees about z and 20 about x, shifted."""
    a, b = np.radians(30.0), np.radians(20.0)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    affine = np.eye(4)
    affine[:3, :3] = rz @ rx @ np.diag([0.5, 1.25, 2.0])
    affine[:3, 3] = [-12.5, 7.0, 3.25]
    return affine


def label_image() -> np.ndarray:
    """A (5, 6, 7) int16 segmentation with labels 0 (free), 1, 2 and 3, no two axes alike."""
    rng = np.random.default_rng(7)
    image = rng.integers(0, 4, size=(5, 6, 7)).astype(np.int16)
    image[0, 0, 0], image[4, 5, 6] = 0, 3
    return image


def write_npz(path, **arrays):
    np.savez(path, **arrays)
    return path


def write_h5(path, image, affine, where="dataset"):
    with h5py.File(path, "w") as f:
        ds = f.create_dataset("mask", data=image)
        if where in ("dataset", "both"):
            ds.attrs["affine"] = affine
        if where in ("root", "both"):
            f.attrs["affine"] = affine
    return path


def write_nifti(path, image, affine):
    nibabel = pytest.importorskip("nibabel")
    nibabel.save(nibabel.Nifti1Image(image, affine), str(path))
    return path


def write_mask(path, image, affine):
    """Write ``image`` with ``affine`` in the format of ``path``'s name; returns the affine to pass."""
    name = str(path)
    if name.endswith(".npy"):
        np.save(path, image)
        return affine
    if name.endswith(".npz"):
        write_npz(path, mask=image, affine=affine)
    elif name.endswith((".h5", ".hdf5")):
        write_h5(path, image, affine)
    elif name.endswith((".mgz", ".mgh")):
        nibabel = pytest.importorskip("nibabel")
        nibabel.save(nibabel.MGHImage(image.astype(np.int32), affine), str(path))
    else:
        write_nifti(path, image, affine)
    return None


def message_of(call, error=MaskError) -> str:
    with pytest.raises(error) as info:
        call()
    message = str(info.value)
    assert "\n" not in message
    return message


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("suffix", MASK_SUFFIXES)
def test_every_format_round_trips(tmp_path, suffix):
    image, affine = label_image(), rotated_anisotropic_affine()
    path = tmp_path / f"seg{suffix}"
    given = write_mask(path, image, affine)
    mask = load_mask(path, affine=given)
    assert isinstance(mask, VoxelMask) and mask.name == str(path)
    assert mask.forbidden.dtype == np.bool_ and mask.forbidden.shape == mask.shape == (5, 6, 7)
    assert np.array_equal(mask.forbidden, image != 0)
    assert mask.affine.dtype == np.float64 and mask.affine.shape == (4, 4)
    # NIfTI and MGH store the affine in float32; the others keep float64 exactly.
    tol = 1e-6 if suffix.startswith((".nii", ".mg")) else 0.0
    assert np.allclose(mask.affine, affine, rtol=0, atol=tol)
    # The centre of voxel (i, j, k) maps back to (i, j, k) through the loaded affine.
    ijk = np.array([[4, 1, 6, 1], [0, 5, 2, 1]], dtype=np.float64)
    back = np.linalg.solve(mask.affine, (affine @ ijk.T)).T
    assert np.allclose(back, ijk, atol=1e-5)
    with pytest.raises(ValueError):
        mask.forbidden[0, 0, 0] = True
    with pytest.raises(ValueError):
        mask.affine[0, 0] = 2.0


@pytest.mark.parametrize("suffix", MASK_SUFFIXES)
def test_labels_pick_the_forbidden_values_in_every_format(tmp_path, suffix):
    image, affine = label_image(), rotated_anisotropic_affine()
    path = tmp_path / f"seg{suffix}"
    given = write_mask(path, image, affine)
    mask = load_mask(path, affine=given, labels=[3, 1])
    assert np.array_equal(mask.forbidden, (image == 1) | (image == 3))
    assert mask.forbidden.sum() == np.count_nonzero(image == 1) + np.count_nonzero(image == 3)


@pytest.mark.parametrize(
    "image",
    [
        np.array([True, False, True, True]).reshape(1, 2, 2),
        np.array([0, 7, -2, 0], dtype=np.int64).reshape(2, 2, 1),
        np.array([0.0, -0.5, 1e-30, 0.0], dtype=np.float32).reshape(1, 1, 4),
        np.array([0, 255, 0, 1], dtype=np.uint8).reshape(4, 1, 1),
    ],
    ids=["bool", "int64", "float32", "uint8"],
)
def test_any_nonzero_voxel_is_forbidden_whatever_the_dtype(tmp_path, image):
    path = write_npz(tmp_path / "m.npz", mask=image, affine=np.eye(4))
    mask = load_mask(path)
    assert np.array_equal(mask.forbidden, image != 0) and mask.forbidden.any() and not mask.forbidden.all()


def test_hdf5_affine_on_the_dataset_or_the_root(tmp_path):
    image, affine = label_image(), rotated_anisotropic_affine()
    for where in ("dataset", "root", "both"):
        mask = load_mask(write_h5(tmp_path / f"{where}.h5", image, affine, where))
        assert np.array_equal(mask.affine, affine) and np.array_equal(mask.forbidden, image != 0)


def test_float_label_image_with_integer_values_takes_labels(tmp_path):
    image = label_image().astype(np.float32)
    mask = load_mask(write_npz(tmp_path / "f.npz", mask=image, affine=np.eye(4)), labels=(2,))
    assert np.array_equal(mask.forbidden, image == 2)


def test_nifti_with_one_volume_on_a_fourth_axis(tmp_path):
    image, affine = label_image(), rotated_anisotropic_affine()
    path = write_nifti(tmp_path / "vol.nii.gz", image[..., None], affine)
    assert np.array_equal(load_mask(path).forbidden, image != 0)
    upper = write_nifti(tmp_path / "UPPER.NII", image, affine)  # the format follows the name, any case
    assert np.array_equal(load_mask(upper).forbidden, image != 0)


def test_voxel_mask_made_directly_is_checked_and_copied():
    forbidden = np.zeros((2, 3, 4), dtype=bool)
    mask = VoxelMask(forbidden, np.eye(4), "made")
    forbidden[0, 0, 0] = True
    assert not mask.forbidden.any() and mask.name == "made"
    assert message_of(lambda: VoxelMask(np.zeros((2, 3), bool), np.eye(4), "m")) == (
        "m: forbidden must be a non-empty 3-D bool array, got bool with shape (2, 3)"
    )
    assert message_of(lambda: VoxelMask(np.zeros((2, 3, 4), np.uint8), np.eye(4), "m")).startswith("m: forbidden must be")
    assert message_of(lambda: VoxelMask(forbidden, np.eye(3), "m")) == "m: affine must be 4 x 4, got (3, 3)"


# --------------------------------------------------------------------------- errors


def test_affine_problems_name_the_file_and_the_field(tmp_path):
    image = label_image()
    m = write_npz(tmp_path / "mask.npz", mask=image, affine=np.eye(4)[:3])
    assert message_of(lambda: load_mask(m)) == f'{m}: array "affine" must be 4 x 4, got (3, 4)'
    bad_row = np.eye(4)
    bad_row[3] = [0, 0, 1, 1]
    cases = {
        "row": (bad_row, "must have the last row 0 0 0 1, got 0 0 1 1"),
        "singular": (np.diag([1.0, 2.0, 0.0, 1.0]), "must have an invertible 3 x 3 part"),
        "flat": (np.array([[1, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "must have an invertible 3 x 3 part"),
        "nan": (np.where(np.eye(4) == 1, np.nan, 0.0), "must be finite"),
        "text": (np.array([["a"] * 4] * 4), "must be a 4 x 4 matrix of numbers"),
    }
    for key, (affine, expected) in cases.items():
        path = write_npz(tmp_path / f"{key}.npz", mask=image, affine=affine)
        assert message_of(lambda: load_mask(path)).startswith(f'{path}: array "affine" {expected}'), key
        h5 = write_h5(tmp_path / f"{key}.h5", image, affine) if key != "text" else None
        if h5 is not None:
            assert message_of(lambda: load_mask(h5)).startswith(f'{h5}: attribute "affine" of dataset "mask" {expected}'), key
        npy = tmp_path / f"{key}.npy"
        np.save(npy, image)
        assert message_of(lambda: load_mask(npy, affine=affine)).startswith(f"{npy}: affine {expected}"), key


def test_image_problems_name_the_file_and_the_field(tmp_path):
    cases = {
        "flat": (np.zeros((4, 4)), "must be 3-D (I x J x K voxels), got shape (4, 4)"),
        "four": (np.zeros((2, 2, 2, 2)), "must be 3-D (I x J x K voxels), got shape (2, 2, 2, 2)"),
        "empty": (np.zeros((3, 0, 2)), "must not be empty, got shape (3, 0, 2)"),
        "text": (np.array(["a"] * 8).reshape(2, 2, 2), "must be boolean, integer or floating-point, got dtype <U1"),
        "nan": (np.array([0, np.nan, np.inf, 1.0]).reshape(1, 2, 2), "has 2 NaN or infinite values; a mask needs finite values"),
    }
    for key, (image, expected) in cases.items():
        npz = write_npz(tmp_path / f"{key}.npz", mask=image, affine=np.eye(4))
        assert message_of(lambda: load_mask(npz)) == f'{npz}: array "mask" {expected}', key
        npy = tmp_path / f"{key}.npy"
        np.save(npy, image)
        assert message_of(lambda: load_mask(npy, affine=np.eye(4))) == f"{npy}: the array {expected}", key
    h5 = write_h5(tmp_path / "flat.h5", np.zeros((4, 4)), np.eye(4))
    assert message_of(lambda: load_mask(h5)) == f'{h5}: dataset "mask" must be 3-D (I x J x K voxels), got shape (4, 4)'
    nii = write_nifti(tmp_path / "four.nii", np.zeros((2, 2, 2, 2), np.uint8), np.eye(4))
    assert message_of(lambda: load_mask(nii)) == f"{nii}: the image must be 3-D (I x J x K voxels), got shape (2, 2, 2, 2)"


def test_missing_arrays_datasets_and_attributes(tmp_path):
    image = label_image()
    npz = write_npz(tmp_path / "a.npz", labels=image, affine=np.eye(4))
    assert message_of(lambda: load_mask(npz)) == (
        f'{npz}: no array "mask"; a .npz mask holds arrays "mask" and "affine"; found: "labels", "affine"'
    )
    npz2 = write_npz(tmp_path / "b.npz", mask=image)
    assert message_of(lambda: load_mask(npz2)).startswith(f'{npz2}: no array "affine"; ')
    h5 = tmp_path / "c.h5"
    with h5py.File(h5, "w") as f:
        f.create_dataset("seg", data=image)
    assert message_of(lambda: load_mask(h5)) == f'{h5}: no dataset "mask" at the file root; found: "seg"'
    with h5py.File(h5, "w") as f:
        f.create_dataset("mask", data=image)
    assert message_of(lambda: load_mask(h5)).startswith(f'{h5}: no attribute "affine" on dataset "mask" or on the file root')
    with h5py.File(h5, "w") as f:
        f.create_dataset("mask", data=image).attrs["affine"] = np.eye(4)
        f.attrs["affine"] = 2 * np.eye(4)
    assert message_of(lambda: load_mask(h5)) == (
        f'{h5}: attribute "affine" differs between dataset "mask" and the file root; keep one'
    )


def test_affine_goes_with_npy_files_only(tmp_path):
    npy = tmp_path / "m.npy"
    np.save(npy, label_image())
    assert message_of(lambda: load_mask(npy)).startswith(f"{npy}: a .npy mask needs an affine (skull.affine")
    npz = write_npz(tmp_path / "m.npz", mask=label_image(), affine=np.eye(4))
    assert message_of(lambda: load_mask(npz, affine=np.eye(4))) == (
        f"{npz}: an affine was given, but a .npz mask carries its own; give an affine only with a .npy mask"
    )


def test_file_problems(tmp_path):
    png = tmp_path / "m.png"
    png.write_bytes(b"x")
    assert message_of(lambda: load_mask(png)) == f"{png}: unknown mask format '.png'; valid: " + ", ".join(MASK_SUFFIXES)
    assert message_of(lambda: load_mask(tmp_path / "none.npz")) == f"{tmp_path / 'none.npz'}: no such file"
    folder = tmp_path / "d.h5"
    folder.mkdir()
    assert message_of(lambda: load_mask(folder)) == f"{folder}: not a file"
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip archive")
    assert message_of(lambda: load_mask(junk)).startswith(f"{junk}: cannot read as NumPy .npz: ")
    junk_h5 = tmp_path / "junk.hdf5"
    junk_h5.write_bytes(b"not hdf5")
    assert message_of(lambda: load_mask(junk_h5)).startswith(f"{junk_h5}: cannot read as HDF5: ")
    zipped = tmp_path / "zipped.npy"
    write_npz(tmp_path / "real.npz", mask=label_image(), affine=np.eye(4))
    zipped.write_bytes((tmp_path / "real.npz").read_bytes())
    assert message_of(lambda: load_mask(zipped, affine=np.eye(4))) == f"{zipped}: is a .npz archive, not a .npy array; name it .npz"
    objects = tmp_path / "objects.npy"
    np.save(objects, np.array([{"a": 1}] * 8, dtype=object).reshape(2, 2, 2), allow_pickle=True)
    assert message_of(lambda: load_mask(objects, affine=np.eye(4))).startswith(f"{objects}: cannot read as NumPy .npy: ")
    assert issubclass(MaskError, CortexwarpError)


def test_label_problems(tmp_path):
    image = label_image()
    npz = write_npz(tmp_path / "seg.npz", mask=image, affine=np.eye(4))
    assert message_of(lambda: load_mask(npz, labels=[2, 9, 11])) == (
        f'{npz}: labels 9, 11 do not occur in array "mask"; labels found: 0, 1, 2, 3'
    )
    many = np.arange(24, dtype=np.int32).reshape(2, 3, 4)
    wide = write_npz(tmp_path / "wide.npz", mask=many, affine=np.eye(4))
    assert message_of(lambda: load_mask(wide, labels=[99])) == (
        f'{wide}: labels 99 do not occur in array "mask"; labels found: 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, ... (24 in all)'
    )
    soft = write_npz(tmp_path / "soft.npz", mask=np.array([0, 0.5, 1, 2.0]).reshape(1, 2, 2), affine=np.eye(4))
    assert message_of(lambda: load_mask(soft, labels=[1])) == (
        f'{soft}: labels need an integer label image, but array "mask" has non-integer values (such as 0.5); '
        "leave labels out to forbid every non-zero voxel"
    )
    binary = write_npz(tmp_path / "binary.npz", mask=image > 1, affine=np.eye(4))
    assert message_of(lambda: load_mask(binary, labels=[1])).startswith(
        f'{binary}: labels need an integer label image, but array "mask" is boolean'
    )
    for bad in ([], [1, 1], [1.5], [True], "1"):
        assert message_of(lambda: load_mask(npz, labels=bad)).startswith(f"{npz}: labels must be a non-empty list of distinct integers")


def test_nifti_without_nibabel_says_what_to_install(tmp_path, monkeypatch):
    path = write_nifti(tmp_path / "seg.nii.gz", label_image(), np.eye(4))
    monkeypatch.setitem(sys.modules, "nibabel", None)  # import nibabel now raises ImportError
    assert message_of(lambda: load_mask(path)) == f"{path}: reading NIfTI masks needs nibabel: pip install 'cortexwarp[nifti]'"


# --------------------------------------------------------------------------- skull surfaces


def write_off(path, faces):
    vertices = ["0 0 0", "1 0 0", "0 1 0", "0 0 1"]
    path.write_text("\n".join(["OFF", f"4 {len(faces)} 0", *vertices, *faces]) + "\n")
    return path


def test_skull_surface_must_be_closed(tmp_path):
    closed = load_skull_surface(write_off(tmp_path / "skull.off", TETRA_FACES))
    assert closed.is_closed and closed.num_triangles == 4 and closed.name == str(tmp_path / "skull.off")
    inward = load_skull_surface(write_off(tmp_path / "inward.off", ["3 0 1 2", "3 0 3 1", "3 0 2 3", "3 1 3 2"]))
    assert np.array_equal(inward.faces, closed.faces)  # normals turned outward
    opened = write_off(tmp_path / "open.off", TETRA_FACES[:3])
    assert message_of(lambda: load_skull_surface(opened), MeshError) == (
        f"{opened}: a skull surface must be closed (every edge in two triangles), but 3 edges lie on its boundary"
    )
    assert message_of(lambda: load_skull_surface(tmp_path / "none.off"), MeshError) == f"{tmp_path / 'none.off'}: no such file"
