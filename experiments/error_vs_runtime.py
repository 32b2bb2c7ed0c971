"""Error against run time: every solver on the same residual function, from the same start.

    python experiments/error_vs_runtime.py [--quick] [--out DIR] [--no-readme]
        [--captures NAME ...] [--solvers NAME ...] [--dtypes float32 float64] [--cap-factor X] [--start-roughness R]

Captures: ``plastic``, ``metal`` and ``coated`` from data_synthetic/ (64x64, 12 lights, noise-free,
ground_truth.json), plus a plastic-like and a metal-like material rendered here with
:func:`openpbr_fit.write_capture` at 32², 64² and 128² pixels in the data_synthetic sphere scene (same
camera and 12 lights, so the 64² renders have exactly the sample count of the data captures).

Each capture is fitted with its TRUE structure (``openpbr_fit.fitting.build_problem``: the fitter's residual
function at its data-driven start, ``specular_roughness`` 0.3, the free values kept off their bounds) by

* ``lm`` (our ``NormalLevenbergMarquardt``), ``optx-lm``, ``gauss-newton``, ``dogleg``, ``bfgs``: the
  solvers of :func:`openpbr_fit._solvers.make_solver`, driven exactly as :func:`openpbr_fit._solvers.solve`
  drives them (``optimistix.least_squares``; BFGS through ``optimistix.minimise`` of ½‖r‖²), with the
  fitter's tolerances (and, for ``lm``, the fitter's box on the unconstrained parameters), but wrapped
  in a solver that forwards init/step/terminate to the real one and
  records every accepted iterate with a host timestamp (``jax.debug.callback``) — one compiled
  while-loop gives the whole error-against-time trajectory;
* ``adam``: optax Adam on ½‖r‖² (the usual inverse-rendering loop, one jitted step per call), with the
  learning rate chosen over a grid on one capture;
* ``scipy-trf``: ``scipy.optimize.least_squares(method="trf")`` with the jitted residual and a jitted
  ``jax.jacfwd`` Jacobian (the current iterate is the best point evaluated so far).

Errors at each recorded iterate: the image relative RMSE against the noise-free images (the same
definition as the fit's metrics: ``sqrt(mean(((pred - obs) / (|obs| + 0.01 mean|obs| + 1e-12))²))``;
the captures are rendered without noise, so the observed pixels are the truth images up to EXR float32
rounding; the 'truth' column gives the error of the ground-truth parameters themselves, which is larger
where a capture was rendered by another version of the BSDF) and the largest absolute error over the
free parameters (colour channels separately) against ground_truth.json.  Times are seconds since the
solver was called (its compiled program already warm), compile excluded; compile time is measured
separately as first call minus a later call of the same compiled program (a program compiled for an
earlier capture of the same structure and sample count is reused: its compile is reported once).
Solvers other than ``lm`` run until they stop or until a time cap of ``CAP_FACTOR`` times the time LM
needed on that capture to reach the finest of ``LEVELS`` it reached (at least ``CAP_MIN`` s, at most
``CAP_MAX`` s).

Writes DIR/error_vs_runtime.md, .csv (one row per capture, dtype and solver),
error_vs_runtime_trajectories.csv, error_vs_runtime_<dtype>.png (relative RMSE against time) and
error_vs_runtime_<dtype>_params.png (parameter error against time), and the docs section (experiments/_docs.py)
``error-vs-runtime`` (not with --quick, --no-readme or a custom selection).

The full selection (``FULL``: 9 captures, float64 on the two 64² dielectrics) takes about 6-9 minutes on
2 cores, most of it XLA compiles (one per solver, structure, sample count and dtype).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT))

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optimistix as optx  # noqa: E402
from jax.experimental import io_callback  # noqa: E402

import openpbr_fit as opf  # noqa: E402
from openpbr_fit import _solvers, fitting  # noqa: E402
from openpbr_fit._reparam import Partition  # noqa: E402
from _docs import replace_section  # noqa: E402

NAME = "error_vs_runtime"
SECTION = "error-vs-runtime"
LEVELS = (1e-2, 1e-3, 1e-4)
OPTX_SOLVERS = ("lm", "optx-lm", "gauss-newton", "dogleg", "bfgs")
ALL_SOLVERS = OPTX_SOLVERS + ("adam", "scipy-trf")
ADAM_GRID = (3e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0)
QUICK_ADAM_GRID = (1e-2, 3e-2, 1e-1)
QUICK_CAP_FACTOR = 3.0
TUNE_SECONDS = 2.0  # per learning rate, on the first float32 capture
QUICK_TUNE_SECONDS = 0.4
START_ROUGHNESS = 0.3
MAX_STEPS = 20000  # optimistix loop bound; the time cap stops long runs first
CAP_FACTOR = 8.0
CAP_MIN = 2.5
CAP_MAX = 40.0
EVAL_POINTS = 40  # iterates evaluated per trajectory for the plots (time-to-level is found exactly by bisection)

PLASTIC_LIKE = {"base_color": (0.55, 0.12, 0.08), "base_diffuse_roughness": 0.25, "specular_roughness": 0.35,
                "specular_ior": 1.45}
METAL_LIKE = {"base_metalness": 1.0, "base_color": (0.95, 0.72, 0.32), "specular_color": (1.0, 0.93, 0.85),
              "specular_roughness": 0.22}
GENERATED = {"plastic_like": PLASTIC_LIKE, "metal_like": METAL_LIKE}
DATA = ("plastic", "metal", "coated")

# name -> dtypes; the full selection is sized for ~7 minutes on 2 cores (see the report in the .md)
FULL = {
    "plastic": ("float32", "float64"), "metal": ("float32",), "coated": ("float32",),
    "plastic_like_32": ("float32",), "plastic_like_64": ("float32", "float64"), "plastic_like_128": ("float32",),
    "metal_like_32": ("float32",), "metal_like_64": ("float32",), "metal_like_128": ("float32",),
}
QUICK = {"plastic_like_32": ("float32",)}
QUICK_SOLVERS = ("lm", "optx-lm", "adam", "scipy-trf")

LAYER_OF = {"coat_weight": "coat", "fuzz_weight": "fuzz", "thin_film_weight": "thin_film",
            "emission_luminance": "emission", "specular_roughness_anisotropy": "anisotropic"}


# ------------------------------------------------------------------------------ recording solver wrapper

_RECORD: List[Tuple[float, np.ndarray]] = []
_DEADLINE = [0.0]


def _record(y) -> None:
    _RECORD.append((time.perf_counter(), np.array(y)))


def _late():
    return np.asarray(time.perf_counter() > _DEADLINE[0])


def _terminate(inner, args):
    stop, result = inner.terminate(*args)
    late = io_callback(_late, jax.ShapeDtypeStruct((), jnp.bool_))
    return stop | late, result


class _RecordedLeastSquares(optx.AbstractLeastSquaresSolver):
    """Forwards to ``inner``; records each accepted iterate (host time, y); stops at the host deadline."""

    inner: optx.AbstractLeastSquaresSolver
    rtol: float
    atol: float
    norm: Any = eqx.field(static=True)

    def init(self, *args):
        return self.inner.init(*args)

    def step(self, fn, y, args, options, state, tags):
        y_new, state, aux = self.inner.step(fn, y, args, options, state, tags)
        jax.debug.callback(_record, y_new)
        return y_new, state, aux

    def terminate(self, *args):
        return _terminate(self.inner, args)

    def postprocess(self, *args):
        return self.inner.postprocess(*args)


class _RecordedMinimiser(optx.AbstractMinimiser):
    """The same wrapper for a minimiser (BFGS on ½‖r‖²)."""

    inner: optx.AbstractMinimiser
    rtol: float
    atol: float
    norm: Any = eqx.field(static=True)

    def init(self, *args):
        return self.inner.init(*args)

    def step(self, fn, y, args, options, state, tags):
        y_new, state, aux = self.inner.step(fn, y, args, options, state, tags)
        jax.debug.callback(_record, y_new)
        return y_new, state, aux

    def terminate(self, *args):
        return _terminate(self.inner, args)

    def postprocess(self, *args):
        return self.inner.postprocess(*args)


def _residual_of(y, problem):
    return problem(y)


def _half_sum_squares(y, problem):
    r = jnp.ravel(problem(y))
    return 0.5 * jnp.sum(r * r)


def _recorded_solver(name: str, rtol: float, atol: float):
    inner = _solvers.make_solver(name, rtol=rtol, atol=atol)
    if isinstance(inner, optx.AbstractMinimiser):
        return _RecordedMinimiser(inner, inner.rtol, inner.atol, inner.norm)
    return _RecordedLeastSquares(inner, inner.rtol, inner.atol, inner.norm)


def _lm_options(part: Partition, dtype) -> Dict[str, Any]:
    """The options the fitter gives ``lm`` (``fitting.lm_run``): the box of the unconstrained parameters."""
    return {"box": part.box(dtype)} if hasattr(part, "box") else {}


def _optx_run(solver, problem, u0, options=None):
    """Like ``_solvers.solve``: least squares, or minimise ½‖r‖² for a minimiser (both jitted by optimistix)."""
    if isinstance(solver, optx.AbstractMinimiser):
        return optx.minimise(_half_sum_squares, solver, u0, problem, max_steps=MAX_STEPS, throw=False)
    return optx.least_squares(_residual_of, solver, u0, problem, options, max_steps=MAX_STEPS, throw=False)


@eqx.filter_jit
def _residual(problem, u):
    return problem(u)


@eqx.filter_jit
def _jacobian(problem, u):
    return jax.jacfwd(problem)(u)


@eqx.filter_jit
def _adam_step(problem, u, opt_state, lr):
    import optax

    loss, g = jax.value_and_grad(lambda y: _half_sum_squares(y, problem))(u)
    updates, opt_state = optax.adam(lr).update(g, opt_state, u)
    return u + updates, opt_state, loss


def _status(result) -> str:
    msg = str(optx.RESULTS[result]) if not isinstance(result, str) else result
    if msg == "":
        return "ok"
    low = msg.lower()
    if "maximum number of steps" in low:
        return "max steps"
    if "linear solver returned non-finite" in low:
        return "linear solve non-finite"
    if "nonfinite" in low or "non-finite" in low:
        return "non-finite"
    return msg.splitlines()[0][:40]


# ------------------------------------------------------------------------------------------ captures

@dataclass
class Capture:
    name: str
    folder: Path
    pixels: int
    truth: Dict[str, Any]
    samples: Any = None

    @property
    def structure(self) -> Tuple[str, Tuple[str, ...]]:
        p = self.truth
        base = "metal" if float(p.get("base_metalness", 0.0)) == 1.0 else "dielectric"
        layers = tuple(sorted(layer for k, layer in LAYER_OF.items() if float(p.get(k, 0.0)) > 0))
        return base, layers

    @property
    def label(self) -> str:
        return "+".join((self.structure[0],) + self.structure[1])


def _scene(size: int, folder: Path) -> Path:
    """The data_synthetic sphere scene (orthographic camera, 12 directional lights) at size x size."""
    doc = json.loads((ROOT / "data_synthetic" / "plastic" / "capture.json").read_text())
    doc["camera"]["width"] = doc["camera"]["height"] = size
    doc.pop("mask", None)
    path = folder / f"scene_{size}.json"
    path.write_text(json.dumps(doc))
    return path


def make_capture(name: str, tmp: Path) -> Capture:
    if name in DATA:
        folder = ROOT / "data_synthetic" / name
        gt = opf.Material.load(folder / "ground_truth.json").parameters
        doc = json.loads((folder / "capture.json").read_text())
        size = int(doc["camera"]["width"])
        return Capture(name, folder, size, gt)
    stem, size = name.rsplit("_", 1)
    size = int(size)
    material = opf.Material(GENERATED[stem])
    folder = tmp / name
    opf.write_capture(folder, material, _scene(size, tmp), noise=0.0)
    return Capture(name, folder, size, material.parameters)


# ------------------------------------------------------------------------------------------ problems

@dataclass
class Setup:
    problem: Any
    part: Partition
    u0: Any
    jdt: Any
    obs: np.ndarray
    weight: np.ndarray
    truth: np.ndarray  # free parameter values, flattened like u
    labels: Tuple[str, ...]
    rtol: float
    atol: float


def make_setup(cap: Capture, dtype: str, start_roughness: float = START_ROUGHNESS) -> Setup:
    """The fitter's residual for the true structure and its data-driven start (call inside enable_x64)."""
    samples = cap.samples
    base, layers = cap.structure
    setup = fitting.build_problem(samples, "+".join((base,) + tuple(layers)), dtype=dtype,
                                  start={"specular_roughness": start_roughness})
    problem, part = setup.problem, setup.problem.partition
    free = part.free
    jdt = jnp.float64 if dtype == "float64" else jnp.float32
    obs = np.asarray(samples.observed, dtype=float)
    weight = np.asarray(problem.weight, dtype=float)
    truth = np.concatenate([np.ravel(np.asarray(cap.truth[n], dtype=float)) for n in free])
    rtol, atol = (1e-5, 1e-6) if dtype == "float32" else (1e-9, 1e-10)  # the fitter's defaults
    return Setup(problem, part, setup.u0, jdt, obs, weight, truth, part.labels(), rtol, atol)


