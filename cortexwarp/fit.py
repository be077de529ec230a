"""``cortexwarp fit FIT.toml --out DIR``: fit a growth field so that the simulated surface at a
time (or several) matches a target surface, with gradients of the whole run (:mod:`cortexwarp.gradient`).

The fit file (``docs/inverse.md``)::

    [fit]
    scene = "scene.toml"           # the forward scene, relative to this file
    target = "target.ply"          # any mesh format the scenes accept (or a list, one per time)
    time = 1000.0                  # model time of the comparison (default: the scene's end; or a list)
    parameter = "growth_rate"      # or "carrying_capacity"
    field = "regions"              # "regions", "triangles" (with smoothness) or "basis"
    labels = "regions.npy"         # regions: any label source of the scenes (integer .npy, .annot, .label.gii)
    bounds = [0.0, 0.01]
    optimizer = "lbfgs"            # or "adam"
    max_iterations = 50

Outputs in DIR: ``fitted_<parameter>.npy`` (T,) float64 one value per triangle, ``fit.csv``
(iteration, loss, gradient_norm, step), ``fit_state.json`` (the last iterate, for
``--resume``), ``loss.png``, ``comparison.png`` (the fitted surface at the time coloured by its
distance to the target, beside the target) and ``run/``, the forward run with the fitted field
(a normal run folder). Exit status: 0 done, 2 bad input, 3 numerical failure, 130 interrupted.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import time as _time
from pathlib import Path

import numpy as np

from .errors import CortexwarpError, SceneError, print_error

__all__ = ["FitSpec", "fit", "load_fit", "main"]

PARAMETERS = ("growth_rate", "carrying_capacity")
FIELDS = ("regions", "triangles", "basis")
OPTIMIZERS = ("lbfgs", "adam")
DISTANCES = ("auto", "vertex", "surface")


@dataclasses.dataclass(frozen=True)
class FitSpec:
    """A validated fit file. Paths are absolute."""

    path: Path
    scene: Path
    target: tuple[Path, ...]
    """The target surfaces, one per comparison time."""
    time: tuple[float, ...] | None
    """Model times of the comparisons [time units], one per target; None: the scene's end (one target)."""
    parameter: str
    field: str
    labels: Path | None
    bounds: tuple[float, float] | None
    """(low, high) of the field's values; None: [0, 2 x the scene's largest value]."""
    optimizer: str
    max_iterations: int
    smoothness: float
    """Weight of the mean squared difference of the normalised field across edges ("triangles") [loss units]."""
    degree: int
    """Highest total degree of the polynomial basis in the centroid's coordinates ("basis")."""
    initial: float | None
    """Starting value everywhere; None: the scene's mean value, clipped into the bounds."""
    learning_rate: float
    """Adam's step in the normalised field (bounds mapped to [0, 1])."""
    tolerance: float
    """Stop when the loss falls by less than this fraction in an iteration."""
    gradient_tolerance: float
    """Stop when the largest component of the (projected) gradient in normalised units is below this."""
    distance: str
    """"vertex" (same connectivity), "surface" (symmetric point-to-surface), "auto": vertex when the
    target has the scene's triangles, else surface."""
    checkpoint_every: int | None


