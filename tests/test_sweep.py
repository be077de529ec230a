"""Sweeps on a local Dask cluster of two CPU workers: each member's folder is the single run of its
scene bit for bit, a failing member is reported while the others finish, a killed worker's member
is run again, --resume runs only what is missing; bad sweep files exit 2 with one line each."""

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp import sweeps as S

distributed = pytest.importorskip("distributed")

BASE = """
[mesh.phantom]
subdivisions = 1

[solver]
frames = 3
steps_per_frame = 5

[output]
formats = []
"""

GRID = """
[sweep]
base = "base.toml"
[axes]
"model.growth_rate" = [0.002, 0.004]
"mesh.phantom.seed" = [0, 1]
"""


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def grid(dask_cluster, tmp_path_factory):
    """A 2 x 2 grid swept once on the cluster, two members per task (each task one batch of
    worlds): (sweep folder, result, sweep file)."""
    folder = tmp_path_factory.mktemp("grid")
    _write(folder, "base.toml", BASE)
    path = _write(folder, "grid.toml", GRID)
    result = cw.sweep(path, folder / "out", scheduler=dask_cluster[0].scheduler_address, batch=2, figures=True)
    return folder / "out", result, path


def _positions(folder: Path) -> np.ndarray:
    with h5py.File(folder / "frames.h5", "r") as f:
        return f["frames/positions"][()]