class Evaluator:
    """Image relative RMSE, cost and max parameter error of an iterate (cached by iterate identity)."""

    def __init__(self, s: Setup):
        self.s = s
        self.floor = 0.01 * float(np.mean(np.abs(s.obs))) + 1e-12
        self.cache: Dict[int, Tuple[float, float, float]] = {}

    def __call__(self, key: int, u) -> Tuple[float, float, float]:
        if key not in self.cache:
            s = self.s
            r = np.asarray(_residual(s.problem, jnp.asarray(u, s.jdt)), dtype=float)
            err = r / s.weight  # = predicted - observed
            rel = float(np.sqrt(np.mean((err / (np.abs(s.obs) + self.floor)) ** 2)))
            cost = 0.5 * float(np.sum(r * r))
            vals = s.part.unpack(jnp.asarray(u, s.jdt))
            x = np.concatenate([np.ravel(np.asarray(vals[n], dtype=float)) for n in s.part.free])
            perr = float(np.max(np.abs(x - s.truth))) if x.size else 0.0
            if not math.isfinite(rel):
                rel, cost = float("inf"), float("inf")
            self.cache[key] = (rel, cost, perr)
        return self.cache[key]


@dataclass
class Run:
    solver: str
    times: np.ndarray  # seconds from the call
    iterates: List[np.ndarray]
    compile_s: Optional[float]  # None: program reused from an earlier capture
    run_s: float
    steps: int
    status: str
    note: str = ""
    evaluated: Dict[int, Tuple[float, float, float]] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------ solvers