_KEYS = {
    "scene": "a scene file path (string), relative to the fit file",
    "target": "a mesh file path (string), relative to the fit file, or a list of them (one per time)",
    "time": "a model time > 0, or a list of them (one per target)",
    "parameter": "one of " + ", ".join(f'"{p}"' for p in PARAMETERS),
    "field": "one of " + ", ".join(f'"{f}"' for f in FIELDS),
    "labels": "a label file (an integer .npy per triangle or per vertex, .annot, .label, .label.gii)",
    "bounds": "[low, high], two finite numbers, 0 <= low < high",
    "optimizer": "one of " + ", ".join(f'"{o}"' for o in OPTIMIZERS),
    "max_iterations": "an integer >= 1",
    "smoothness": "a number >= 0",
    "degree": "an integer from 0 to 4",
    "initial": "a number within the bounds",
    "learning_rate": "a number > 0",
    "tolerance": "a number >= 0",
    "gradient_tolerance": "a number >= 0",
    "distance": "one of " + ", ".join(f'"{d}"' for d in DISTANCES),
    "checkpoint_every": "an integer >= 1",
}


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def load_fit(path) -> FitSpec:
    """Read and validate a fit file; :class:`~cortexwarp.errors.SceneError` lists every problem,
    one line each (``FIT.toml: fit.key: what is wrong; valid: ...``)."""
    path = Path(path)
    label = str(path)
    from .toml_io import read_toml

    data = read_toml(path, "fit")
    problems = []

    def problem(key: str, what: str) -> None:
        where = f"fit.{key}" if key else "[fit]"
        problems.append(f"{label}: {where}: {what}")

    for section in data:
        if section != "fit":
            problems.append(f"{label}: [{section}]: unknown section; a fit file has one section, [fit]")
    table = data.get("fit")
    if not isinstance(table, dict):
        problem("", "missing; give a [fit] section with scene and target")
        raise SceneError(problems)
    for key in table:
        if key not in _KEYS:
            problem(key, f"unknown key; valid: {', '.join(_KEYS)}")
    base = Path(os.path.abspath(path)).parent

    def get(key, check, default=None, required=False):
        if key not in table:
            if required:
                problem(key, f"required; give {_KEYS[key]}")
            return default
        value = table[key]
        if not check(value):
            problem(key, f"got {value!r}; valid: {_KEYS[key]}")
            return default
        return value

    def resolve(key, value):
        p = Path(value).expanduser()
        p = p if p.is_absolute() else base / p
        if not p.is_file():
            problem(key, f"{value!r}: no such file ({p})")
            return None
        return p

    def file(key, required):
        value = get(key, lambda v: isinstance(v, str) and v != "", required=required)
        return None if value is None else resolve(key, value)

    def listed(v, check):
        return check(v) or (isinstance(v, list) and len(v) > 0 and all(map(check, v)))

    scene = file("scene", True)
    targets = get("target", lambda v: listed(v, lambda x: isinstance(x, str) and x != ""), required=True)
    if targets is not None:
        targets = [resolve("target", t) for t in (targets if isinstance(targets, list) else [targets])]
    times = get("time", lambda v: listed(v, lambda x: _number(x) and x > 0))
    if times is not None:
        times = times if isinstance(times, list) else [times]
    if targets is not None and (len(targets) > 1 or times is not None) and len(targets) != len(times or []):
        problem("time", f"{len(times or [])} times for {len(targets)} targets; give one time per target")
    parameter = get("parameter", lambda v: v in PARAMETERS, "growth_rate")
    field = get("field", lambda v: v in FIELDS, "regions")
    labels = file("labels", field == "regions")
    if field != "regions" and "labels" in table:
        problem("labels", f'only valid with field = "regions", not {field!r}')
    bounds = get("bounds", lambda v: isinstance(v, list) and len(v) == 2 and all(map(_number, v)) and 0 <= v[0] < v[1])
    optimizer = get("optimizer", lambda v: v in OPTIMIZERS, "lbfgs")
    max_iterations = get("max_iterations", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1, 50)
    smoothness = get("smoothness", lambda v: _number(v) and v >= 0, 1e-3)
    degree = get("degree", lambda v: isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 4, 2)
    initial = get("initial", lambda v: _number(v) and v >= 0)
    if initial is not None and bounds is not None and not bounds[0] <= initial <= bounds[1]:
        problem("initial", f"{initial!r} lies outside the bounds {bounds}")
    learning_rate = get("learning_rate", lambda v: _number(v) and v > 0, 0.05)
    tolerance = get("tolerance", lambda v: _number(v) and v >= 0, 1e-6)
    gradient_tolerance = get("gradient_tolerance", lambda v: _number(v) and v >= 0, 1e-8)
    distance = get("distance", lambda v: v in DISTANCES, "auto")
    checkpoint_every = get("checkpoint_every", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1)
    if problems:
        raise SceneError(problems)
    return FitSpec(
        path=path, scene=scene, target=tuple(targets), time=None if times is None else tuple(map(float, times)),
        parameter=parameter,
        field=field, labels=labels, bounds=None if bounds is None else (float(bounds[0]), float(bounds[1])),
        optimizer=optimizer, max_iterations=int(max_iterations), smoothness=float(smoothness), degree=int(degree),
        initial=None if initial is None else float(initial), learning_rate=float(learning_rate),
        tolerance=float(tolerance), gradient_tolerance=float(gradient_tolerance), distance=distance,
        checkpoint_every=checkpoint_every,
    )