def test_each_member_is_its_single_run_bit_for_bit(grid, tmp_path):
    out, result, path = grid
    sweep = S.load_sweep(path)
    assert [m.name for m in sweep.members] == [
        "growth_rate=0.002,seed=0", "growth_rate=0.002,seed=1", "growth_rate=0.004,seed=0", "growth_rate=0.004,seed=1"]
    assert result.done == 4 and result.failed == 0 and result.computed == 4
    with open(out / "sweep.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(out / "members" / rows[0]["member"] / "measures.csv", newline="") as f:
        measure_names = next(csv.reader(f))[3:]
    assert list(rows[0])[:4] == ["member", "status", "model.growth_rate", "mesh.phantom.seed"]
    assert list(rows[0])[4:4 + len(measure_names)] == measure_names
    # Both workers ran members.
    assert len({row["worker"] for row in rows}) == 2
    for member, row in zip(sweep.members, rows):
        assert row["member"] == member.name and row["status"] == "done"
        if member not in (sweep.members[0], sweep.members[-1]):
            continue  # two single runs cover both workers' first and second members
        folder = out / "members" / member.name
        single = cw.run(member.scene(), out=tmp_path / member.name, device="cpu")
        assert np.array_equal(_positions(folder), _positions(single.out))
        assert (folder / "measures.csv").read_bytes() == (single.out / "measures.csv").read_bytes()
        assert float(row["model.growth_rate"]) == member.values["model.growth_rate"]
        assert int(row["mesh.phantom.seed"]) == member.values["mesh.phantom.seed"]
        for name in measure_names:
            assert float(row[name]) == single.measures[name]
    info = json.loads((out / "sweep.json").read_text())
    assert info["sweep"]["axes"] == {"model.growth_rate": [0.002, 0.004], "mesh.phantom.seed": [0, 1]}
    assert [m["name"] for m in info["sweep"]["members"]] == [m.name for m in sweep.members]
    assert info["versions"]["distributed"] == distributed.__version__
    assert (out / "sweep.parquet").is_file() == (pytest.importorskip("pyarrow") is not None)
    assert (out / "figures" / "model.growth_rate.png").stat().st_size > 10_000
    assert (out / "figures" / "contact_sheet.png").stat().st_size > 10_000
    assert not (out / "figures" / "mesh.phantom.seed.png").exists()  # seeds are repeats, not a variable


def test_resume_after_an_interrupt_runs_only_what_is_missing(grid, dask_cluster, tmp_path):
    out, _, path = grid
    names = [m.name for m in S.load_sweep(path).members]
    with pytest.raises(cw.CortexwarpError, match="--resume"):  # a folder that holds a sweep
        cw.sweep(path, out, figures=False)
    # The command with its embedded cluster (one worker), stopped by Ctrl-C after its first member.
    again = tmp_path / "out"
    checkout = str(Path(cw.__file__).resolve().parent.parent)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [checkout, os.environ.get("PYTHONPATH")])))
    proc = subprocess.Popen([sys.executable, "-m", "cortexwarp", "sweep", str(path), "--out", str(again), "--workers", "1", "-q"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    while not any(S._finished(again / "members" / n) for n in names) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == S.EXIT_INTERRUPTED, err
    assert "--resume" in err and "Traceback" not in err
    finished = {n for n in names if S._finished(again / "members" / n)}
    assert 1 <= len(finished) < len(names)
    before = {n: (again / "members" / n / "frames.h5").stat().st_mtime_ns for n in finished}
    seen = []
    result = cw.sweep(path, again, scheduler=dask_cluster[0].scheduler_address, resume=True, figures=False, progress=lambda m, s: seen.append((m, s)))
    assert result.computed == len(names) - len(finished) and result.done == len(names)
    assert {m for m, s in seen if s == "done"} == set(names) - finished
    for n in names:
        if n in finished:
            assert (again / "members" / n / "frames.h5").stat().st_mtime_ns == before[n]
        assert np.array_equal(_positions(again / "members" / n), _positions(out / "members" / n))
    # --overwrite runs again what started before the sweep did, and keeps what it finished itself.
    assert S._finished(again / "members" / names[0], since=time.time() + 5) is None
    assert S._finished(again / "members" / names[0], since=time.time() - 600) is not None


def test_a_member_that_blows_up_is_reported_and_the_rest_finish(dask_cluster, tmp_path, capsys):
    _write(tmp_path, "base.toml", BASE)
    # Stiff springs at twice the explicit stability limit: the second member goes unstable in frame 2.
    path = _write(tmp_path, "zip.toml", """
[sweep]
base = "base.toml"
mode = "zip"
[axes]
"model.elastic_stiffness" = [1.0, 1e3, 2.0]
"solver.dt" = [0.05, 2.0, 0.05]
""")
    # All three in one task: one batch of worlds, in which the failing world stops alone.
    code = S.main([str(path), "--out", str(tmp_path / "out"), "--scheduler", dask_cluster[0].scheduler_address, "--batch", "3", "--quiet"])
    assert code == S.EXIT_FAILED
    with open(tmp_path / "out" / "sweep.csv", newline="") as f:
        rows = {row["member"]: row for row in csv.DictReader(f)}
    bad = "elastic_stiffness=1000.0,dt=2.0"
    assert [rows[n]["status"] for n in rows] == ["done", "failed", "done"]
    assert "frame 2" in rows[bad]["message"] and rows[bad]["area"] == ""
    assert json.loads((tmp_path / "out" / "members" / bad / "run.json").read_text())["status"].startswith("failed")
    err = capsys.readouterr().err
    assert f"member {bad} failed" in err and "Traceback" not in err


def test_a_killed_worker_does_not_lose_the_sweep(dask_cluster, tmp_path):
    local, client = dask_cluster
    _write(tmp_path, "base.toml", BASE.replace("frames = 3", "frames = 30"))
    path = _write(tmp_path, "seeds.toml", '[sweep]\nbase = "base.toml"\n[axes]\n"mesh.phantom.seed" = [0, 1]\n')
    outcome = {}
    thread = threading.Thread(target=lambda: outcome.update(result=cw.sweep(path, tmp_path / "out", scheduler=local.scheduler_address, figures=False)))
    thread.start()
    pids = client.run(os.getpid)
    deadline = time.monotonic() + 120
    victim = None
    while victim is None and time.monotonic() < deadline:  # a worker with a member half done
        for folder in (tmp_path / "out" / "members").glob("*"):
            try:
                running = json.loads((folder / "run.json").read_text())["status"] == "running"
                frames = len((folder / "measures.csv").read_text().splitlines()) - 1
            except (OSError, ValueError, KeyError):
                continue
            if running and frames >= 2:
                busy = [addr for addr, keys in client.processing().items() if keys]
                if busy:
                    victim = busy[0]
                    break
        time.sleep(0.05)
    assert victim is not None, "no member was seen running"
    os.kill(pids[victim], signal.SIGKILL)
    thread.join(timeout=180)
    result = outcome["result"]
    assert result.done == 2 and result.failed == 0
    for row in result.rows:
        info = json.loads((tmp_path / "out" / "members" / row["member"] / "run.json").read_text())
        assert info["status"] == "completed" and info["frames_written"] == 31
    client.wait_for_workers(2, timeout=60)


BAD = {
    "unknown key": ('[sweep]\nbase = "base.toml"\n[axes]\n"model.growth_rat" = [0.002]\n',
                    ['axes.model.growth_rat: unknown scene key; did you mean "model.growth_rate"?']),
    "empty axis": ('[sweep]\nbase = "base.toml"\n[axes]\n"model.growth_rate" = []\n',
                   ["axes.model.growth_rate: empty"]),
    "zip lengths": ('[sweep]\nbase = "base.toml"\nmode = "zip"\n[axes]\n"model.growth_rate" = [0.002, 0.004]\n"mesh.phantom.seed" = [0, 1, 2]\n',
                    ["axes: zip mode needs lists of one length; model.growth_rate has 2, mesh.phantom.seed has 3"]),
    "invalid scenes": ('[sweep]\nbase = "base.toml"\n[axes]\n"model.damping" = [0.5, -1.0]\n"mesh.phantom.seed" = [0, 1]\n',
                       ['axes.model.damping: members "damping=-1.0,seed=0", "damping=-1.0,seed=1": must be a number >= 0']),
    "every problem at once": (
        '[sweep]\nbase = "base.toml"\nmode = "grid"\nsamples = 3\nsead = 1\n[axes]\n"model.growth_rat" = [1]\n"solver.dt" = []\n',
        ['sweep.sead: unknown key; did you mean "seed"?', 'sweep.samples: only valid with mode = "random"',
         "axes.model.growth_rat: unknown scene key", "axes.solver.dt: empty"]),
    "random range": ('[sweep]\nbase = "base.toml"\nmode = "random"\n[axes]\n"model.growth_rate" = { min = 0.004, max = 0.001 }\n',
                     ["sweep.samples: required in random mode", "axes.model.growth_rate: min must be less than max"]),
    "missing base": ('[sweep]\nbase = "nowhere.toml"\n[axes]\n"model.growth_rate" = [0.002]\n',
                     ["sweep.base: scene file not found"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_sweep_files_exit_2_with_one_line_each(case, tmp_path, capsys):
    text, expected = BAD[case]
    _write(tmp_path, "base.toml", BASE)
    path = _write(tmp_path, "bad.toml", text)
    assert S.main([str(path), "--out", str(tmp_path / "out")]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == len(expected), lines
    for line, wanted in zip(lines, expected):
        assert line.startswith(f"cortexwarp: error: {path}: ") and wanted in line, (line, wanted)
    assert not (tmp_path / "out").exists()


def test_modes_and_member_names(tmp_path):
    _write(tmp_path, "base.toml", BASE)
    zipped = S.load_sweep(_write(tmp_path, "z.toml", '[sweep]\nbase = "base.toml"\nmode = "zip"\n[axes]\n'
                                 '"model.growth_rate" = [0.002, 0.004]\n[axes.mesh.phantom]\nradii = [[36, 28, 24], [40, 30, 25.5]]\n'))
    assert [m.name for m in zipped.members] == ["growth_rate=0.002,radii=36-28-24", "growth_rate=0.004,radii=40-30-25.5"]
    assert zipped.members[1].scene().mesh.phantom.radii == (40, 30, 25.5)
    # Axes whose last parts clash are told apart by as many parts as it takes.
    assert S._labels(["skull.ellipsoid.radii", "skull.inner_ellipsoid.radii", "model.growth_rate"]) == {
        "skull.ellipsoid.radii": "ellipsoid.radii", "skull.inner_ellipsoid.radii": "inner_ellipsoid.radii",
        "model.growth_rate": "growth_rate"}
    text = '[sweep]\nbase = "base.toml"\nmode = "random"\nsamples = 5\nseed = 7\n[axes]\n' \
           '"model.growth_rate" = { min = 0.001, max = 0.005 }\n"mesh.phantom.seed" = { min = 0, max = 3 }\n'
    first, again = S.load_sweep(_write(tmp_path, "r.toml", text)), S.load_sweep(tmp_path / "r.toml")
    assert first.members == again.members and len(first.members) == 5
    for i, m in enumerate(first.members):
        assert m.name.startswith(f"{i}-growth_rate=")
        assert 0.001 <= m.values["model.growth_rate"] <= 0.005 and m.values["mesh.phantom.seed"] in range(4)
    other = S.load_sweep(_write(tmp_path, "r2.toml", text.replace("seed = 7", "seed = 8")))
    assert [m.values for m in other.members] != [m.values for m in first.members]


GPUS8 = ["cpu"] + [f"cuda:{i}" for i in range(8)]


def test_the_embedded_cluster_puts_one_worker_on_each_gpu():
    """The cluster layout of issue 22, judged without GPUs: what the embedded cluster would start."""
    every = S._layout(GPUS8, None, None, None, True, cores=2)
    assert (every.kind, every.workers, every.gpus, every.cuda_cluster, every.task_device) == ("cuda", 8, tuple(range(8)), True, "cuda:0")
    chosen = S._layout(GPUS8, None, ["cuda:0", "cuda:2"], None, True, cores=2)
    assert chosen.gpus == (0, 2) and chosen.workers == 2 and chosen.cuda_cluster
    assert S._layout(GPUS8, None, None, 3, True, cores=2).gpus == (0, 1, 2)
    one = S._layout(GPUS8, "cuda:5", None, None, False, cores=2)
    assert one.gpus == (5,) and not one.cuda_cluster and one.task_device == "cuda:5"
    alone = S._layout(GPUS8, None, None, None, False, cores=2)  # no dask-cuda: one GPU, and a note saying why
    assert alone.gpus == (0,) and "pip install dask-cuda" in alone.note
    cpu = S._layout(["cpu"], None, None, None, False, cores=2)
    assert (cpu.kind, cpu.workers, cpu.gpus, cpu.task_device) == ("cpu", 2, None, "cpu")
    assert S._layout(GPUS8, "cpu", None, 3, True, cores=2).workers == 3
    for args, message in [
        ((GPUS8, None, ["cuda:0", "cuda:9"], None, True), "cuda:9 not available"),
        ((GPUS8, None, ["cuda:1", "cuda:1"], None, True), "named twice"),
        ((GPUS8, None, ["cpu"], None, True), "not a GPU"),
        ((GPUS8, None, ["cuda:0", "cuda:1"], 3, True), "--workers: 3, but only 2 GPUs"),
        ((GPUS8, None, ["cuda:0", "cuda:1"], None, False), "pip install dask-cuda"),
        ((GPUS8, "cuda:0", ["cuda:1"], None, True), "give one of them"),
        ((["cpu"], "cuda", None, None, True), "not available"),
        ((["cpu"], None, None, 0, True), "at least 1"),
    ]:
        with pytest.raises(cw.CortexwarpError, match=message):
            S._layout(*args, cores=2)


@pytest.mark.skipif(not S._has_dask_cuda(), reason="dask-cuda is not installed")
def test_one_worker_per_gpu_with_dask_cuda(tmp_path):
    import warp as wp

    if not wp.is_cuda_available():
        pytest.skip("no GPU")
    _write(tmp_path, "base.toml", BASE)
    path = _write(tmp_path, "seeds.toml", '[sweep]\nbase = "base.toml"\n[axes]\n"mesh.phantom.seed" = [0, 1, 2, 3]\n')
    gpus = wp.get_cuda_device_count()
    result = cw.sweep(path, tmp_path / "out", devices=[f"cuda:{i}" for i in range(gpus)], figures=False)
    assert result.done == 4 and len({row["worker"] for row in result.rows}) == min(gpus, 4)
    for member in S.load_sweep(path).members:
        single = cw.run(member.scene(), out=tmp_path / member.name, device="cuda:0")
        assert np.array_equal(_positions(tmp_path / "out" / "members" / member.name), _positions(single.out))


def test_progress_line_counts_done_running_failed():
    import io

    stream = io.StringIO()
    bar = S.SweepProgress(stream, total=4)
    bar.update("a", "running")
    bar.update("b", "running")
    bar.update("a", "done")
    bar.update("b", "failed")
    bar.update("c", "running")
    lines = stream.getvalue().splitlines()  # not a terminal: a line at each tenth reached
    assert lines[0].startswith("members 0/4") and "running 1" in lines[0] and "ETA --" in lines[0]
    assert "members 2/4" in lines[-1] and "done 1  running 0  failed 1" in lines[-1] and "ETA --" not in lines[-1]