_COMPILED: Dict[Tuple, Tuple[str, float]] = {}
"""(solver, dtype, structure, samples, free) -> (capture that compiled it, compile seconds)."""


def _compiled(key, cap: Capture, measured: float) -> Optional[float]:
    """Register a compile measurement; the compile time for the capture that compiled it, else None."""
    _COMPILED.setdefault(key, (cap.name, max(measured, 0.0)))
    name, seconds = _COMPILED[key]
    return seconds if name == cap.name else None


def _shape_key(cap: Capture, dtype: str, solver: str, s: Setup):
    return (solver, dtype, cap.label, int(s.obs.shape[0]), s.part.free)


def run_optx(name: str, cap: Capture, dtype: str, s: Setup, cap_s: float) -> Run:
    solver = _recorded_solver(name, s.rtol, s.atol)
    key = _shape_key(cap, dtype, name, s)

    def call(limit):
        _RECORD.clear()
        t0 = time.perf_counter()
        _DEADLINE[0] = t0 + limit
        sol = _optx_run(solver, s.problem, s.u0, _lm_options(s.part, s.jdt) if name == "lm" else None)
        jax.block_until_ready(sol.value)
        return sol, t0, time.perf_counter() - t0

    _, _, first = call(0.0)  # deadline already passed: compile + a loop of 0 steps
    _, _, again = call(0.0)
    compile_s = _compiled(key, cap, first - again)
    sol, t0, wall = call(cap_s)
    rec = sorted(_RECORD, key=lambda p: p[0])
    times = np.array([t - t0 for t, _ in rec])
    status = _status(sol.result)
    if wall >= cap_s and status == "ok" and len(rec) < MAX_STEPS:
        status = "time cap"
    return Run(name, times, [y for _, y in rec], compile_s, wall, int(sol.stats["num_steps"]), status)


