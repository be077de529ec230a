"""Every reader fed empty, truncated and random files through the command: one line naming
the file, exit status 2, no traceback, and nothing written."""

from pathlib import Path

import h5py
import meshio
import nibabel
import numpy as np
import pytest
import trimesh

from cortexwarp import cli
from cortexwarp.phantom import make_phantom

KINDS = ("empty", "truncated", "random")


def _meshes(folder: Path) -> dict[str, bytes]:
    """A valid small surface in every mesh format, by file name."""
    m = make_phantom(subdivisions=1)
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    files = {f"cortex.{ext}": tm.export(file_type=ext) for ext in ("ply", "obj", "off", "stl")}
    for ext in ("vtk", "vtu"):
        meshio.write(folder / f"v.{ext}", meshio.Mesh(m.vertices, [("triangle", m.faces)]))
        files[f"cortex.{ext}"] = (folder / f"v.{ext}").read_bytes()
    arrays = [
        nibabel.gifti.GiftiDataArray(m.vertices.astype(np.float32), intent="NIFTI_INTENT_POINTSET"),
        nibabel.gifti.GiftiDataArray(m.faces.astype(np.int32), intent="NIFTI_INTENT_TRIANGLE"),
    ]
    nibabel.save(nibabel.gifti.GiftiImage(darrays=arrays), folder / "v.gii")
    files["cortex.gii"] = (folder / "v.gii").read_bytes()
    nibabel.freesurfer.write_geometry(folder / "lh.v", m.vertices, m.faces)
    files["lh.pial"] = (folder / "lh.v").read_bytes()
    return {name: data.encode() if isinstance(data, str) else data for name, data in files.items()}


def _masks(folder: Path) -> dict[str, bytes]:
    """A valid small mask in every mask format that carries its own affine, by file name."""
    image = np.zeros((6, 6, 6), np.uint8)
    np.savez(folder / "m.npz", mask=image, affine=np.eye(4))
    nibabel.save(nibabel.Nifti1Image(image, np.eye(4)), folder / "m.nii")
    nibabel.save(nibabel.Nifti1Image(image, np.eye(4)), folder / "m.nii.gz")
    with h5py.File(folder / "m.h5", "w") as f:
        f["mask"] = image
        f["mask"].attrs["affine"] = np.eye(4)
    return {f"skull.{ext}": (folder / f"m.{ext}").read_bytes() for ext in ("npz", "nii", "nii.gz", "h5")}


def _spoil(data: bytes, kind: str) -> bytes:
    if kind == "empty":
        return b""
    if kind == "truncated":
        return data[: len(data) // 3]
    return np.random.default_rng(len(data)).bytes(2048)


def _cases(root: Path):
    root.mkdir(exist_ok=True)
    valid = root / "valid"
    valid.mkdir(exist_ok=True)
    meshes, masks = _meshes(valid), _masks(valid)
    np.save(valid / "m.npy", np.full(162, 0.002))
    overlay = (valid / "m.npy").read_bytes()
    scene = b'[mesh.phantom]\nsubdivisions = 1\n[solver]\nframes = 1\nsteps_per_frame = 1\n'
    fit = b'[fit]\nscene = "s.toml"\ntarget = "t.ply"\n'
    sweep = b'[sweep]\nbase = "s.toml"\n[axes]\n"model.growth_rate" = [0.002, 0.004]\n'
    for kind in KINDS:
        folder = root / kind
        folder.mkdir(exist_ok=True)

        def put(name, data):
            (folder / name).write_bytes(_spoil(data, kind))
            return folder / name

        for name, data in meshes.items():
            yield f"mesh {name} {kind}", ["-o", f'mesh.source="{put(name, data)}"'], name
        for name, data in masks.items():
            yield f"mask {name} {kind}", ["-o", "mesh.phantom.subdivisions=1", "-o", f'skull.mask="{put(name, data)}"'], name
        path = put("growth.npy", overlay)
        yield f"overlay .npy {kind}", ["-o", "mesh.phantom.subdivisions=1", "-o", f'model.growth_rate={{ file = "{path}" }}'], "growth.npy"
        if kind != "empty":  # an empty scene file is a valid scene: every default
            yield f"scene {kind}", [put("scene.toml", scene)], "scene.toml"
        yield f"fit {kind}", ["fit", put("fit.toml", fit)], "fit.toml"
        yield f"sweep {kind}", ["sweep", put("sweep.toml", sweep)], "sweep.toml"


def kind_of(label: str) -> str:
    return label.rsplit(" ", 1)[1]


def test_every_reader_reports_a_bad_file_in_one_line(tmp_path, capsys):
    failures = []
    cases = list(_cases(tmp_path / "files"))
    assert len(cases) == 3 * 16 - 1  # 8 mesh formats, 4 mask formats, an overlay, a scene, a fit and a sweep file
    for label, args, name in cases:
        out = tmp_path / "out" / label.replace(" ", "_")
        if args[0] in ("fit", "sweep"):
            argv = [*args, "-q", "--out", out]
        else:
            argv = ["--device", "cpu", "-q", "--out", out, *args]
        try:
            code = cli.main([str(a) for a in argv])
        except BaseException as e:  # noqa: BLE001 - a traceback is the failure this test looks for
            code = f"raised {type(e).__name__}: {e}"
        captured = capsys.readouterr()
        lines = [line for line in captured.err.splitlines() if line.strip()]
        ok = (  # one line; a file missing several required keys gives one line for each
            code == 2
            and (len(lines) == 1 or (lines and kind_of(label) == "empty"))
            and all(line.startswith("cortexwarp: error: ") and name in line for line in lines)
            and "Traceback" not in captured.err
            and not (out.exists() and any(out.iterdir()))
        )
        if not ok:
            failures.append(f"{label}: exit {code}: {captured.err.strip()[:300]}")
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize(
    "name, data, kind",
    [
        ("cortex.stl", np.random.default_rng(0).bytes(3000), "STL"),
        ("skull.npz", b"\x93NUMPY random bytes that are not an archive" * 20, "NumPy .npz"),
    ],
)
def test_corrupt_files_are_called_not_valid_without_misleading_detail(tmp_path, capsys, name, data, kind):
    path = tmp_path / name
    path.write_bytes(data)
    key = "mesh.source" if name.endswith(".stl") else "skull.mask"
    code = cli.main(["--device", "cpu", "-q", "--out", str(tmp_path / "out"), "-o", f'{key}="{path}"'])
    (line,) = capsys.readouterr().err.splitlines()
    assert code == 2 and f"{path}: not a valid {kind} file" in line
    assert "charset_normalizer" not in line and "allow_pickle" not in line