# --------------------------------------------------------------------------- parametrisations


class _Field:
    """The field as a function of normalised parameters z: values = low + (high - low) * f(z).

    ``bounds``: per-parameter (low, high) of z for the optimiser, or None (unbounded).
    """

    def __init__(self, kind: str, matrix: np.ndarray, low: float, high: float, *, clip: bool, neighbours=None,
                 smoothness: float = 0.0):
        self.kind = kind
        self.matrix = matrix
        """(T, n) float64: normalised field = matrix @ z."""
        self.low, self.high = low, high
        self.clip = clip
        self.neighbours = neighbours
        """(P, 2) triangle pairs sharing an edge, for the smoothness penalty (or None)."""
        self.smoothness = smoothness
        self.size = matrix.shape[1]
        self.bounds = None if clip else [(0.0, 1.0)] * self.size

    def values(self, z: np.ndarray) -> np.ndarray:
        u = self.matrix @ z
        if self.clip:
            u = np.clip(u, 0.0, 1.0)
        return self.low + (self.high - self.low) * u

    def pullback(self, z: np.ndarray, g: np.ndarray) -> np.ndarray:
        """d loss / dz from d loss / d values."""
        g = (self.high - self.low) * np.asarray(g, dtype=np.float64)
        if self.clip:
            u = self.matrix @ z
            g = np.where((u > 0.0) & (u < 1.0), g, 0.0)
        return self.matrix.T @ g

    def penalty(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        """smoothness * mean over triangle pairs sharing an edge of the squared difference of the normalised field."""
        if self.neighbours is None or self.smoothness == 0.0 or len(self.neighbours) == 0:
            return 0.0, np.zeros_like(z)
        u = self.matrix @ z
        a, b = self.neighbours[:, 0], self.neighbours[:, 1]
        diff = u[a] - u[b]
        w = self.smoothness / len(diff)
        g = np.zeros_like(u)
        np.add.at(g, a, 2.0 * w * diff)
        np.add.at(g, b, -2.0 * w * diff)
        return float(w * np.dot(diff, diff)), self.matrix.T @ g


def _monomials(points: np.ndarray, degree: int) -> np.ndarray:
    """(T, n) monomials of total degree <= ``degree`` in the points' coordinates scaled to [-1, 1]."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    u = (points - 0.5 * (lo + hi)) / np.maximum(0.5 * (hi - lo), 1e-12)
    columns = []
    for i in range(degree + 1):
        for j in range(degree + 1 - i):
            for k in range(degree + 1 - i - j):
                columns.append(u[:, 0] ** i * u[:, 1] ** j * u[:, 2] ** k)
    return np.stack(columns, axis=1)


def _make_field(spec: FitSpec, mesh, low: float, high: float, start: float) -> tuple[_Field, np.ndarray]:
    """The parametrisation and its starting z (the field equal to ``start`` everywhere)."""
    T = len(mesh.faces)
    s = (start - low) / (high - low)
    if spec.field == "regions":
        labels, names = _labels(spec, mesh)
        regions, index = np.unique(labels, return_inverse=True)
        matrix = np.zeros((T, len(regions)))
        matrix[np.arange(T), index] = 1.0
        field = _Field("regions", matrix, low, high, clip=False)
        field.regions = tuple(names[r] if r >= 0 else "outside every region" for r in regions)
        return field, np.full(len(regions), s)
    if spec.field == "triangles":
        edge_triangles = mesh.topology.edge_triangles
        pairs = edge_triangles[edge_triangles[:, 1] >= 0]
        return _Field("triangles", np.eye(T), low, high, clip=False, neighbours=pairs, smoothness=spec.smoothness), np.full(T, s)
    centroids = mesh.vertices[mesh.faces].mean(axis=1)
    matrix = _monomials(centroids, spec.degree)
    z = np.zeros(matrix.shape[1])
    z[0] = s  # the constant monomial comes first
    return _Field("basis", matrix, low, high, clip=True), z


def _labels(spec: FitSpec, mesh) -> tuple[np.ndarray, tuple[str, ...]]:
    """(T,) region index per triangle and the region names, from any label source the scenes take."""
    from .fields import FieldError, triangle_labels

    try:
        return triangle_labels(spec.labels, mesh.vertices, mesh.faces)
    except FieldError as e:
        raise CortexwarpError(f"{spec.path}: fit.labels: {e}") from None


# --------------------------------------------------------------------------- the fit


class _Objective:
    """Loss and gradient in normalised parameters, each run's gradient computed once per z."""

    def __init__(self, engine, losses, parameter: str, field: _Field):
        self.engine, self.losses, self.parameter, self.field = engine, losses, parameter, field
        self.last = None
        self.evaluations = 0
        self.scale = 1.0
        """The optimisers see loss / scale (the starting loss), so that their relative tolerances
        mean the same whatever the loss's units and size."""

    def scaled(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        loss, gradient = self(z)
        return loss / self.scale, gradient / self.scale

    def __call__(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        z = np.asarray(z, dtype=np.float64)
        if self.last is not None and np.array_equal(self.last[0], z):
            return self.last[1], self.last[2]
        g = self.engine(self.losses, **{self.parameter: self.field.values(z)})
        value, penalty_gradient = self.field.penalty(z)
        loss = g.loss + value
        gradient = self.field.pullback(z, g.numpy()[self.parameter]) + penalty_gradient
        self.evaluations += 1
        self.last = (z.copy(), float(loss), gradient, g)
        return float(loss), gradient


def _projected_gradient_norm(z, gradient, bounds) -> float:
    """Largest component of the gradient projected on the box (what L-BFGS-B's pgtol measures)."""
    if bounds is None:
        return float(np.max(np.abs(gradient))) if gradient.size else 0.0
    lo, hi = np.array(bounds).T
    step = np.clip(z - gradient, lo, hi) - z
    return float(np.max(np.abs(step))) if gradient.size else 0.0


class _Log:
    """fit.csv and the progress line, one row per iteration; the last iterate in fit_state.json."""

    COLUMNS = ("iteration", "loss", "gradient_norm", "step", "evaluations")

    def __init__(self, out: Path, quiet: bool, resume: bool):
        self.out, self.quiet = out, quiet
        self.scale = 1.0
        self.csv = out / "fit.csv"
        self.rows = []
        if resume and self.csv.is_file():
            with self.csv.open() as f:
                self.rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
        else:
            self._write_csv()

    def _write_csv(self):
        from .output import _replace

        def write(tmp: Path) -> None:
            with tmp.open("w", newline="") as f:
                w = csv.writer(f)
                w.writerow(self.COLUMNS)
                for row in self.rows:
                    w.writerow([int(row["iteration"])] + [f"{row[k]:.9g}" for k in self.COLUMNS[1:4]] + [int(row["evaluations"])])

        _replace(self.csv, write)

    def add(self, iteration, loss, gradient_norm, step, evaluations, z, extra) -> None:
        from .output import _replace

        self.rows.append(dict(iteration=iteration, loss=loss, gradient_norm=gradient_norm, step=step, evaluations=evaluations))
        self._write_csv()
        state = {"iteration": iteration, "loss": loss, "z": list(map(float, z)), "scale": self.scale, **extra}
        _replace(self.out / "fit_state.json", lambda tmp: tmp.write_text(json.dumps(state)))
        if not self.quiet:
            print(f"fit: iteration {iteration}: loss {loss:.6g}, gradient norm {gradient_norm:.3g}, step {step:.3g}",
                  file=sys.stderr, flush=True)


def _lbfgs(objective, z, field, spec, log, first):
    from scipy.optimize import minimize

    state = {"iteration": first, "z": z.copy()}
    stop = {"reason": "max_iterations"}

    def callback(intermediate_result=None, *args):
        xk = intermediate_result.x if hasattr(intermediate_result, "x") else intermediate_result
        loss, gradient = objective(xk)
        state["iteration"] += 1
        step = float(np.linalg.norm(xk - state["z"]))
        state["z"] = np.array(xk, dtype=np.float64)
        log.add(state["iteration"], loss, _projected_gradient_norm(xk, gradient, field.bounds), step, objective.evaluations,
                xk, {"optimizer": "lbfgs"})

    remaining = spec.max_iterations - first
    if remaining > 0:
        result = minimize(
            objective.scaled, z, jac=True, method="L-BFGS-B", bounds=field.bounds, callback=callback,
            options={"maxiter": remaining, "ftol": spec.tolerance, "gtol": spec.gradient_tolerance},
        )
        stop["reason"] = _scipy_reason(result)
        if np.asarray(objective(result.x)[0]) <= objective(state["z"])[0]:
            state["z"] = np.asarray(result.x, dtype=np.float64)
    return state["z"], stop["reason"]


def _scipy_reason(result) -> str:
    message = str(result.message).lower()
    if "projg" in message or "pgtol" in message or "gradient" in message:
        return "gradient_tolerance"
    if "rel_reduction" in message or "reduction" in message:
        return "tolerance"
    if "iterations" in message:
        return "max_iterations"
    return str(result.message)


def _adam(objective, z, field, spec, log, first, saved):
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    m = np.array(saved.get("adam_m", np.zeros_like(z)), dtype=np.float64)
    v = np.array(saved.get("adam_v", np.zeros_like(z)), dtype=np.float64)
    loss, gradient = objective.scaled(z)
    reason = "max_iterations"
    for iteration in range(first + 1, spec.max_iterations + 1):
        m = beta1 * m + (1 - beta1) * gradient
        v = beta2 * v + (1 - beta2) * gradient**2
        update = spec.learning_rate * (m / (1 - beta1**iteration)) / (np.sqrt(v / (1 - beta2**iteration)) + eps)
        new = z - update
        if field.bounds is not None:
            new = np.clip(new, 0.0, 1.0)
        step = float(np.linalg.norm(new - z))
        z = new
        previous = loss
        loss, gradient = objective.scaled(z)
        norm = _projected_gradient_norm(z, gradient, field.bounds)
        log.add(iteration, loss * objective.scale, norm * objective.scale, step, objective.evaluations, z, {"optimizer": "adam", "adam_m": m.tolist(), "adam_v": v.tolist()})
        if norm <= spec.gradient_tolerance:
            reason = "gradient_tolerance"
            break
        if abs(previous - loss) <= spec.tolerance * max(abs(previous), 1e-300):
            reason = "tolerance"
            break
    return z, reason


def _target_loss(spec: FitSpec, mesh, path: Path, target):
    from .gradient import SurfaceDistance, VertexDistance

    faces_same = target.faces.shape == mesh.faces.shape and np.array_equal(target.faces, mesh.faces)
    kind = spec.distance
    if kind == "auto":
        kind = "vertex" if faces_same else "surface"
    if kind == "vertex" and not faces_same:
        raise CortexwarpError(
            f"{spec.path}: fit.distance: \"vertex\" needs a target with the scene's triangles; {path} has "
            f"{len(target.vertices)} vertices and {len(target.faces)} triangles, the scene's mesh "
            f"{mesh.num_vertices} and {len(mesh.faces)}; use \"surface\""
        )
    if kind == "vertex":
        return kind, VertexDistance(target.vertices)
    return kind, SurfaceDistance(target.vertices, target.faces, mesh.faces)


def fit(spec: FitSpec, out, *, device: str | None = None, resume: bool = False, quiet: bool = True) -> dict:
    """Run the fit of ``spec`` into the folder ``out``; return a summary (also in ``fit.json``).

    Raises :class:`~cortexwarp.errors.CortexwarpError` for bad input (nothing is written then).
    """
    from .gradient import RunGradient
    from .mesh import TriangleMesh
    from .scene import load_scene

    out = Path(out)
    scene = load_scene(spec.scene)
    targets = [TriangleMesh.from_file(p) for p in spec.target]
    dt = float(scene.solver.dt)
    end = scene.solver.frames * scene.solver.steps_per_frame * dt
    steps = []
    for t in (end,) if spec.time is None else spec.time:
        step = round(t / dt)
        if step < 1 or abs(step * dt - t) > 1e-6 * max(t, dt):
            raise CortexwarpError(f"{spec.path}: fit.time: {t:g} is not a whole number >= 1 of steps of dt = {dt:g}")
        steps.append(step)
    if len(set(steps)) != len(steps):
        raise CortexwarpError(f"{spec.path}: fit.time: two targets at the same step; give distinct times")
    if out.exists() and not resume and any(out.iterdir()):
        raise CortexwarpError(f"{out}: the folder is not empty; give an empty or new --out, or --resume to go on with its fit")
    if resume and not (out / "fit_state.json").is_file():
        raise CortexwarpError(f"{out}: no fit_state.json to resume from; run without --resume first")
    engine = RunGradient(scene, steps=max(steps), wrt=(spec.parameter,), device=device, checkpoint_every=spec.checkpoint_every)
    mesh = engine.sim.mesh
    losses = [_target_loss(spec, mesh, p, t) for p, t in zip(spec.target, targets)]
    kinds = sorted({kind for kind, _ in losses})
    scene_values = getattr(engine.model, f"{spec.parameter}_host").astype(np.float64)
    if spec.bounds is not None:
        low, high = spec.bounds
    else:
        low, high = 0.0, 2.0 * float(scene_values.max())
        if not high > 0.0:
            raise CortexwarpError(f"{spec.path}: fit.bounds: required, the scene's {spec.parameter} is 0 everywhere")
    start = float(np.clip(scene_values.mean(), low, high)) if spec.initial is None else spec.initial
    field, z = _make_field(spec, mesh, low, high, start)
    out.mkdir(parents=True, exist_ok=True)
    saved = {}
    first = 0
    if resume:
        saved = json.loads((out / "fit_state.json").read_text())
        if len(saved.get("z", [])) != field.size:
            raise CortexwarpError(f"{out}/fit_state.json: holds {len(saved.get('z', []))} parameters, this fit has {field.size}")
        z = np.asarray(saved["z"], dtype=np.float64)
        first = int(saved["iteration"])
    log = _Log(out, quiet, resume)
    objective = _Objective(engine, {step: loss for step, (_, loss) in zip(steps, losses)}, spec.parameter, field)
    started = _time.perf_counter()
    if resume:
        objective.scale = log.scale = float(saved.get("scale", 1.0))
    else:
        value, gradient = objective(z)
        objective.scale = log.scale = value if value > 0.0 else 1.0
        log.add(0, value, _projected_gradient_norm(z, gradient, field.bounds), 0.0, objective.evaluations, z,
                {"optimizer": spec.optimizer})
    if spec.optimizer == "lbfgs":
        z, reason = _lbfgs(objective, z, field, spec, log, first)
    else:
        z, reason = _adam(objective, z, field, spec, log, first, saved)
    loss_value, _ = objective(z)
    fitted = field.values(z)
    np.save(out / f"fitted_{spec.parameter}.npy", fitted)
    last = int(np.argmax(steps))
    positions = objective.last[3].positions[steps[last] * dt]
    summary = {
        "parameter": spec.parameter, "field": spec.field, "distance": kinds[0] if len(kinds) == 1 else kinds,
        "optimizer": spec.optimizer, "time": [s * dt for s in steps] if len(steps) > 1 else steps[0] * dt,
        "loss": loss_value, "iterations": int(log.rows[-1]["iteration"]) if log.rows else 0,
        "evaluations": objective.evaluations, "stopped": reason, "fit_seconds": _time.perf_counter() - started,
        "bounds": [low, high], "checkpoint_every": engine.checkpoint_every, "gradient_memory_bytes": engine.memory,
    }
    if spec.field == "regions":
        summary["regions"] = {name: float(low + (high - low) * zr) for name, zr in zip(field.regions, z)}
    _write_gifti(spec, scene, mesh, fitted, out)
    _loss_figure(log.rows, out / "loss.png")
    _comparison_figure(positions, mesh.faces, targets[last], out / "comparison.png")
    (out / "fit.json").write_text(json.dumps(summary, indent=2) + "\n")
    if not quiet:
        print(f"fit: stopped ({reason}) after {summary['iterations']} iterations, loss {loss_value:.6g}; "
              f"the forward run goes to {out / 'run'}", file=sys.stderr, flush=True)
    _forward_run(scene, spec.parameter, fitted, out / "run", device, quiet)
    return summary


def _forward_run(scene, parameter, fitted, out, device, quiet) -> None:
    from .runner import run

    fitted_scene = scene.with_overrides({f"model.{parameter}": np.asarray(fitted, dtype=np.float64)})
    run(fitted_scene, out=out, device=device, quiet=quiet, overwrite=True)  # the fit's own run: a resumed fit redoes it


def _write_gifti(spec, scene, mesh, fitted, out: Path) -> None:
    """Where the scene's mesh is a GIfTI file, the fitted field as a per-vertex overlay (area-weighted mean of its triangles)."""
    source = getattr(scene.mesh, "source", None)
    if source is None or not str(source).endswith((".gii", ".gii.gz")):
        return
    from .optional import require

    nib = require("nibabel", "a GIfTI overlay of the fitted field")
    x, f = mesh.vertices, mesh.faces
    area = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1)
    total = np.zeros(len(x))
    weight = np.zeros(len(x))
    for corner in range(3):
        np.add.at(total, f[:, corner], area * fitted)
        np.add.at(weight, f[:, corner], area)
    values = (total / np.maximum(weight, 1e-300)).astype(np.float32)
    image = nib.gifti.GiftiImage(darrays=[nib.gifti.GiftiDataArray(values, intent="NIFTI_INTENT_NONE", datatype="NIFTI_TYPE_FLOAT32")])
    nib.save(image, str(out / f"fitted_{spec.parameter}.func.gii"))


def _loss_figure(rows, path: Path) -> None:
    from .figures import _matplotlib, _save

    mpl = _matplotlib()
    fig = mpl.Figure(figsize=(5, 3.2))
    ax = fig.add_subplot(1, 1, 1)
    it = [r["iteration"] for r in rows]
    ax.semilogy(it, [max(r["loss"], 1e-300) for r in rows], marker="o", markersize=3)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss [mm²]")
    ax.xaxis.set_major_locator(mpl.MaxNLocator(integer=True))
    fig.tight_layout()
    _save(fig, path)


def _comparison_figure(positions, faces, target, path: Path) -> None:
    """The fitted surface coloured by its distance to the target surface [mm], beside the target."""
    from .figures import _draw, _framing, _image_axes, _matplotlib, _save

    distance = _surface_distance(positions, target)
    mpl = _matplotlib()
    framing = _framing([positions, target.vertices], target.vertices, "lateral")
    high = float(np.percentile(distance, 98.0)) or 1.0
    cmap = mpl.colormaps["viridis"]
    table = cmap(np.linspace(0.0, 1.0, 256))[:, :3]
    fitted_image = _draw(framing, positions, faces, distance, (0.0, high), cmap=table)
    target_image = _draw(framing, target.vertices, target.faces, None, None)
    fig = mpl.Figure(figsize=(9, 4))
    grid = fig.add_gridspec(1, 3, width_ratios=[1, 1, 0.05])
    _image_axes(fig.add_subplot(grid[0]), fitted_image, "fitted, distance to target")
    _image_axes(fig.add_subplot(grid[1]), target_image, "target")
    from .figures import _colour_bar

    _colour_bar(fig, fig.add_subplot(grid[2]), cmap, (0.0, high), "distance [mm]")
    _save(fig, path)


def _surface_distance(points: np.ndarray, target) -> np.ndarray:
    """(V,) distance [mm] of each point to the target surface (closest points through ``wp.Mesh``)."""
    import warp as wp

    from .device import resolve_device
    from .kernels import adjoint as A

    d = resolve_device("cpu")
    origin = target.vertices.mean(axis=0)
    tp = wp.array((target.vertices - origin).astype(np.float32), dtype=wp.vec3, device=d)
    mesh = wp.Mesh(points=tp, indices=wp.array(target.faces.reshape(-1).astype(np.int32), dtype=wp.int32, device=d))
    p = wp.array((points - origin).astype(np.float32), dtype=wp.vec3, device=d)
    face = wp.empty(len(points), dtype=wp.int32, device=d)
    bary = wp.empty(len(points), dtype=wp.vec2, device=d)
    wp.launch(A.closest_points, dim=len(points), inputs=[mesh.id, p, 1.0e9], outputs=[face, bary], device=d)
    f, uv = face.numpy(), bary.numpy().astype(np.float64)
    corners = target.vertices[target.faces[f]]
    closest = corners[:, 0] * uv[:, :1] + corners[:, 1] * uv[:, 1:] + corners[:, 2] * (1.0 - uv.sum(axis=1, keepdims=True))
    return np.linalg.norm(points - closest, axis=1)


# --------------------------------------------------------------------------- the command


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cortexwarp fit",
        description="Fit a growth field so that the simulated surface at a time matches a target surface; "
        "writes DIR/fitted_<parameter>.npy, DIR/fit.csv, DIR/loss.png, DIR/comparison.png and DIR/run/.",
        epilog="exit status: 0 done, 2 bad input, 3 numerical failure, 130 interrupted. The fit file: docs/inverse.md",
    )
    parser.add_argument("fit_file", metavar="FIT.toml", help="the fit file (TOML, one [fit] section)")
    parser.add_argument("--out", metavar="DIR", required=True, help="output folder (new or empty, or with --resume)")
    parser.add_argument("--device", metavar="DEVICE", help="cpu, cuda or cuda:N (default: cuda if available, else cpu)")
    parser.add_argument("--resume", action="store_true", help="go on from the last iterate in DIR/fit_state.json")
    parser.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    return parser


def main(argv: list[str]) -> int:
    """Run ``cortexwarp fit`` with ``argv`` (the arguments after ``fit``); return the exit status."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    from . import signals

    with signals.handled():  # SIGINT, SIGTERM and SIGHUP alike
        try:
            spec = load_fit(args.fit_file)
            from .device import resolve_device

            device = resolve_device(args.device) if args.device is not None else None
            fit(spec, args.out, device=device, resume=args.resume, quiet=args.quiet)
        except CortexwarpError as e:
            print_error(e)
            return e.exit_code
        except KeyboardInterrupt as e:
            return signals.report(e, where=f"; the last iterate is in {args.out}/fit_state.json (--resume goes on)")
    return 0