def run_adam(cap: Capture, dtype: str, s: Setup, lr: float, cap_s: float, max_steps: int = 10 ** 6) -> Run:
    import optax

    key = _shape_key(cap, dtype, "adam", s)
    lr_arr = jnp.asarray(lr, s.jdt)
    state = optax.adam(lr_arr).init(s.u0)
    u = s.u0
    t0 = time.perf_counter()
    u1, state1, _ = _adam_step(s.problem, u, state, lr_arr)
    jax.block_until_ready(u1)
    first = time.perf_counter() - t0
    times, iterates = [], []
    t0 = time.perf_counter()
    steps = 0
    while steps < max_steps:
        u, state, _ = _adam_step(s.problem, u, state, lr_arr)
        u.block_until_ready()
        t = time.perf_counter() - t0
        steps += 1
        times.append(t)
        iterates.append(u)
        if t >= cap_s:
            break
    wall = time.perf_counter() - t0
    steady = float(np.median(np.diff([0.0] + times[:50]))) if times else 0.0
    compile_s = _compiled(key, cap, first - steady)
    iterates = [np.asarray(y) for y in iterates]
    status = "time cap" if steps < max_steps else "max steps"
    return Run("adam", np.array(times), iterates, compile_s, wall, steps, status, note=f"lr {lr:g}")


class _Stop(Exception):
    pass


def run_scipy(cap: Capture, dtype: str, s: Setup, cap_s: float) -> Run:
    from scipy.optimize import least_squares

    key = _shape_key(cap, dtype, "scipy-trf", s)
    u0 = np.asarray(s.u0, dtype=float)

    def timed(fn):
        t = time.perf_counter()
        jax.block_until_ready(fn(s.problem, jnp.asarray(u0, s.jdt)))
        return time.perf_counter() - t

    first = timed(_residual) + timed(_jacobian)
    again = timed(_residual) + timed(_jacobian)
    compile_s = _compiled(key, cap, first - again)
    log: List[Tuple[float, np.ndarray, float]] = []
    t0 = time.perf_counter()

    def fun(x):
        if time.perf_counter() - t0 > cap_s:
            raise _Stop
        r = np.asarray(_residual(s.problem, jnp.asarray(x, s.jdt)), dtype=float).ravel()
        c = 0.5 * float(np.sum(r * r))
        log.append((time.perf_counter() - t0, np.array(x), c if math.isfinite(c) else float("inf")))
        return r

    def jac(x):
        return np.asarray(_jacobian(s.problem, jnp.asarray(x, s.jdt)), dtype=float).reshape(-1, u0.size)

    status = "ok"
    nfev = 0
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = least_squares(fun, u0, jac=jac, method="trf", ftol=s.rtol, xtol=s.rtol, gtol=1e-12,
                                max_nfev=2000)
        nfev = int(res.nfev)
        status = "ok" if res.status > 0 else f"status {res.status}"
    except _Stop:
        status = "time cap"
        nfev = len(log)
    wall = time.perf_counter() - t0
    # the current iterate is the best point evaluated so far (trial points can be rejected)
    times, iterates, best = [], [], float("inf")
    best_x = u0
    for t, x, c in log:
        if c < best:
            best, best_x = c, x
        times.append(t)
        iterates.append(best_x)
    return Run("scipy-trf", np.array(times), iterates, compile_s, wall, nfev, status, note="steps = evaluations")


def tune_adam(cap: Capture, s: Setup, seconds: float, grid: Sequence[float] = ADAM_GRID):
    """Adam's learning rate: the grid value with the lowest relative RMSE after ``seconds`` of steps."""
    ev = Evaluator(s)
    scores = []
    for k, lr in enumerate(grid):
        run = run_adam(cap, "float32", s, lr, cap_s=seconds)
        rel = ev(-(k + 1), run.iterates[-1])[0]
        scores.append((lr, rel))
    lr = min(scores, key=lambda t: t[1] if math.isfinite(t[1]) else float("inf"))[0]
    return lr, scores


# ------------------------------------------------------------------------------------------ analysis

def evaluate(run: Run, ev: Evaluator, npoints: int = EVAL_POINTS) -> None:
    n = len(run.iterates)
    if n == 0:
        return
    idx = np.unique(np.concatenate([np.arange(min(n, 8)), np.geomspace(1, n, npoints).astype(int) - 1, [n - 1]]))
    for i in idx:
        run.evaluated[int(i)] = ev(id(run.iterates[i]), run.iterates[i])


def time_to(run: Run, ev: Evaluator, level: float) -> Optional[float]:
    """First recorded time at which the relative RMSE is <= level (bisection between evaluated iterates)."""
    keys = sorted(run.evaluated)
    hit = next((k for k in keys if run.evaluated[k][0] <= level), None)
    if hit is None:
        return None
    lo = max([k for k in keys if k < hit], default=-1)
    hi = hit
    while hi - lo > 1:
        mid = (lo + hi) // 2
        run.evaluated[mid] = ev(id(run.iterates[mid]), run.iterates[mid])
        if run.evaluated[mid][0] <= level:
            hi = mid
        else:
            lo = mid
    return float(run.times[hi])


def final(run: Run) -> Tuple[float, float]:
    if not run.evaluated:
        return float("nan"), float("nan")
    k = max(run.evaluated)
    return run.evaluated[k][0], run.evaluated[k][2]


def fmt(x: Optional[float], digits: int = 3) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.{digits}g}"


def fmt_e(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.1e}"


# ------------------------------------------------------------------------------------------ main

def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one 32² capture, float32, 4 solvers, short caps")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--captures", nargs="*", help=f"subset of {', '.join(FULL)} (custom selection: no README)")
    ap.add_argument("--solvers", nargs="*", help=f"subset of {', '.join(ALL_SOLVERS)}")
    ap.add_argument("--dtypes", nargs="*", choices=("float32", "float64"), help="run every capture in these")
    ap.add_argument("--start-roughness", type=float, default=None,
                    help=f"specular_roughness of the common start (default {START_ROUGHNESS:g}; custom: no README)")
    ap.add_argument("--no-readme", action="store_true", help="write DIR only, leave README.md alone")
    ap.add_argument("--cap-factor", type=float, default=None, help=f"time cap as a multiple of lm's run time "
                    f"(default {CAP_FACTOR:g}; {QUICK_CAP_FACTOR:g} with --quick)")
    args = ap.parse_args(argv)
    custom = bool(args.captures or args.solvers or args.dtypes or args.cap_factor is not None
                  or args.start_roughness is not None)
    if args.start_roughness is None:
        args.start_roughness = START_ROUGHNESS
    if args.cap_factor is None:
        args.cap_factor = QUICK_CAP_FACTOR if args.quick else CAP_FACTOR
    t_all = time.perf_counter()
    plan = dict(QUICK if args.quick else FULL)
    if args.captures:
        plan = {k: v for k, v in FULL.items() if k in args.captures} | \
               {k: ("float32",) for k in args.captures if k not in FULL}
    if args.dtypes:
        plan = {k: tuple(dict.fromkeys(args.dtypes)) for k in plan}
    solvers = tuple(args.solvers) if args.solvers else (QUICK_SOLVERS if args.quick else ALL_SOLVERS)
    if "lm" not in solvers:
        solvers = ("lm",) + solvers  # the reference for the caps and ratios
    for sv in solvers:
        if sv not in ALL_SOLVERS:
            raise SystemExit(f"unknown solver {sv!r}; allowed: {', '.join(ALL_SOLVERS)}")
    cap_min = 0.5 if args.quick else CAP_MIN
    tune_s = QUICK_TUNE_SECONDS if args.quick else TUNE_SECONDS
    grid = QUICK_ADAM_GRID if args.quick else ADAM_GRID
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    rows: List[Dict[str, Any]] = []
    traj_rows: List[List[Any]] = []
    curves: Dict[str, Dict[str, List[Tuple[str, np.ndarray, np.ndarray, np.ndarray]]]] = {}
    adam_lr, adam_scores, tuned_on = None, [], None
    with tempfile.TemporaryDirectory(prefix="openpbr-evr-") as tmp_name:
        tmp = Path(tmp_name)
        for cname, dtypes in plan.items():
            cap = make_capture(cname, tmp)
            cap.samples = opf.load_samples(cap.folder)
            for dtype in dtypes:
                with jax.enable_x64(dtype == "float64"):
                    s = make_setup(cap, dtype, args.start_roughness)
                    ev = Evaluator(s)
                    if "adam" in solvers and adam_lr is None and dtype == "float32":
                        adam_lr, adam_scores = tune_adam(cap, s, tune_s, grid)
                        tuned_on = f"{cname} ({dtype}, {tune_s:g} s of steps per rate)"
                    runs: Dict[str, Run] = {}
                    runs["lm"] = run_optx("lm", cap, dtype, s, CAP_MAX)
                    evaluate(runs["lm"], ev)
                    # the cap: a multiple of lm's time to the finest level it reached (its later polishing to
                    # the dtype's tolerance does not count), else of its whole run
                    t_ref = next((t for t in (time_to(runs["lm"], ev, lv) for lv in reversed(LEVELS))
                                  if t is not None), runs["lm"].run_s)
                    cap_s = min(max(cap_min, args.cap_factor * t_ref), CAP_MAX)
                    for sv in solvers:
                        if sv == "lm":
                            continue
                        if sv in OPTX_SOLVERS:
                            runs[sv] = run_optx(sv, cap, dtype, s, cap_s)
                        elif sv == "adam":
                            runs[sv] = run_adam(cap, dtype, s, adam_lr if adam_lr is not None else 0.1, cap_s)
                        else:
                            runs[sv] = run_scipy(cap, dtype, s, cap_s)
                    start_rel, _, start_perr = ev(-1, np.asarray(s.u0))
                    # the ground truth against the images: above the EXR rounding only when the capture was
                    # rendered by another version of the BSDF (levels below it cannot be reached)
                    truth_rel = ev(-2, np.asarray(s.part.pack(cap.truth, dtype=s.jdt)))[0]
                    reach: Dict[str, Dict[float, Optional[float]]] = {}
                    for sv, run in runs.items():
                        evaluate(run, ev)
                        reach[sv] = {lv: time_to(run, ev, lv) for lv in LEVELS}
                    for sv, run in runs.items():
                        rel, perr = final(run)
                        row = {
                            "capture": cname, "structure": cap.label, "pixels": f"{cap.pixels}x{cap.pixels}",
                            "samples": len(cap.samples), "free_parameters": s.part.size, "dtype": dtype,
                            "solver": sv, "compile_s": run.compile_s,
                            "compiled_for": _COMPILED.get(_shape_key(cap, dtype, sv, s), ("",))[0],
                            "steps": run.steps, "run_s": run.run_s, "status": run.status,
                            "start_rel_rmse": start_rel, "start_param_error": start_perr, "truth_rel_rmse": truth_rel,
                            "final_rel_rmse": rel, "final_param_error": perr, "cap_s": cap_s, "note": run.note,
                        }
                        for lv in LEVELS:
                            t = reach[sv][lv]
                            t_lm = reach["lm"][lv]
                            row[f"t_{lv:g}"] = t
                            row[f"ratio_{lv:g}"] = (t / t_lm) if (t is not None and t_lm) else None
                        rows.append(row)
                        ks = sorted(run.evaluated)
                        for k in ks:
                            e = run.evaluated[k]
                            traj_rows.append([cname, dtype, sv, k + 1, f"{run.times[k]:.6g}", f"{e[0]:.6g}",
                                              f"{e[1]:.6g}", f"{e[2]:.6g}"])
                        curves.setdefault(dtype, {}).setdefault(cname, []).append(
                            (sv, run.times[ks] if ks else np.zeros(0), np.array([run.evaluated[k][0] for k in ks]),
                             np.array([run.evaluated[k][2] for k in ks])))
                        print(f"{cname:18s} {dtype} {sv:12s} compile {fmt(run.compile_s)} s  run {run.run_s:.2f} s "
                              f"{run.steps:6d} steps  {run.status:24s} rel {fmt_e(rel)} param {fmt_e(perr)}  "
                              + "  ".join(f"t({lv:g}) {fmt(reach[sv][lv])}" for lv in LEVELS), flush=True)
    total = time.perf_counter() - t_all
    write_outputs(out, rows, traj_rows, curves, adam_lr, adam_scores, tuned_on, args, total,
                  readme=not args.quick and not custom and not args.no_readme)
    return 0


# ------------------------------------------------------------------------------------------ output

COLUMNS = ["capture", "structure", "pixels", "samples", "free_parameters", "dtype", "solver", "compile_s",
           "compiled_for", "steps", "run_s", "status", "start_rel_rmse", "start_param_error", "final_rel_rmse",
           "final_param_error", "truth_rel_rmse", "cap_s"] + [f"t_{lv:g}" for lv in LEVELS] \
    + [f"ratio_{lv:g}" for lv in LEVELS] + ["note"]


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


def _plot(path: Path, dtype: str, per_capture, which: int, ylabel: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(per_capture)
    ncol = min(3, len(names))
    nrow = math.ceil(len(names) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.3 * nrow), squeeze=False)
    colours = dict(zip(ALL_SOLVERS, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for ax, name in zip(axes.ravel(), names):
        for sv, t, rel, perr in per_capture[name]:
            y = rel if which == 0 else perr
            ok = np.isfinite(y) & (y > 0) & (t > 0)
            if ok.any():
                ax.loglog(t[ok], y[ok], label=sv, color=colours.get(sv), marker=".", ms=3, lw=1)
        if which == 0:
            for lv in LEVELS:
                ax.axhline(lv, color="0.8", lw=0.6, zorder=0)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("run time (s, compile excluded)", fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=7)
    fig.suptitle(f"{ylabel} against run time, {dtype}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(out: Path, rows, traj_rows, curves, adam_lr, adam_scores, tuned_on, args, total, readme):
    suffix = "_quick" if args.quick else ""
    with open(out / f"{NAME}{suffix}.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for r in rows:
            w.writerow([_csv_value(r.get(c)) for c in COLUMNS])
    with open(out / f"{NAME}{suffix}_trajectories.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["capture", "dtype", "solver", "step", "time_s", "rel_rmse", "cost", "max_param_error"])
        w.writerows(traj_rows)
    for dtype, per_capture in curves.items():
        _plot(out / f"{NAME}{suffix}_{dtype}.png", dtype, per_capture, 0, "image relative RMSE")
        _plot(out / f"{NAME}{suffix}_{dtype}_params.png", dtype, per_capture, 1, "max parameter error")

    solvers = list(dict.fromkeys(r["solver"] for r in rows))
    configs = list(dict.fromkeys((r["capture"], r["dtype"]) for r in rows))
    by = {(r["capture"], r["dtype"], r["solver"]): r for r in rows}

    def cell(r, lv):
        t = r[f"t_{lv:g}"]
        if t is None:
            return f"— ({fmt_e(r['final_rel_rmse'])})"
        ratio = r[f"ratio_{lv:g}"]
        return f"{t:.3g} s ({ratio:.2g}×)" if ratio is not None else f"{t:.3g} s"

    summary = ["'truth': relative RMSE of the ground-truth parameters themselves against the images (EXR "
               "rounding, or a capture rendered by another version of the BSDF).\n"]
    for lv in LEVELS[1:]:
        summary.append(f"Run time to an image relative RMSE of {lv:g} (compile excluded; in brackets: ratio to lm; "
                       f"—: not reached, in brackets the relative RMSE where the run ended):\n")
        summary.append("| capture | samples | free | dtype | truth | " + " | ".join(solvers) + " |")
        summary.append("|---|---|---|---|---|" + "---|" * len(solvers))
        for c, d in configs:
            r0 = by[(c, d, "lm")]
            summary.append(f"| {c} ({r0['structure']}) | {r0['samples']} | {r0['free_parameters']} | {d} | "
                           f"{fmt_e(r0['truth_rel_rmse'])} | "
                           + " | ".join(cell(by[(c, d, sv)], lv) if (c, d, sv) in by else "" for sv in solvers)
                           + " |")
        summary.append("")
    comp = ["Compile time (s; first call minus a later call of the same program; "
            "one program per structure, sample count and dtype):\n",
            "| structure | samples | dtype | " + " | ".join(solvers) + " |", "|---|---|---|" + "---|" * len(solvers)]
    seen = set()
    for c, d in configs:
        r0 = by[(c, d, "lm")]
        k = (r0["structure"], r0["samples"], d)
        if k in seen or r0["compile_s"] is None:
            continue
        seen.add(k)
        comp.append(f"| {r0['structure']} | {r0['samples']} | {d} | "
                    + " | ".join(fmt(by[(c, d, sv)]["compile_s"]) if (c, d, sv) in by else "" for sv in solvers)
                    + " |")
    comp.append("")

    notes = []
    if adam_lr is not None:
        grid = ", ".join(f"{lr:g}: {fmt_e(rel)}" for lr, rel in adam_scores)
        edge = " (an end of the grid)" if adam_lr in (adam_scores[0][0], adam_scores[-1][0]) else ""
        notes.append(f"Adam learning rate {adam_lr:g}{edge}, chosen on {tuned_on} from the grid (relative RMSE "
                     f"reached) {grid}; the same rate on every capture.")
    for sv in solvers:
        st = [by[(c, d, sv)]["status"] for c, d in configs if (c, d, sv) in by]
        bad = {x: st.count(x) for x in sorted(set(st)) if x != "ok"}
        if bad:
            notes.append(f"{sv} stopped by: " + ", ".join(f"{k} ({v} of {len(st)} runs)" for k, v in bad.items())
                         + ".")
    stuck = []
    for c, d in configs:
        rs = [by[(c, d, sv)] for sv in solvers if (c, d, sv) in by]
        if all(r[f"t_{LEVELS[0]:g}"] is None for r in rs):
            best = min(rs, key=lambda r: r["final_rel_rmse"] if math.isfinite(r["final_rel_rmse"]) else math.inf)
            why = ("the ground truth itself is that far from the images: the capture was rendered by another "
                   "version of the BSDF" if rs[0]["truth_rel_rmse"] > 0.5 * LEVELS[0] else "a local minimum")
            stuck.append(f"{c} {d} (lowest final relative RMSE {fmt_e(best['final_rel_rmse'])}, {best['solver']}: "
                         f"{why})")
    if stuck:
        notes.append(f"No solver reached {LEVELS[0]:g} on " + "; ".join(stuck) + ".")
    lm_ok = [by[(c, d, "lm")] for c, d in configs]
    notes.append("lm final relative RMSE " + ", ".join(f"{r['capture']} {r['dtype']} {fmt_e(r['final_rel_rmse'])}"
                                                         for r in lm_ok) + ".")
    caps = sorted({round(r["cap_s"], 2) for r in rows})
    notes.append(f"Time cap for the other solvers: {args.cap_factor:g}× the time lm needed on the capture to reach "
                 f"the finest of the levels it reached, at least "
                 f"{0.5 if args.quick else CAP_MIN:g} s (here {caps[0]:g}–{caps[-1]:g} s); a level is 'not reached' "
                 f"when the solver stopped or hit the cap before it.")

    head = (f"Written by `python experiments/error_vs_runtime.py` ({os.cpu_count()} CPU cores, "
            f"jax {jax.__version__}, {total:.0f} s in all). Every solver minimises the fitter's residual "
            f"(`fitting.build_problem`, true structure) from the fitter's data-driven start (specular_roughness "
            f"{args.start_roughness:g}); errors against the noise-free images and ground_truth.json. Plots: "
            f"`experiments/results/{NAME}_<dtype>.png` (relative RMSE) and `..._params.png` (parameter error).\n")
    text = "\n".join([head] + summary + comp + ["* " + n for n in notes])

    full = ["| capture | dtype | solver | compile s | steps | run s | status | final rel RMSE | final max param err | "
            + " | ".join(f"t({lv:g})" for lv in LEVELS) + " |", "|---|---|---|---|---|---|---|---|---|"
            + "---|" * len(LEVELS)]
    for r in rows:
        full.append(f"| {r['capture']} | {r['dtype']} | {r['solver']} | "
                    f"{fmt(r['compile_s']) if r['compile_s'] is not None else 'reused (' + r['compiled_for'] + ')'} | "
                    f"{r['steps']} | {r['run_s']:.3g} | {r['status']} | {fmt_e(r['final_rel_rmse'])} | "
                    f"{fmt_e(r['final_param_error'])} | " + " | ".join(cell(r, lv) for lv in LEVELS) + " |")
    md = text + "\n\n### All runs\n\n" + "\n".join(full) + "\n"
    (out / f"{NAME}{suffix}.md").write_text(md, encoding="utf-8")
    print(text)
    if readme:
        replace_section(SECTION, text)


if __name__ == "__main__":
    sys.exit(main())
